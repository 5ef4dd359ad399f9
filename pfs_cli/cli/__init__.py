"""The `pfs` command line: thin Typer commands over the library.

Rooms: ``app`` (the Typer apps, the one error boundary, ``main``), ``options`` (shared options and
parsing), ``shape`` (render-views, embed-shape, overlay), ``predict``, ``evaluate`` (eval bop /
synthetic), ``train`` (train, train-comparator), ``data`` (data ...). Importing the command modules
registers their commands.
"""

from . import data, evaluate, predict, shape, train  # noqa: F401  (registers the commands)
from .app import app, main

__all__ = ["app", "main"]
