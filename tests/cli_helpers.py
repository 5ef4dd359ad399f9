"""Running the real `pfs` command in a subprocess (shared by the CLI tests)."""

import subprocess
import sys

PFS = [sys.executable, "-m", "pfs_cli"]


def pfs(*args, ok=True):
    """Run `pfs ARGS...`; with ``ok`` the exit code must be 0."""
    res = subprocess.run([*PFS, *map(str, args)], capture_output=True, text=True, timeout=600)
    if ok:
        assert res.returncode == 0, res.stderr[-2000:]
    return res
