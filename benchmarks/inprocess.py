"""Time one `pfs` command inside a process whose imports are done (Python start-up excluded).

    python benchmarks/inprocess.py render-views big.obj --out v/

Prints the seconds from the call to the end of the command: loading the mesh, starting the
renderer (a fresh GL context), rendering, encoding and writing all count; importing torch,
trimesh and pyrender does not.
"""

import sys
import time

import numpy  # noqa: F401
import torch  # noqa: F401
import trimesh  # noqa: F401

from pfs_cli.render import gl_platform

gl_platform()  # before OpenGL is imported
import pyrender  # noqa: E402,F401
import pfs_cli.cli as cli  # noqa: E402
import pfs_cli.mesh, pfs_cli.predict, pfs_cli.weights  # noqa: E401,E402,F401

t0 = time.perf_counter()
try:
    cli.app(args=sys.argv[1:], standalone_mode=False)
finally:
    print(f"INPROCESS_SECONDS {time.perf_counter() - t0:.4f}", file=sys.stderr)
