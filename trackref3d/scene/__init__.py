"""Scene model and readers: every source convention converted to one (OpenCV cameras,
world-to-camera poses, INRIA 3DGS Gaussians)."""

from trackref3d.scene.camera import Camera, check_rigid, rigid_inverse
from trackref3d.scene.colmap import read_colmap_model, read_colmap_points3d, write_colmap_model
from trackref3d.scene.gaussians import GaussianCloud
from trackref3d.scene.llff import read_llff
from trackref3d.scene.ply import parse_ply, ply_bytes, read_ply, write_ply
from trackref3d.scene.scene import FORMATS, Scene, View, detect, load_scene
from trackref3d.scene.transforms import read_transforms, write_transforms

__all__ = [
    "FORMATS",
    "Camera",
    "GaussianCloud",
    "Scene",
    "View",
    "check_rigid",
    "detect",
    "load_scene",
    "parse_ply",
    "ply_bytes",
    "read_colmap_model",
    "read_colmap_points3d",
    "read_llff",
    "read_ply",
    "read_transforms",
    "rigid_inverse",
    "write_colmap_model",
    "write_ply",
    "write_transforms",
]
