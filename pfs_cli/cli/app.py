"""The `pfs` command line: the Typer apps, the version flag, the one error boundary, the entry point.

Every command imports its heavy parts (torch, trimesh, pyrender) lazily, so that
``pfs --help`` is instant. User errors (:class:`pfs_cli.errors.PfsError`) are printed
as one line on stderr with exit code 1; anything unexpected as one line with exit
code 2 (set ``PFS_DEBUG=1`` for the traceback). Machine-readable output goes to
stdout only with ``--json``; progress and summaries go to stderr.
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Annotated

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help="pfs - Pose from Shape: the 3D orientation of any object in a photo, from its mesh.",
)


def _version(value: bool):
    if value:
        from .. import __version__
        from ..pose import CONVENTION_ID

        print(f"pfs {__version__} (convention {CONVENTION_ID})")
        raise typer.Exit()


@app.callback()
def _main_options(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
):
    """pfs - Pose from Shape: the 3D orientation of any object in a photo, from its mesh."""


eval_app = typer.Typer(no_args_is_help=True, help="Measure accuracy: on a BOP-format dataset or a synthetic set.")
app.add_typer(eval_app, name="eval")
data_app = typer.Typer(no_args_is_help=True, help="Training data: corpus manifests, the sample cache, test sets.")
app.add_typer(data_app, name="data")


def boundary(fn):
    """The error boundary of a command: a user error is one line and exit 1, never a traceback."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        from ..errors import PfsError

        try:
            return fn(*args, **kwargs)
        except PfsError as e:
            print(f"error: {e}", file=sys.stderr)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as e:
            if os.environ.get("PFS_DEBUG"):
                raise
            print(f"internal error: {type(e).__name__}: {e} (set PFS_DEBUG=1 for the traceback)", file=sys.stderr)
            raise typer.Exit(2) from None

    return run


def main() -> None:
    """Console-script entry point."""
    app()
