"""A tiny scene and consensus dataset for the referring-field tests, built in a second.

Three blobs of Gaussians stand on a floor of Gaussians: object 1 a red mug on the left,
object 2 a blue mug in the middle, object 3 a green ball on the right. Eight views orbit them
(48 x 36 px); view 0007 is the test view. The dataset's masks are the exact instance masks
(each pixel to the object holding at least half of its blend weight); tracks carry canonical
labels ("mug" twice, "ball"), aliases and descriptions.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from trackref3d import storage
from trackref3d.dataset import MaskRecord, TrackRecord, ViewRecord, write_dataset
from trackref3d.dataset.records import ConsensusDataset
from trackref3d.render import contributions, rasterize
from trackref3d.rle import encode
from trackref3d.scene import Camera, GaussianCloud, load_scene, write_ply
from trackref3d.scene.transforms import transforms_dict

WIDTH, HEIGHT, VIEWS = 48, 36, 8
TEST_VIEWS = ("0007",)
OBJECTS = {  # id: (centre, radius, colour, canonical label, aliases, descriptions)
    1: ((-0.35, 0.0, 0.12), 0.12, (0.9, 0.1, 0.1), "mug", ("cup",), ("the red mug", "the left mug", "the mug on the left")),
    2: ((0.0, 0.05, 0.12), 0.12, (0.1, 0.2, 0.9), "mug", ("cup",), ("the blue mug", "the middle mug", "the mug in the middle")),
    3: ((0.35, 0.0, 0.1), 0.1, (0.1, 0.8, 0.2), "ball", ("sphere",), ("the green ball", "the ball on the right")),
}


def tiny_cloud(seed: int = 0) -> tuple[GaussianCloud, np.ndarray]:
    """The cloud and each Gaussian's object id (0 = floor)."""
    rng = np.random.default_rng(seed)
    means, colours, owner, scales = [], [], [], []
    xs, ys = np.meshgrid(np.linspace(-0.8, 0.8, 24), np.linspace(-0.8, 0.8, 24))
    means.append(np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1))
    colours.append(np.full((xs.size, 3), 0.5))
    owner.append(np.zeros(xs.size, int))
    scales.append(np.tile([0.05, 0.05, 0.005], (xs.size, 1)))
    for oid, (centre, radius, colour, *_rest) in OBJECTS.items():
        n = 150
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        means.append(np.asarray(centre) + d * radius * rng.uniform(0.3, 1.0, (n, 1)))
        colours.append(np.tile(colour, (n, 1)))
        owner.append(np.full(n, oid))
        scales.append(np.full((n, 3), 0.03))
    m = np.concatenate(means)
    n = len(m)
    sh = ((np.concatenate(colours) - 0.5) / 0.28209479177387814)[:, None, :]
    cloud = GaussianCloud(
        means=torch.tensor(m, dtype=torch.float32),
        quats=torch.tensor(np.tile([1.0, 0, 0, 0], (n, 1)), dtype=torch.float32),
        log_scales=torch.tensor(np.log(np.concatenate(scales)), dtype=torch.float32),
        opacity_logits=torch.full((n,), 3.0),
        sh=torch.tensor(sh, dtype=torch.float32),
    )
    return cloud, np.concatenate(owner)


def tiny_cameras() -> list[tuple[str, Camera]]:
    out = []
    for i in range(VIEWS):
        a = 2 * math.pi * i / VIEWS
        eye = (1.4 * math.sin(a), -1.4 * math.cos(a), 0.9)
        out.append((f"{i:04d}", Camera.look_at(eye, (0.0, 0.0, 0.08), width=WIDTH, height=HEIGHT, fov_x_deg=60.0)))
    return out


def instance_map(cloud: GaussianCloud, owner: np.ndarray, camera: Camera) -> np.ndarray:
    """(H, W) object ids: the object holding at least half of each pixel's weight, else 0."""
    c = contributions(cloud, camera)
    onehot = torch.zeros(len(owner), len(OBJECTS) + 1)
    onehot[torch.arange(len(owner)), torch.from_numpy(owner)] = 1.0
    w = c.render(onehot).numpy()
    best = w.argmax(axis=-1)
    return np.where(w.max(axis=-1) >= 0.5, best, 0)


def make_tiny_scene(root: Path) -> str:
    """Write the scene (transforms.json, images, gaussians.ply) under ``root``; returns its path."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    cloud, _ = tiny_cloud()
    cams = tiny_cameras()
    for vid, cam in cams:
        rgb = rasterize(cloud, cam, background=(1.0, 1.0, 1.0)).rgb
        storage.write_image(str(root / "images" / f"{vid}.png"), (rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy())
    tf = transforms_dict([(f"images/{vid}.png", cam) for vid, cam in cams])
    for frame, (vid, _) in zip(tf["frames"], cams):
        frame["synthref_split"] = "test" if vid in TEST_VIEWS else "train"
    storage.write_json(str(root / "transforms.json"), tf)
    write_ply(str(root / "gaussians.ply"), cloud)
    return str(root)


def make_tiny_dataset(scene_uri: str, out_root: Path, *, name: str = "default") -> tuple[str, dict[str, np.ndarray]]:
    """Publish the tiny scene's consensus dataset; returns its URI and the instance maps by view."""
    scene = load_scene(scene_uri)
    cloud, owner = tiny_cloud()
    views, masks, maps = [], [], {}
    for v in scene.views:
        cam = v.camera
        views.append(ViewRecord.of_camera(v.view_id, v.image_uri, cam))
        inst = instance_map(cloud, owner, cam)
        maps[v.view_id] = inst
        for k, oid in enumerate(sorted(OBJECTS)):
            m = inst == oid
            if m.any():
                ys, xs = np.nonzero(m)
                box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
                label = OBJECTS[oid][3]
                masks.append(MaskRecord(v.view_id, k, oid, label, label, label, 0.9, box, None, encode(m)))
    tracks = []
    for oid, (_c, _r, _col, label, aliases, descriptions) in OBJECTS.items():
        n = sum(1 for m in masks if m.track_id == oid)
        tracks.append(TrackRecord(oid, label, 1.0, {label: n}, scene.views[0].view_id, descriptions, aliases, n))
    ds = ConsensusDataset(
        name, scene.scene_id, scene.content_hash(), tuple(views), tuple(masks), tuple(tracks), scene_uri=scene.uri
    )
    return write_dataset(ds, str(out_root)), maps


def tiny_inputs(tmp_path_factory, name: str) -> dict:
    """A module's tiny scene, its dataset and a tiny random BERT (spec under ``"bert"``), one thread."""
    from perception_models import build_bert

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp(name)
    scene = make_tiny_scene(root / "scene")
    dataset, maps = make_tiny_dataset(scene, root / "datasets")
    bert = build_bert(tmp_path_factory.getbasetemp() / "models" / "bert")
    return {"root": root, "scene": scene, "dataset": dataset, "maps": maps, "bert": f"bert:{bert}"}
