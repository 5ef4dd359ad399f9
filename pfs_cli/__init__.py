"""pfs: Pose from Shape, the 3D orientation of any object in a photo from its mesh.

The Python API is :class:`PoseEstimator` (pfs_cli.predict.estimator); the command line is ``pfs``
(pfs_cli.cli). Importing this package loads nothing heavy: torch, trimesh and pyrender come
with the first estimator.
"""

__version__ = "0.1.0"

__all__ = ["PoseEstimator", "__version__"]


def __getattr__(name):  # lazy, so that `import pfs_cli` (and `pfs --help`) stay instant
    if name == "PoseEstimator":
        from .predict import PoseEstimator

        return PoseEstimator
    raise AttributeError(f"module 'pfs_cli' has no attribute {name!r}")
