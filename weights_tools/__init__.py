"""Weight tools for pfs: verify, inspect, convert original PoseFromShape checkpoints.

Run ``python -m weights_tools --help`` (the CLI is :mod:`weights_tools.cli`; the
converter :mod:`weights_tools.convert`). Nothing heavy is imported here, so
``--help`` stays fast. See docs/WEIGHTS.md.
"""
