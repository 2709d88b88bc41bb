"""Pinhole cameras with optional lens distortion, in one convention: OpenCV / COLMAP.

Camera axes: x right, y down, z forward (the camera looks along +z). ``world_to_camera`` is
the 4x4 rigid transform ``[R | t; 0 0 0 1]`` with ``x_cam = R @ x_world + t``. Pixel
``(u, v)`` has its centre at ``(u + 0.5, v + 0.5)`` in the continuous coordinates that
``fx, fy, cx, cy`` refer to (as in COLMAP and gsplat).

Every reader converts its source convention to this one; see each reader's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from trackref3d.errors import SceneFormatError

#: Distortion parameter names per camera model, in COLMAP's order (OpenCV's for OPENCV).
DISTORTION_PARAMS: dict[str, tuple[str, ...]] = {
    "PINHOLE": (),
    "SIMPLE_RADIAL": ("k1",),
    "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"),
}

#: Tolerance for accepting a rotation as orthonormal (float32 sources round to ~1e-7;
#: hand-edited or re-saved files to ~1e-5).
RIGID_TOLERANCE = 1e-4


def check_rigid(matrix: np.ndarray, where: str, what: str = "pose") -> np.ndarray:
    """Return ``matrix`` as a float64 4x4 rigid transform or raise SceneFormatError.

    Accepts 3x4 or 4x4. Checks finiteness, orthonormal rotation (``R^T R = I``), ``det R = +1``
    and, for 4x4, a last row of ``[0, 0, 0, 1]``.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise SceneFormatError(where, f"{what} must be a 3x4 or 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise SceneFormatError(where, f"{what} contains NaN or infinite values")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SceneFormatError(where, f"{what} last row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > RIGID_TOLERANCE:
        raise SceneFormatError(where, f"{what} is not rigid: rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = float(np.linalg.det(r))
    if det < 0:
        raise SceneFormatError(where, f"{what} is a reflection (det R = {det:.3g}), not a rotation")
    return m


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform, exact up to rounding (no general matrix inverse)."""
    r = m[:3, :3]
    t = m[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (Hamilton convention, as COLMAP)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd's method)."""
    return rotmats_to_quats(np.asarray(r, dtype=np.float64)[None])[0]


def rotmats_to_quats(m: np.ndarray) -> np.ndarray:
    """(M, 4) unit quaternions ``(w, x, y, z)``, ``w >= 0``, of (M, 3, 3) rotation matrices (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    sx, sy, sz = m[:, 2, 1] + m[:, 1, 2], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 0] + m[:, 0, 1]
    ax, ay, az = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    # Candidate k is 4 q_k q (unnormalised); its k-th entry is 4 q_k^2. Use the one with the largest.
    cand = np.stack(
        [
            np.stack([1 + (d0 + d1 + d2), ax, ay, az], 1),
            np.stack([ax, 1 + d0 - d1 - d2, sz, sy], 1),
            np.stack([ay, sz, 1 - d0 + d1 - d2, sx], 1),
            np.stack([az, sy, sx, 1 - d0 - d1 + d2], 1),
        ],
        axis=1,
    )
    k = np.arange(4)
    q = cand[np.arange(len(m)), np.argmax(cand[:, k, k], axis=1)]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def fit_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """``(width, height)`` scaled so that the long side is ``long_side`` pixels, the aspect ratio kept
    to the nearest pixel (each side at least 1); unchanged when the long side is already at most
    ``long_side`` (never upscaled)."""
    if long_side < 1:
        raise ValueError(f"long_side must be a positive number of pixels, got {long_side}")
    longest = max(width, height)
    if longest <= long_side:
        return int(width), int(height)
    scale = long_side / longest
    return max(1, round(width * scale)), max(1, round(height * scale))


#: Multiply a camera-to-world matrix on the right by this to swap OpenGL camera axes
#: (x right, y up, z backward) for OpenCV ones (x right, y down, z forward); it is its own inverse.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Camera:
    """One calibrated view.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (continuous coordinates, pixel centres at +0.5).
        width, height: image size in pixels.
        world_to_camera: (4, 4) float64 rigid transform, OpenCV axes.
        model: camera model name (``PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``,
            ``FULL_OPENCV``, ``OPENCV_FISHEYE``); ``SIMPLE_PINHOLE`` sources become ``PINHOLE``
            with ``fx == fy``.
        distortion: coefficients named by ``DISTORTION_PARAMS[model]``, in that order.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    model: str = "PINHOLE"
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64)
        self.width = int(self.width)
        self.height = int(self.height)
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in (self.fx, self.fy, self.cx, self.cy))
        self.distortion = tuple(float(d) for d in self.distortion)
        if self.model not in DISTORTION_PARAMS:
            raise ValueError(f"unknown camera model {self.model!r}; known: {sorted(DISTORTION_PARAMS)}")
        if len(self.distortion) != len(DISTORTION_PARAMS[self.model]):
            raise ValueError(
                f"camera model {self.model} takes {len(DISTORTION_PARAMS[self.model])} distortion "
                f"coefficients {DISTORTION_PARAMS[self.model]}, got {len(self.distortion)}"
            )

    # ---- derived quantities
    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        return rigid_inverse(self.world_to_camera)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        r = self.world_to_camera[:3, :3]
        return -r.T @ self.world_to_camera[:3, 3]

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction (+z of the camera) in world coordinates."""
        return self.world_to_camera[2, :3].copy()

    @property
    def up(self) -> np.ndarray:
        """(3,) the camera's up direction (-y of the camera) in world coordinates."""
        return -self.world_to_camera[1, :3]

    @property
    def distortion_dict(self) -> dict[str, float]:
        return dict(zip(DISTORTION_PARAMS[self.model], self.distortion))

    # ---- operations
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) with the pinhole model (distortion ignored).

        Returns ``(uv, depth)``: (N, 2) pixel coordinates and (N,) camera-space z. Points with
        ``depth <= 0`` are behind the camera and their ``uv`` is meaningless.
        """
        p = np.asarray(points, dtype=np.float64)
        cam = p @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * cam[:, 0] / z + self.cx
            v = self.fy * cam[:, 1] / z + self.cy
        return np.stack([u, v], axis=1), z

    def in_image(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(N,) bool: in front of the camera and inside ``[0, width) x [0, height)``."""
        return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor`` (intrinsics and size scale)."""
        return Camera(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor,
            cy=self.cy * factor,
            width=round(self.width * factor),
            height=round(self.height * factor),
            world_to_camera=self.world_to_camera.copy(),
            model=self.model,
            distortion=self.distortion,
        )

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for its image resampled to ``width x height`` pixels.

        ``fx, cx`` scale by ``width / self.width`` and ``fy, cy`` by ``height / self.height``, so the
        new pixel ``(u, v)``, centre ``(u + 0.5, v + 0.5)``, covers exactly the old image's area
        ``[u, u + 1) * self.width / width`` by ``[v, v + 1) * self.height / height`` (what an area
        resample of the image gives). Distortion coefficients act on normalised coordinates and stay.
        """
        width, height = int(width), int(height)
        if width < 1 or height < 1:
            raise ValueError(f"a camera needs at least 1x1 pixels, got {width}x{height}")
        sx, sy = width / self.width, height / self.height
        return Camera(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=self.cx * sx,
            cy=self.cy * sy,
            width=width,
            height=height,
            world_to_camera=self.world_to_camera.copy(),
            model=self.model,
            distortion=self.distortion,
        )

    def fit(self, long_side: int) -> Camera:
        """This camera with its long side at most ``long_side`` pixels (:func:`fit_size`); itself
        when it already fits (never upscaled)."""
        width, height = fit_size(self.width, self.height, long_side)
        return self if (width, height) == (self.width, self.height) else self.resized(width, height)

    @classmethod
    def look_at(
        cls,
        eye: npt.ArrayLike,
        target: npt.ArrayLike,
        up: npt.ArrayLike = (0.0, 0.0, 1.0),
        *,
        width: int = 640,
        height: int = 480,
        fov_x_deg: float = 60.0,
    ) -> Camera:
        """A pinhole camera at ``eye`` looking at ``target`` with ``up`` roughly up in the image."""
        eye = np.asarray(eye, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("look_at: 'up' is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        r = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        w2c = np.eye(4)
        w2c[:3, :3] = r
        w2c[:3, 3] = -r @ eye
        f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
        return cls(fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height, world_to_camera=w2c)

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": self.distortion_dict,
            "world_to_camera": self.world_to_camera.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> Camera:
        """Inverse of :meth:`to_dict`; validates the pose."""
        try:
            model = d.get("model", "PINHOLE")
            names = DISTORTION_PARAMS[model]
            dist = d.get("distortion", {}) or {}
            return cls(
                fx=d["fx"],
                fy=d["fy"],
                cx=d["cx"],
                cy=d["cy"],
                width=d["width"],
                height=d["height"],
                world_to_camera=check_rigid(np.asarray(d.get("world_to_camera", np.eye(4))), where),
                model=model,
                distortion=tuple(float(dist.get(n, 0.0)) for n in names),
            )
        except KeyError as exc:
            raise SceneFormatError(where, f"camera is missing the field {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise SceneFormatError(where, f"invalid camera: {exc}") from exc
