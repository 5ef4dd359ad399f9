"""The one base of the errors a user can cause (bad files, options, weights).

The CLI catches :class:`PfsError` at its boundary and prints its message as one line
(``error: <file>: <problem>; <fix>``) with exit code 1, never a traceback.
"""


class PfsError(ValueError):
    """A problem with the user's input; the message names the file, the problem and the fix."""
