"""The renderer on real data: the plush_dog 3DGS model from an orbit, and the garden point
cloud as small isotropic Gaussians through its own cameras.

Each test writes its renders as PNGs under ``build/test-output/render`` (or
``$TRACKREF3D_TEST_OUTPUT/render``) so they can be looked at.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from trackref3d import storage
from trackref3d.render import contributions, rasterize
from trackref3d.scene import load_scene
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import SH_C0, GaussianCloud

from render_reference import orbit_cameras
from sample_data import sample

OUTPUT = Path(os.environ.get("TRACKREF3D_TEST_OUTPUT", Path(__file__).resolve().parents[1] / "build" / "test-output")) / "render"


def save_png(name: str, image: torch.Tensor) -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    array = image.detach().clamp(0, 1).cpu().numpy()
    storage.write_image(str(OUTPUT / name), (array * 255 + 0.5).astype(np.uint8))


@pytest.fixture(scope="module")
def dog() -> GaussianCloud:
    gaussians = load_scene(str(sample("plush_dog"))).gaussians
    assert gaussians is not None
    return gaussians


def test_plush_dog_orbit(dog):
    opaque = (dog.opacities > 0.5).numpy()
    means = dog.means.numpy().astype(np.float64)
    center = (means[opaque].min(0) + means[opaque].max(0)) / 2  # the middle of the dog's bounding box
    # COLMAP world: -y is up for this capture (the renders are upright with it).
    cams = orbit_cameras(center, 0.6, 8, up=(0.0, -1.0, 0.0), width=160, height=120)
    tiles, render_means, dc_means = [], [], []
    for i, cam in enumerate(cams):
        out = rasterize(dog, cam, background=(1.0, 1.0, 1.0))
        tiles.append(out.rgb)
        alpha = out.alpha.numpy()
        mask = alpha > 0.5

        # Centred: the alpha-weighted centroid lies near the image centre (the orbit looks at it).
        ys, xs = np.mgrid[0 : cam.height, 0 : cam.width] + 0.5
        cx, cy = (alpha * xs).sum() / alpha.sum(), (alpha * ys).sum() / alpha.sum()
        assert abs(cx - cam.width / 2) < 0.12 * cam.width and abs(cy - cam.height / 2) < 0.12 * cam.height, (i, cx, cy)

        # Plausible area: the mask matches the silhouette of the projected centres of the
        # opaque Gaussians (an independent numpy projection), closed by a few pixels.
        uv, z = cam.project(means[opaque])
        inside = cam.in_image(uv, z)
        silhouette = np.zeros((cam.height, cam.width), np.uint8)
        silhouette[uv[inside, 1].astype(int), uv[inside, 0].astype(int)] = 1
        silhouette = cv2.morphologyEx(silhouette, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
        iou = (mask & silhouette).sum() / (mask | silhouette).sum()
        assert 0.05 < mask.mean() < 0.6, (i, mask.mean())
        assert iou > 0.75, (i, iou)

        # Colours: on average over the orbit, the render's colour is the DC colour of the
        # Gaussians it shows, weighted by how much each contributes (the view-dependent SH
        # terms average out around the object).
        c = contributions(dog, cam)
        seen = torch.zeros(len(dog)).index_add_(0, c.ids, c.weights)
        dc_means.append((seen[:, None] * dog.base_colors).sum(0) / seen.sum())
        render_means.append(rasterize(dog, cam).rgb.reshape(-1, 3).sum(0) / float(out.alpha.sum()))
    render_mean, dc_mean = torch.stack(render_means).mean(0), torch.stack(dc_means).mean(0)
    assert torch.allclose(render_mean, dc_mean, atol=0.03), (render_mean, dc_mean)
    assert (torch.stack(render_means) - torch.stack(dc_means)).abs().max() < 0.1
    assert render_mean[0] > render_mean[1] > render_mean[2], "a light-brown plush dog"
    save_png("plush_dog_orbit.png", torch.cat([torch.cat(tiles[:4], 1), torch.cat(tiles[4:], 1)], 0))


def test_garden_points_through_their_cameras():
    z = np.load(sample("garden_points") / "test_garden.npz")
    means = torch.from_numpy(z["means3d"]).float()
    colors = torch.from_numpy(z["colors"]).float() / 255.0
    crop = (means.abs() <= 2).all(dim=1)  # as gsplat's own tests do: 111,785 points
    means, colors = means[crop], colors[crop]
    n = len(means)
    cloud = GaussianCloud(
        means=means,
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), float(np.log(0.01))),
        opacity_logits=torch.full((n,), 3.0),
        sh=((colors - 0.5) / SH_C0)[:, None, :],
    )
    renders = []
    for i in range(3):
        K = z["Ks"][i]
        cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(z["width"]), int(z["height"]), z["viewmats"][i].astype(np.float64))
        cam = cam.scaled(0.5)  # 324 x 210
        out = rasterize(cloud, cam)
        renders.append(out.rgb)
        assert out.alpha.mean() > 0.6

        # A z-buffered point render (numpy, nearest point per pixel) is an independent
        # reference for colour and depth where the splats are opaque.
        uv, depth = cam.project(means.numpy().astype(np.float64))
        ok = cam.in_image(uv, depth)
        px, py, d, col = uv[ok, 0].astype(int), uv[ok, 1].astype(int), depth[ok], colors.numpy()[ok]
        order = np.argsort(-d)  # far first, so nearer points overwrite
        zbuf = np.zeros((cam.height, cam.width))
        cbuf = np.zeros((cam.height, cam.width, 3))
        zbuf[py[order], px[order]] = d[order]
        cbuf[py[order], px[order]] = col[order]
        hit = (zbuf > 0) & (out.alpha.numpy() > 0.99)
        assert hit.mean() > 0.2
        rel = np.abs(out.depth.numpy()[hit] - zbuf[hit]) / zbuf[hit]
        assert np.median(rel) < 0.08, np.median(rel)
        # Splats blend neighbours that the nearest-point render does not: compare at 9 px scale.
        has_point = (zbuf > 0).astype(np.float64)
        coverage = cv2.blur(has_point, (9, 9))
        reference = cv2.blur(cbuf * has_point[..., None], (9, 9))
        dense = coverage > 0.3
        colour_err = np.abs(
            cv2.blur(out.rgb.numpy().astype(np.float64), (9, 9))[dense] - reference[dense] / coverage[dense][:, None]
        ).mean()
        assert colour_err < 0.08, colour_err
    save_png("garden_points.png", torch.cat(renders, 1))
