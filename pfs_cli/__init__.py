"""pfs: Pose from Shape, the 3D orientation of any object in a photo from its mesh."""

__version__ = "0.1.0"
