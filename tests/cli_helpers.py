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


def calibrated_copy(folder, weights_path, coef: float = 4.0):
    """A copy of weights (its .pt and manifest) in ``folder`` with a confidence calibration whose network model
    rises with the log bin probability (a stand-in for a fitted one: random weights' numbers mean nothing)."""
    import shutil
    from pathlib import Path

    import numpy as np

    from pfs_cli.predict.confidence import NETWORK_FEATURES, REFINED_FEATURES, Calibration, LogisticModel
    from pfs_cli.weights import manifest_path, save_calibration

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    p = d / Path(weights_path).name
    shutil.copy(weights_path, p)
    shutil.copy(manifest_path(weights_path), manifest_path(p))
    net = LogisticModel(NETWORK_FEATURES, np.array([-6.0, 0.1]), np.array([1.0, 0.05]), np.array([coef, 0.0]), 0.0)
    n = len(REFINED_FEATURES)
    refined = LogisticModel(REFINED_FEATURES, np.zeros(n), np.ones(n), np.r_[10.0, np.zeros(n - 1)], 0.0)
    save_calibration(Calibration(refined, net, {"fit": "test stand-in"}), p)
    return p
