"""`python -m pfs_cli` == `pfs`."""

from .cli import main

main()
