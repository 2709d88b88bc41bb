"""trackref3d: track-then-label open-world referring segmentation for 3D Gaussian Splatting."""

__version__ = "0.1.0"

from trackref3d.errors import ConfigError, FormatError, SceneFormatError, StorageError, TrackRef3DError

__all__ = ["ConfigError", "FormatError", "SceneFormatError", "StorageError", "TrackRef3DError", "__version__"]
