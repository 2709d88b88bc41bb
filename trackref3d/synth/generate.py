"""``make_scene``: build, render and publish one SynthRef scene.

The scene is composed (:mod:`trackref3d.synth.compose`), turned into Gaussians (background
first, then each object's contiguous range), rendered from every camera with the project's
rasterizer, and written with its ground truth in the layout of
:mod:`trackref3d.synth.groundtruth`, atomically (a reader never sees half a scene).
Everything is a function of the seed and the parameters: equal inputs give equal bytes.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import torch

from trackref3d import __version__, storage
from trackref3d.errors import ConfigError, StorageError, TrackRef3DError
from trackref3d.language.referring import ObjectFacts, referring_expressions
from trackref3d.perception.base import mask_box
from trackref3d.render import project_gaussians, rasterize
from trackref3d.render.composite import group_alphas
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud
from trackref3d.scene.ply import ply_bytes
from trackref3d.scene.transforms import transforms_dict
from trackref3d.synth.categories import CATEGORIES, PALETTE
from trackref3d.synth.compose import background_surfels, choose_objects, orbit_cameras, place_objects, split_views
from trackref3d.synth.groundtruth import (
    FORMAT,
    FORMAT_VERSION,
    GT_DIR,
    INSTANCES_DIR,
    SCENE_JSON,
    SPLIT_KEY,
    VISIBILITY_JSON,
    SynthObject,
    Visibility,
)
from trackref3d.synth.surfels import shade, to_gaussians

INSTANCE_THRESHOLD = 0.5
BACKGROUND_RGB = (0.62, 0.64, 0.66)
#: The amodal canvas extends the image by this fraction of its size on every side.
AMODAL_MARGIN = 0.5
MAX_OBJECTS = 40


@dataclass(frozen=True)
class SceneParams:
    """What ``synth make`` builds. Distances in metres, sizes in pixels.

    Attributes:
        seed: the only source of randomness.
        objects: number of objects on the table (1-40).
        views: number of cameras along the orbit.
        width, height: image size.
        spacing: surfel spacing on objects (Gaussians are ~0.6x this wide).
        test_every: every n-th view is a test view (0 or 1: no test views).
        fov_x_deg: horizontal field of view.
        background_spacing_scale: multiplies the table's and the room's surfel spacings
            (:data:`~trackref3d.synth.compose.BACKGROUND_SPACINGS`); below 1 the background gets finer.
    """

    seed: int = 0
    objects: int = 6
    views: int = 48
    width: int = 160
    height: int = 120
    spacing: float = 0.005
    test_every: int = 8
    fov_x_deg: float = 60.0
    background_spacing_scale: float = 1.0

    def check(self) -> None:
        where = "synth make"
        if not 1 <= self.objects <= MAX_OBJECTS:
            raise ConfigError(where, f"--objects must be 1-{MAX_OBJECTS}, got {self.objects}")
        if self.views < 1:
            raise ConfigError(where, f"--views must be at least 1, got {self.views}")
        if not (8 <= self.width <= 4096 and 8 <= self.height <= 4096):
            raise ConfigError(where, f"--size must be between 8x8 and 4096x4096, got {self.width}x{self.height}")
        if not 0.0005 <= self.spacing <= 0.05:
            raise ConfigError(where, f"spacing must be 0.0005-0.05 m, got {self.spacing}")
        if not 10.0 <= self.fov_x_deg <= 120.0:
            raise ConfigError(where, f"fov_x_deg must be 10-120, got {self.fov_x_deg}")
        if not 0.05 <= self.background_spacing_scale <= 4.0:
            raise ConfigError(where, f"background spacing scale must be 0.05-4, got {self.background_spacing_scale}")

    @classmethod
    def profile(cls, name: str, **overrides) -> SceneParams:
        """The parameters of a named profile (:data:`PROFILES`), with ``overrides`` (None: the profile's)."""
        if name not in PROFILES:
            raise ConfigError("synth make", f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
        return replace(cls(**PROFILES[name]), **{k: v for k, v in overrides.items() if v is not None})


#: Named scene sizes. ``small`` is the default benchmark scene (6 objects, 48 views at 160x120).
#: ``large`` is the size of a room-scale capture a user brings (LERF / Ref-LERF: 1-6M Gaussians,
#: 150-300 views near 1000x730): twelve objects at 0.9 mm surfel spacing and a background four
#: times finer, 200 views at 960x720. Their Gaussian counts and generation times are in
#: ``docs/benchmarks.md#synthref`` and ``docs/benchmarks.md#scale``. ``tiny`` is ``small`` with
#: surfels twice as far apart on the objects and a background twice as coarse, about a quarter of
#: the Gaussians: for trying jobs and services at thumbnail sizes (the tests do), where ``small``'s
#: surfels would be several per pixel; not for quality figures.
PROFILES: dict[str, dict] = {
    "small": {},
    "tiny": {"spacing": 0.01, "background_spacing_scale": 2.0},
    "large": {"objects": 12, "views": 200, "width": 960, "height": 720, "spacing": 0.0009, "background_spacing_scale": 0.25},
}


@dataclass
class BuiltScene:
    """A composed scene in memory: Gaussians, objects (ground truth without descriptions), cameras."""

    gaussians: GaussianCloud
    objects: list[SynthObject]
    cameras: list[Camera]
    splits: list[str]
    table_size: tuple[float, float]

    @cached_property
    def indicator(self) -> torch.Tensor:
        """float32 ``(N, K)``: 1 where Gaussian n belongs to object k + 1 (the same for every view)."""
        onehot = torch.zeros(len(self.gaussians), len(self.objects), dtype=torch.float32)
        for o in self.objects:
            onehot[o.gaussians[0] : o.gaussians[1], o.id - 1] = 1.0
        return onehot

    @cached_property
    def object_cloud(self) -> tuple[GaussianCloud, torch.Tensor]:
        """Every object's Gaussians (they follow the background, contiguous) and the (M,) int64
        object index (id - 1) of each: what the amodal silhouettes render."""
        start = self.objects[0].gaussians[0] if self.objects else len(self.gaussians)
        index = torch.full((len(self.gaussians) - start,), -1, dtype=torch.int64)
        for o in self.objects:
            index[o.gaussians[0] - start : o.gaussians[1] - start] = o.id - 1
        return self.gaussians.subset(torch.arange(start, len(self.gaussians))), index


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in v)
    return (x, y, z)


def build_scene(params: SceneParams) -> BuiltScene:
    """Compose the scene of ``params`` and turn it into Gaussians (nothing is rendered yet)."""
    params.check()
    rng = np.random.default_rng(params.seed)
    picks = choose_objects(rng, params.objects)
    models = [(cat, color, size, CATEGORIES[cat].make(rng, size, params.spacing, color)) for cat, color, size in picks]
    layout = place_objects(rng, models)
    bg, bg_rgb = background_surfels(rng, layout.table_size, spacing_scale=params.background_spacing_scale)
    parts = [to_gaussians(bg, shade(bg_rgb, bg.normals, ambient=0.8), normal_scale=0.004)]
    start = len(bg)
    objects = []
    for o in layout.objects:
        parts.append(to_gaussians(o.surfels, shade(o.rgb, o.surfels.normals)))
        lo, hi = o.bbox
        stop = start + len(o.surfels)
        objects.append(
            SynthObject(
                id=o.id,
                category=o.category,
                color=o.color,
                rgb=PALETTE[o.color],
                centroid=_vec3((lo + hi) / 2),
                size=_vec3(hi - lo),
                bbox_min=_vec3(lo),
                bbox_max=_vec3(hi),
                yaw_deg=round(o.yaw_deg, 4),
                gaussians=(start, stop),
            )
        )
        start = stop
    cloud = GaussianCloud(
        *(
            torch.from_numpy(np.concatenate([p[k] for p in parts]))
            for k in ("means", "quats", "log_scales", "opacity_logits", "sh")
        )
    )
    cameras = orbit_cameras(rng, params.views, params.width, params.height, layout.table_size, fov_x_deg=params.fov_x_deg)
    return BuiltScene(cloud, objects, cameras, split_views(params.views, params.test_every), layout.table_size)


@dataclass(frozen=True)
class RenderedView:
    """One view's image and ground truth."""

    rgb: np.ndarray  # (H, W, 3) uint8
    instances: np.ndarray  # (H, W) uint16
    visibility: dict[int, Visibility]


def _extended(camera: Camera, margin: float) -> Camera:
    """The same camera with its canvas grown by ``margin`` of the image size on every side."""
    mx, my = int(math.ceil(camera.width * margin)), int(math.ceil(camera.height * margin))
    return Camera(
        camera.fx,
        camera.fy,
        camera.cx + mx,
        camera.cy + my,
        camera.width + 2 * mx,
        camera.height + 2 * my,
        camera.world_to_camera,
    )


def render_view(built: BuiltScene, camera: Camera, *, threshold: float = INSTANCE_THRESHOLD) -> RenderedView:
    """Render a view and derive its instance map and per-object visibility (module docs of groundtruth)."""
    with torch.no_grad():
        out = rasterize(built.gaussians, camera, features=built.indicator, background=BACKGROUND_RGB, backend="torch")
    if out.features is None:
        raise RuntimeError("rasterize rendered no features though it was given the object indicator")
    weights = out.features.numpy()  # (H, W, K) blend weight of each object
    best = weights.argmax(axis=2)
    owned = np.take_along_axis(weights, best[..., None], axis=2)[..., 0] >= threshold
    instances = np.where(owned, best + 1, 0).astype(np.uint16)
    # Amodal silhouettes: each object's alpha alone, on a canvas grown by AMODAL_MARGIN, all objects
    # in one order-free pass (group_alphas).
    ext = _extended(camera, AMODAL_MARGIN)
    cloud, index = built.object_cloud
    with torch.no_grad():
        alone = group_alphas(project_gaussians(cloud, ext), cloud.opacities, index, len(built.objects), ext.width, ext.height)
    amodal = (alone >= threshold).sum(dim=(1, 2)).tolist()
    visibility = {}
    for o in built.objects:
        visible = instances == o.id
        n_vis = int(visible.sum())
        # The object alone covers at least what it shows, up to anti-aliasing at the silhouette.
        n_amodal = max(int(amodal[o.id - 1]), n_vis)
        visibility[o.id] = Visibility(n_vis, n_amodal, round(n_vis / n_amodal, 6) if n_amodal else 0.0, mask_box(visible))
    rgb = (out.rgb.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    return RenderedView(rgb, instances, visibility)


def _descriptions(objects: list[SynthObject], table_size: tuple[float, float]) -> list[SynthObject]:
    facts = [ObjectFacts(o.id, o.category, o.color, o.centroid, o.size) for o in objects]
    found = referring_expressions(facts, table_extent=table_size)
    held_out = referring_expressions(facts, table_extent=table_size, style="paraphrase")
    return [replace(o, descriptions=tuple(found[o.id]), paraphrases=tuple(held_out[o.id])) for o in objects]


def _write_view(built: BuiltScene, stage: storage.Staging, view_id: str, camera: Camera) -> dict:
    """Render one view, write its image and instance map, and return its visibility record."""
    r = render_view(built, camera)
    storage.write_image(stage.path("images", f"{view_id}.png"), r.rgb)
    storage.write_image(stage.path(GT_DIR, INSTANCES_DIR, f"{view_id}.png"), r.instances)
    return {str(k): v.to_dict() for k, v in r.visibility.items()}


#: A render worker's scene, built once per process by :func:`_start_worker`.
_WORKER_SCENE: BuiltScene | None = None


def _start_worker(params: SceneParams, threads: int) -> None:
    global _WORKER_SCENE
    torch.set_num_threads(threads)
    # The scene is a function of its parameters, so each worker rebuilds it (seconds even at
    # a million Gaussians) rather than receiving it pickled.
    _WORKER_SCENE = build_scene(params)


def _worker_view(stage: storage.Staging, index: int, view_id: str) -> dict:
    assert _WORKER_SCENE is not None, "render worker used before _start_worker"
    return _write_view(_WORKER_SCENE, stage, view_id, _WORKER_SCENE.cameras[index])


def _rendered(
    built: BuiltScene, params: SceneParams, stage: storage.Staging, view_ids: list[str], jobs: int
) -> Iterator[tuple[str, dict]]:
    """Each view's id and visibility record, in view order, once its files are written."""
    if jobs == 1:
        for view_id, cam in zip(view_ids, built.cameras):
            yield view_id, _write_view(built, stage, view_id, cam)
        return
    # spawn, not fork: a forked copy of a process whose torch thread pool is running can deadlock.
    threads = max(1, torch.get_num_threads() // jobs)
    with ProcessPoolExecutor(
        jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker, initargs=(params, threads)
    ) as pool:
        futures = [pool.submit(_worker_view, stage, i, v) for i, v in enumerate(view_ids)]
        try:
            for view_id, future in zip(view_ids, futures):
                try:
                    record = future.result()
                except BrokenProcessPool as e:
                    raise TrackRef3DError(
                        "synth make", f"a render worker ended abruptly at view {view_id} (out of memory? try fewer --jobs)"
                    ) from e
                yield view_id, record
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def make_scene(
    out_uri: str,
    params: SceneParams = SceneParams(),
    *,
    overwrite: bool = False,
    jobs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Build, render and publish a SynthRef scene at ``out_uri`` (local path, ``file://`` or ``s3://``).

    ``jobs`` > 1 renders views in that many worker processes (each builds the scene itself and
    uses an equal share of torch's threads); the output is the same for every ``jobs``.
    Memory is one view's render per process plus the cloud in each.

    Returns a summary (``objects``, ``views``, ``gaussians``, ``seconds``, ``uri``).

    Raises:
        ConfigError: invalid parameters, or the objects do not fit on the table.
        StorageError: ``out_uri`` is already a published scene (and not ``overwrite``), or cannot be written.
    """
    t0 = time.perf_counter()
    params.check()
    if jobs < 1:
        raise ConfigError("synth make", f"--jobs must be at least 1, got {jobs}")
    out_uri = storage.normalize(out_uri)
    if storage.is_published(out_uri) and not overwrite:
        raise StorageError(out_uri, "already holds a published scene (pass --overwrite to replace it)")
    built = build_scene(params)
    objects = _descriptions(built.objects, built.table_size)
    view_ids = [f"{i:04d}" for i in range(len(built.cameras))]
    if progress:
        progress(0, len(view_ids))
    with storage.publish(out_uri, overwrite=overwrite, marker={"format": FORMAT, "version": FORMAT_VERSION}) as stage:
        visibility: dict[str, dict] = {}
        for view_id, record in _rendered(built, params, stage, view_ids, min(jobs, len(view_ids))):
            visibility[view_id] = record
            if progress:
                progress(len(visibility), len(view_ids))
        tf = transforms_dict([(f"images/{v}.png", c) for v, c in zip(view_ids, built.cameras)])
        for frame, split in zip(tf["frames"], built.splits):
            frame[SPLIT_KEY] = split
        storage.write_json(stage.path("transforms.json"), tf)
        storage.write_bytes(stage.path("gaussians.ply"), ply_bytes(built.gaussians))
        storage.write_json(stage.path(GT_DIR, VISIBILITY_JSON), {"views": visibility}, indent=None)
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "generator": f"trackref3d {__version__}",
            "seed": params.seed,
            "params": {**params.__dict__, "num_gaussians": len(built.gaussians)},
            "frame": "metres; origin at the centre of the table top; +z up; +x right, -x left, "
            "-y in front (towards a viewer at the table's front edge), +y behind",
            "table": {"size": list(built.table_size), "top_z": 0.0},
            "instance_threshold": INSTANCE_THRESHOLD,
            "split": {s: [v for v, t in zip(view_ids, built.splits) if t == s] for s in ("train", "test")},
            "objects": [o.to_dict() for o in objects],
        }
        storage.write_json(stage.path(GT_DIR, SCENE_JSON), meta)
    return {
        "uri": out_uri,
        "objects": len(objects),
        "views": len(view_ids),
        "gaussians": len(built.gaussians),
        "seconds": round(time.perf_counter() - t0, 2),
    }
