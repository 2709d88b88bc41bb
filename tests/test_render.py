"""Renderer correctness on CPU: projection vs gsplat's torch reference, compositing vs a
brute-force reference, gradients, and cached contributions vs full renders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trackref3d.errors import ConfigError, FormatError
from trackref3d.render import (
    Contributions,
    contributions,
    covariances,
    project,
    project_gaussians,
    rasterize,
    render_cached,
    sh_to_rgb,
)
from trackref3d.render.composite import ALPHA_MIN, WEIGHT_ERROR_BOUND, composite, pixel_boxes
from trackref3d.render.projection import Projection, camera_matrices, may_reach_image
from trackref3d.render.rasterizer import project_in_view
from trackref3d.scene.camera import Camera

from render_reference import brute_force_render, random_camera, random_cloud


# --------------------------------------------------------------------------- projection
@pytest.mark.parametrize("seed", range(6))
def test_projection_matches_gsplat_reference(seed):
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    d = torch.float64
    # Wide spread: some Gaussians behind the camera, some off-screen, some straddling edges.
    g = random_cloud(400, seed=seed, dtype=d, spread=3.0, log_scale=(-4.0, 0.0))
    cam = random_camera(100 + seed, width=96 + 8 * seed, height=64 + 4 * seed)
    viewmat, K = camera_matrices(cam, dtype=d)
    ours = project(g.means, covariances(g.quats, g.scales), viewmat, K, cam.width, cam.height)

    ref_cov, _ = _quat_scale_to_covar_preci(g.quats, g.scales, compute_preci=False)
    radii, means2d, depths, conics, _ = _fully_fused_projection(g.means, ref_cov, viewmat[None], K[None], cam.width, cam.height)
    radii, means2d, depths, conics = radii[0], means2d[0], depths[0], conics[0]

    assert torch.equal(ours.radii, radii.to(torch.int32))
    vis = ours.visible
    assert 0.2 * len(vis) < int(vis.sum()) < len(vis), "the random scene should mix visible and culled Gaussians"
    torch.testing.assert_close(ours.means2d[vis], means2d[vis], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours.conics[vis], conics[vis], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours.depths, depths, rtol=1e-5, atol=1e-5)


def test_projection_float32_agrees_with_float64():
    g = random_cloud(300, seed=3, spread=2.0)
    cam = random_camera(7, width=120, height=90)
    p32 = project_gaussians(g, cam)
    g64 = type(g)(*(t.double() for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)))
    p64 = project_gaussians(g64, cam)
    vis = p64.visible
    torch.testing.assert_close(p32.means2d[vis].double(), p64.means2d[vis], rtol=1e-4, atol=1e-3)
    assert (p32.radii != p64.radii).any(dim=1).float().mean() < 0.02  # ceil() may flip at a boundary


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_matches_gsplat_reference(degree):
    from gsplat.cuda._torch_impl import _spherical_harmonics

    g = torch.Generator().manual_seed(degree)
    sh = torch.randn(200, 16, 3, generator=g, dtype=torch.float64)
    dirs = torch.randn(200, 3, generator=g, dtype=torch.float64) * 5
    ref = torch.clamp_min(_spherical_harmonics(degree, dirs, sh) + 0.5, 0.0)
    torch.testing.assert_close(sh_to_rgb(sh, dirs, degree), ref, rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- compositing
SCENES = [
    # (seed, n, spread, log-scale range, opacity-logit range, width, height)
    (0, 150, 1.0, (-3.0, -1.0), (-2.0, 4.0), 48, 36),  # dense overlap, many saturated pixels
    (1, 60, 0.6, (-2.5, -1.0), (-1.0, 1.0), 40, 40),  # semi-transparent stack
    (2, 200, 2.5, (-3.0, -0.5), (-2.0, 6.0), 50, 30),  # partially off-screen and behind the camera
    (3, 40, 1.0, (-5.0, -3.5), (0.0, 8.0), 37, 29),  # tiny, nearly opaque; odd size (partial tiles)
]


@pytest.mark.parametrize("scene", SCENES, ids=[f"scene{s[0]}" for s in SCENES])
def test_compositing_matches_brute_force(scene):
    seed, n, spread, log_scale, logit, w, h = scene
    g = random_cloud(n, seed=seed, spread=spread, log_scale=log_scale, opacity_logit=logit)
    cam = random_camera(seed, width=w, height=h)
    feats = torch.randn(n, 5, generator=torch.Generator().manual_seed(seed))
    bg = (0.1, 0.5, 0.9)
    out = rasterize(g, cam, features=feats, background=bg, backend="torch")
    rgb, depth, alpha, ref_feats = brute_force_render(g, cam, feats, background=bg)
    assert out.backend == "torch"
    assert out.rgb.shape == (h, w, 3) and out.depth.shape == (h, w) and out.alpha.shape == (h, w)
    assert out.features.shape == (h, w, 5)
    assert 0.05 < float(alpha.mean()) < 1.0, "scene should be neither empty nor fully covered"
    torch.testing.assert_close(out.rgb.double(), rgb, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.alpha.double(), alpha, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.features.double(), ref_feats, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.depth.double(), depth, rtol=1e-5, atol=1e-4)


def test_saturated_pixels_stop_early():
    """A stack of opaque layers: compositing stops once T would fall to 1e-4, as 3DGS does."""
    n = 12
    means = torch.zeros(n, 3)
    means[:, 2] = torch.linspace(1.0, 2.0, n)
    g = random_cloud(n, seed=0, sh_degree=0)
    g = type(g)(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.full((n, 3), 0.0), torch.full((n,), 2.0), g.sh)
    cam = Camera(20.0, 20.0, 8.5, 8.5, 16, 16)  # pixel (8, 8) sees every centre head-on
    c = contributions(g, cam)
    # alpha = sigmoid(2) = 0.881 there: T after m layers = 0.119^m is 2.0e-4 for m = 4 and 2.4e-5
    # for m = 5, so exactly 4 layers contribute and the 5th (the one that would cross) is excluded.
    centre = 8 * 16 + 8
    assert int(c.counts[centre]) == 4
    assert c.ids[c.offsets[centre] : c.offsets[centre + 1]].tolist() == list(range(4))
    assert float(c.transmittance[centre]) == pytest.approx((1 - torch.sigmoid(torch.tensor(2.0)).item()) ** 4, rel=1e-5)


def test_empty_and_fully_culled_views():
    g = random_cloud(20, seed=1)
    behind = Camera.look_at(np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 10.0]), np.array([0.0, 1.0, 0.0]), width=32, height=24)
    out = rasterize(g, behind, features=torch.ones(20, 2), background=(1.0, 0.0, 0.0))
    assert torch.all(out.alpha == 0) and torch.all(out.depth == 0) and torch.all(out.features == 0)
    assert torch.all(out.rgb == torch.tensor([1.0, 0.0, 0.0]))
    c = contributions(g, behind)
    assert c.num_entries == 0 and torch.all(c.transmittance == 1)


@pytest.mark.parametrize("seed", range(2))
def test_frustum_culling_projects_fewer_gaussians_and_changes_no_entry(seed):
    # A camera inside a wide cloud sees part of it: most Gaussians lie outside its frustum.
    g = random_cloud(2500, seed=seed, spread=4.0, log_scale=(-4.0, -0.5))
    cam = random_camera(seed, width=40, height=30, distance=(0.5, 1.0))
    full = project_gaussians(g, cam)
    viewmat, K = camera_matrices(cam)
    reach = may_reach_image(g.means, g.scales, viewmat, K, cam.width, cam.height)
    assert 0 < int(reach.sum()) < 0.6 * len(g)  # a partial frustum
    assert not (full.visible & ~reach).any()  # nothing the full projection keeps is dropped
    culled = project_in_view(g, cam)
    keep = culled.visible
    assert torch.equal(keep, full.visible) and torch.equal(culled.radii, full.radii)
    for name in ("means2d", "conics", "depths"):  # the same floats for every Gaussian kept
        assert torch.equal(getattr(culled, name)[keep], getattr(full, name)[keep]), name
    assert torch.allclose(culled.depths, full.depths, rtol=1e-5, atol=1e-5)
    got, want = contributions(g, cam), composite(full, g.opacities, cam.width, cam.height)
    assert torch.equal(got.offsets, want.offsets) and torch.equal(got.ids, want.ids) and torch.equal(got.weights, want.weights)


def test_requires_grad_path_gives_the_same_image():
    g = random_cloud(120, seed=5)
    cam = random_camera(5, width=40, height=30)
    feats = torch.randn(120, 3)
    plain = rasterize(g, cam, features=feats)
    logits = g.opacity_logits.clone().requires_grad_(True)
    sh = g.sh.clone().requires_grad_(True)
    g2 = type(g)(g.means, g.quats, g.log_scales, logits, sh)
    graded = rasterize(g2, cam, features=feats.clone().requires_grad_(True))
    for a, b in [
        (plain.rgb, graded.rgb),
        (plain.alpha, graded.alpha),
        (plain.features, graded.features),
        (plain.depth, graded.depth),
    ]:
        torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=2e-6)
    (graded.rgb.sum() + graded.features.sum()).backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    assert sh.grad is not None and sh.grad[:, 0].abs().sum() > 0


def test_gradcheck_features_and_opacities():
    d = torch.float64
    g = random_cloud(10, seed=11, dtype=d, spread=0.5, log_scale=(-1.6, -1.0), opacity_logit=(-1.0, 1.0), sh_degree=0)
    cam = random_camera(11, width=14, height=11, distance=(2.0, 2.5))
    feats = torch.randn(10, 2, dtype=d, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    logits = g.opacity_logits.clone().requires_grad_(True)
    sh = g.sh.clone().requires_grad_(True)

    def render(features, opacity_logits, sh_coeffs):
        cloud = type(g)(g.means, g.quats, g.log_scales, opacity_logits, sh_coeffs)
        out = rasterize(cloud, cam, features=features, background=(0.3, 0.3, 0.3))
        return out.rgb, out.alpha, out.features

    assert float(render(feats, logits, sh)[1].detach().mean()) > 0.1
    assert torch.autograd.gradcheck(render, (feats, logits, sh), eps=1e-6, atol=1e-5)


def anisotropic_projection(n: int, seed: int, width: int, height: int) -> tuple[Projection, torch.Tensor]:
    """Random screen-space Gaussians: thin and wide ellipses at any angle, some off-screen, opacities near alpha_min too."""
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(n, 2, generator=g) * torch.tensor([width + 20.0, height + 20.0]) - 10.0
    angle = torch.rand(n, generator=g) * torch.pi
    std = torch.exp(torch.empty(n, 2).uniform_(-1.0, 2.5, generator=g))  # 0.37-12 px per axis
    rot = torch.stack([torch.cos(angle), -torch.sin(angle), torch.sin(angle), torch.cos(angle)], -1).reshape(n, 2, 2)
    cov = rot @ torch.diag_embed(std**2 + 0.3) @ rot.transpose(1, 2)
    inv = torch.linalg.inv(cov.double()).float()
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    opacities = torch.where(
        torch.rand(n, generator=g) < 0.3, ALPHA_MIN * (1 + 0.05 * torch.rand(n, generator=g)), torch.rand(n, generator=g)
    )
    depths = torch.rand(n, generator=g) + 1.0
    depths[: n // 10] = depths[n // 10 : 2 * (n // 10)]  # ties: equal depths keep id order
    radii = torch.full((n, 2), 5, dtype=torch.int32)
    return Projection(means2d, conics, depths, radii), opacities


def per_pixel_entries(proj: Projection, opacities: torch.Tensor, width: int, height: int) -> tuple[list, list]:
    """Each pixel's (ids, weights) the slow way: every Gaussian at every pixel, depth order, no boxes."""
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    cx, cy = xs.reshape(-1).float() + 0.5, ys.reshape(-1).float() + 0.5
    t = torch.ones(len(cx), dtype=torch.float64)
    done = torch.zeros(len(cx), dtype=torch.bool)
    ids: list[list[int]] = [[] for _ in cx]
    weights: list[list[float]] = [[] for _ in cx]
    for i in torch.argsort(proj.depths, stable=True).tolist():
        if not (proj.visible[i] and opacities[i] >= ALPHA_MIN):
            continue
        a, b, c = proj.conics[i]
        dx, dy = proj.means2d[i, 0] - cx, proj.means2d[i, 1] - cy
        sigma = dx * (0.5 * a * dx + b * dy) + (0.5 * c) * dy * dy
        alpha = (opacities[i] * torch.exp(-sigma)).clamp(max=0.99)
        live = (sigma >= 0) & (alpha >= ALPHA_MIN) & ~done
        after = t * (1 - alpha.double())
        done |= live & (after <= 1e-4)
        for p in torch.nonzero(live & (after > 1e-4)).squeeze(1).tolist():
            ids[p].append(i)
            weights[p].append(float(alpha[p]) * float(t[p]))
        t = torch.where(live & ~done, after, t)
    return ids, weights


@pytest.mark.parametrize("seed", range(3))
def test_pixel_boxes_drop_no_contributing_pair(seed):
    w, h = 45, 37
    proj, opacities = anisotropic_projection(300, seed, w, h)
    ids = torch.arange(len(opacities))[opacities >= ALPHA_MIN]
    x0, x1, y0, y1 = pixel_boxes(proj, opacities, ids, w, h)
    # Every pixel centre where alpha reaches alpha_min (float64, no boxes) lies inside the Gaussian's box.
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    px, py = xs.reshape(-1), ys.reshape(-1)
    m, (a, b, c) = proj.means2d[ids].double(), proj.conics[ids].double().unbind(-1)
    dx, dy = m[:, :1] - (px.double() + 0.5), m[:, 1:] - (py.double() + 0.5)
    sigma = 0.5 * (a[:, None] * dx * dx + c[:, None] * dy * dy) + b[:, None] * dx * dy
    reach = opacities[ids, None].double() * torch.exp(-sigma) >= ALPHA_MIN * (1 - 1e-5)
    inside = (px >= x0[:, None]) & (px < x1[:, None]) & (py >= y0[:, None]) & (py < y1[:, None])
    assert int(reach.sum()) > 1000 and not (reach & ~inside).any()
    # The boxes are tight: a box holds not much more than the ellipse it bounds (4 / pi for a circle, more when thin).
    assert int(inside.sum()) < 3 * int(reach.sum())
    # And the compositor's entries are those of a per-pixel loop over every Gaussian, in the same order.
    entries = composite(proj, opacities, w, h)
    ref_ids, ref_weights = per_pixel_entries(proj, opacities, w, h)
    assert entries.offsets.diff().tolist() == [len(r) for r in ref_ids]
    assert entries.ids.tolist() == [i for r in ref_ids for i in r]
    ref_w = torch.tensor([x for r in ref_weights for x in r], dtype=torch.float64)
    assert float((entries.weights.double() - ref_w).abs().max()) < WEIGHT_ERROR_BOUND
    assert entries.stats["candidates"] >= len(entries.ids) and entries.stats["evaluated"] >= entries.stats["evaluations"]


def test_float32_weights_within_the_stated_bound(dense_view):
    g, cam = dense_view
    p32 = project_gaussians(g, cam)
    p64 = Projection(p32.means2d.double(), p32.conics.double(), p32.depths.double(), p32.radii)
    e32 = composite(p32, g.opacities, cam.width, cam.height)
    e64 = composite(p64, g.opacities.double(), cam.width, cam.height)
    assert torch.equal(e32.offsets, e64.offsets) and torch.equal(e32.ids, e64.ids)
    assert e32.weights.dtype == torch.float32 and e64.weights.dtype == torch.float64
    assert float((e32.weights.double() - e64.weights).abs().max()) < WEIGHT_ERROR_BOUND
    assert float((e32.transmittance.double() - e64.transmittance).abs().max()) < WEIGHT_ERROR_BOUND
    # Small steps and chunks (size classes split, many pixel slices, transmittance carried over many
    # depth chunks) and one chunk of every Gaussian (nothing culled) change the entries not at all and
    # the weights only by the rounding of a float64 prefix sum taken over other slices.
    small = composite(p32, g.opacities, cam.width, cam.height, step_elements=2_000, chunk_layers=0.5)
    whole = composite(p32, g.opacities, cam.width, cam.height, chunk_layers=math.inf)
    assert small.stats["steps"] > e32.stats["steps"] and small.stats["chunks"] > e32.stats["chunks"] > 1
    assert whole.stats["chunks"] == 1 and whole.stats["culled"] == 0 < e32.stats["culled"]
    assert e32.stats["candidates"] < whole.stats["candidates"]  # ended pixels' candidates were never sorted
    for other in (small, whole):
        for name in ("offsets", "ids", "falloffs"):
            assert torch.equal(getattr(other, name), getattr(e32, name)), name
        torch.testing.assert_close(other.weights, e32.weights, rtol=0, atol=1e-7)
        torch.testing.assert_close(other.transmittance, e32.transmittance, rtol=0, atol=1e-7)


# --------------------------------------------------------------------------- backends
def test_backend_selection_and_errors():
    g = random_cloud(10, seed=0)
    cam = random_camera(0, width=16, height=16)
    assert rasterize(g, cam, backend="auto").backend == "torch"  # CPU tensors: always torch
    with pytest.raises(ConfigError, match="unknown renderer backend"):
        rasterize(g, cam, backend="optix")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA"):
            rasterize(g, cam, backend="gsplat")
    with pytest.raises(ConfigError, match="sh_degree"):
        rasterize(g.with_sh_degree(1), cam, sh_degree=3)


def test_lower_sh_degree_uses_fewer_coefficients():
    g = random_cloud(80, seed=2)
    cam = random_camera(2, width=32, height=24)
    full = rasterize(g, cam).rgb
    dc = rasterize(g, cam, sh_degree=0).rgb
    truncated = rasterize(g.with_sh_degree(0), cam).rgb
    torch.testing.assert_close(dc, truncated)
    assert (full - dc).abs().max() > 1e-3


# --------------------------------------------------------------------------- cached contributions
@pytest.fixture(scope="module")
def dense_view():
    # ~40 contributors per pixel, most pixels opaque (T < 1e-3), up to ~85 deep.
    g = random_cloud(1500, seed=21, spread=0.8, log_scale=(-3.0, -1.5), opacity_logit=(0.0, 4.0))
    cam = random_camera(21, width=64, height=48)
    return g, cam


def test_render_cached_equals_rasterize(dense_view):
    g, cam = dense_view
    values = torch.rand(len(g), 4, generator=torch.Generator().manual_seed(1))
    full = rasterize(g, cam, features=values).features
    c = contributions(g, cam)
    cached = render_cached(c, values)
    torch.testing.assert_close(cached, full, rtol=0, atol=1e-5)  # complete lists: equal everywhere
    assert torch.all(c.dropped == 0) and c.k is None
    torch.testing.assert_close(c.transmittance, 1 - rasterize(g, cam).alpha.reshape(-1), rtol=0, atol=1e-5)

    share_above = float((c.transmittance >= 1e-3).float().mean())
    print(f"\ncomplete lists: {share_above:.1%} of pixels have residual transmittance >= 1e-3")

    # Capped lists: the error is bounded by the weight the cap dropped (values lie in [0, 1]).
    capped = contributions(g, cam, k=32)
    assert int(capped.counts.max()) <= 32 < int(c.counts.max())
    err = (render_cached(capped, values) - full).abs().amax(dim=-1).reshape(-1)
    assert torch.all(err <= capped.dropped + 1e-5)
    share_above = float((capped.residual >= 1e-3).float().mean())
    print(f"k=32: {share_above:.1%} of pixels have residual (background + dropped) >= 1e-3, max error {float(err.max()):.2e}")
    assert float(err.max()) > 1e-4, "a cap of 32 on ~85-deep lists must lose something somewhere"
    roomy = contributions(g, cam, k=128)  # deeper than any list here: nothing dropped
    assert torch.all(roomy.dropped == 0)
    torch.testing.assert_close(render_cached(roomy, values), full, rtol=0, atol=1e-5)


def test_cap_keeps_the_largest_weights_in_order(dense_view):
    g, cam = dense_view
    c = contributions(g, cam)
    k = 5
    capped = contributions(g, cam, k=k)
    counts = c.counts
    for p in torch.nonzero(counts > k).squeeze(1)[:50].tolist():
        ids = c.ids[c.offsets[p] : c.offsets[p + 1]]
        w = c.weights[c.offsets[p] : c.offsets[p + 1]]
        top = torch.sort(torch.topk(w, k).indices).values
        assert capped.ids[capped.offsets[p] : capped.offsets[p + 1]].tolist() == ids[top].tolist()
        assert float(capped.dropped[p]) == pytest.approx(float(w.sum() - w[top].sum()), abs=1e-6)
    kept_mass = capped.weights.sum()
    first_k_mass = sum(float(c.weights[c.offsets[p] : c.offsets[p] + min(k, int(counts[p]))].sum()) for p in range(c.num_pixels))
    assert float(kept_mass) >= first_k_mass - 1e-4


def test_render_cached_on_sampled_pixels(dense_view):
    g, cam = dense_view
    c = contributions(g, cam)
    values = torch.randn(len(g), 3)
    full = render_cached(c, values, background=torch.tensor([0.5, 0.0, -1.0])).reshape(-1, 3)
    pixels = torch.randperm(c.num_pixels, generator=torch.Generator().manual_seed(0))[:300]
    sub = render_cached(c, values, pixels=pixels, background=torch.tensor([0.5, 0.0, -1.0]))
    assert sub.shape == (300, 3)
    torch.testing.assert_close(sub, full[pixels], rtol=0, atol=1e-6)
    one_channel = render_cached(c, values[:, 0], pixels=pixels)
    assert one_channel.shape == (300,)
    with pytest.raises(ValueError, match="pixel indices"):
        render_cached(c, values, pixels=torch.tensor([c.num_pixels]))
    with pytest.raises(ValueError, match="rows"):
        render_cached(c, values[:-1])


def test_render_cached_gradients(dense_view):
    g, cam = dense_view
    c = contributions(g, cam)
    values = torch.randn(len(g), 2, dtype=torch.float64, requires_grad=True)
    target = torch.randn(cam.height, cam.width, 2, dtype=torch.float64)
    loss = ((render_cached(c, values) - target) ** 2).sum()
    (grad,) = torch.autograd.grad(loss, values)
    # Reference: the same linear map written as a dense matrix.
    dense = torch.zeros(c.num_pixels, len(g), dtype=torch.float64)
    dense.index_put_((c_rows(c), c.ids), c.weights.double(), accumulate=True)
    ref = 2 * dense.T @ (dense @ values.detach() - target.reshape(-1, 2))
    torch.testing.assert_close(grad, ref)
    # Sampled pixels: gradients reach only the Gaussians those pixels see.
    pixels = torch.arange(0, c.num_pixels, 97)
    (g_sub,) = torch.autograd.grad(render_cached(c, values, pixels=pixels).sum(), values)
    torch.testing.assert_close(g_sub, dense[pixels].sum(0)[:, None].expand(-1, 2))
    probe = values[:, :1].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: render_cached(c, v, pixels=pixels[:20]), (probe,), fast_mode=True)


def test_backproject_is_the_transpose(dense_view):
    g, cam = dense_view
    c = contributions(g, cam)
    dense = torch.zeros(c.num_pixels, len(g), dtype=torch.float64)
    dense.index_put_((c_rows(c), c.ids), c.weights.double(), accumulate=True)
    mask = torch.zeros(cam.height, cam.width, dtype=torch.bool)
    mask[10:30, 20:40] = True
    support = c.backproject(mask)
    assert support.shape == (len(g),)
    torch.testing.assert_close(support.double(), dense.T @ mask.reshape(-1).double(), rtol=1e-5, atol=1e-6)
    total = c.backproject(torch.ones(c.num_pixels, 2))
    assert total.shape == (len(g), 2)
    torch.testing.assert_close(total[:, 0].double(), dense.sum(0), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expected"):
        c.backproject(torch.ones(7))


def c_rows(c: Contributions) -> torch.Tensor:
    return torch.repeat_interleave(torch.arange(c.num_pixels), c.counts)


def test_contributions_round_trip(tmp_path, dense_view):
    g, cam = dense_view
    for c in (contributions(g, cam), contributions(g, cam, k=6)):
        back = Contributions.from_bytes(c.to_bytes())
        assert (back.width, back.height, back.num_gaussians, back.k) == (c.width, c.height, c.num_gaussians, c.k)
        for name in ("offsets", "ids", "weights", "transmittance", "dropped"):
            assert torch.equal(getattr(back, name), getattr(c, name)), name
        uri = str(tmp_path / f"view_{c.k}.npz")
        c.save(uri)
        values = torch.rand(len(g))
        torch.testing.assert_close(Contributions.load(uri).render(values), c.render(values), rtol=0, atol=0)


def test_corrupt_contributions_file_is_a_format_error(tmp_path, dense_view):
    g, cam = dense_view
    good = contributions(g, cam).to_bytes()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(FormatError, match="bad.npz: not a contributions file"):
        Contributions.load(str(bad))
    import io

    z = dict(np.load(io.BytesIO(good)))
    z["ids"] = z["ids"] + 10_000
    buf = io.BytesIO()
    np.savez(buf, **z)
    bad.write_bytes(buf.getvalue())
    with pytest.raises(FormatError, match="ids outside"):
        Contributions.load(str(bad))


def test_group_alphas_are_each_group_rendered_alone():
    """Order-free accumulated opacity per group = the alpha of the group rendered alone (where the
    stopping rule has not ended the pixel), and the same pixels at any threshold up to 0.99."""
    from trackref3d.render.composite import group_alphas

    g = random_cloud(400, seed=5, spread=1.2, log_scale=(-3.5, -1.5), opacity_logit=(-1.0, 6.0))
    cam = random_camera(5, width=64, height=48)
    groups = torch.arange(400) % 4 - 1  # group -1 (no group) and groups 0-2
    alone = group_alphas(project_gaussians(g, cam), g.opacities, groups, 3, 64, 48)
    assert alone.shape == (3, 48, 64)
    for k in range(3):
        ref = rasterize(g.subset(torch.nonzero(groups == k).squeeze(1)), cam, backend="torch").alpha
        assert 0.1 < float((ref >= 0.5).float().mean()) < 0.9
        unstopped = ref < 0.99
        torch.testing.assert_close(alone[k][unstopped], ref[unstopped], rtol=0, atol=1e-5)
        for threshold in (0.1, 0.5, 0.9):
            assert torch.equal(alone[k] >= threshold, ref >= threshold)
