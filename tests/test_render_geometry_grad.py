"""Geometry gradients of the torch renderer (means, log-scales, rotations): against gsplat's pure-torch
reference (its projection, and a per-pixel compositor over it differentiated by autograd) and against
central finite differences, in float64 on a few dozen Gaussians."""

from __future__ import annotations

import pytest
import torch

from trackref3d.render import covariances, project, rasterize
from trackref3d.render.projection import camera_matrices
from trackref3d.scene.gaussians import GaussianCloud

from render_reference import brute_force_render, random_camera, random_cloud

D = torch.float64


def _leaves(g: GaussianCloud) -> tuple[torch.Tensor, ...]:
    return tuple(t.detach().clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh))


def _weights(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    return torch.randn(*shape, dtype=D, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("seed", range(3))
def test_projection_gradients_match_gsplat_reference(seed):
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    g = random_cloud(40, seed=seed, dtype=D)
    cam = random_camera(seed, width=64, height=48)
    viewmat, K = camera_matrices(cam, dtype=D)
    w_mu, w_conic, w_depth = _weights((40, 2), seed), _weights((40, 3), seed + 1), _weights((40,), seed + 2)

    def grads(ours: bool) -> tuple[torch.Tensor, ...]:
        means, quats, log_scales = (t.detach().clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales))
        if ours:
            proj = project(means, covariances(quats, log_scales.exp()), viewmat, K, cam.width, cam.height)
            mu, conics, depths, radii = proj.means2d, proj.conics, proj.depths, proj.radii
        else:
            covars, _ = _quat_scale_to_covar_preci(quats, log_scales.exp(), compute_preci=False)
            radii, mu, depths, conics, _ = _fully_fused_projection(means, covars, viewmat[None], K[None], cam.width, cam.height)
            radii, mu, depths, conics = radii[0], mu[0], depths[0], conics[0]
        visible = (radii > 0).all(-1)
        loss = ((w_mu * mu).sum(-1) + (w_conic * conics).sum(-1) + w_depth * depths)[visible].sum()
        return torch.autograd.grad(loss, (means, quats, log_scales))

    ours, reference = grads(True), grads(False)
    for name, a, b in zip(("means", "quats", "log_scales"), ours, reference):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)


@pytest.mark.parametrize("seed", range(2))
def test_render_gradients_match_gsplat_reference_compositing(seed):
    """Every parameter's gradient of a weighted sum of colour and alpha: ours vs autograd through
    gsplat's projection and a per-pixel front-to-back compositor (tests/render_reference.py)."""
    g = random_cloud(30, seed=20 + seed, dtype=D, spread=0.6, log_scale=(-2.5, -1.2), sh_degree=1)
    cam = random_camera(20 + seed, width=32, height=24)
    w_rgb, w_alpha = _weights((24, 32, 3), seed), _weights((24, 32), seed + 1)

    def grads(ours: bool) -> tuple[torch.Tensor, ...]:
        leaves = _leaves(g)
        cloud = GaussianCloud(*leaves)
        if ours:
            out = rasterize(cloud, cam, background=(0.2, 0.3, 0.4))
            rgb, alpha = out.rgb, out.alpha
        else:
            rgb, _, alpha, _ = brute_force_render(cloud, cam, background=(0.2, 0.3, 0.4))
        loss = (w_rgb * rgb).sum() + (w_alpha * alpha).sum()
        return torch.autograd.grad(loss, leaves)

    ours, reference = grads(True), grads(False)
    for name, a, b in zip(("means", "quats", "log_scales", "opacity_logits", "sh"), ours, reference):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10, msg=name)


def test_geometry_gradients_match_finite_differences():
    """Central differences, step 1e-6, float64, along 6 random unit directions of each of the means,
    rotations and log-scales (24 Gaussians, all moved at once): every directional derivative within
    1e-6 + 1e-4 |numerical| of autograd's."""
    g = random_cloud(24, seed=7, dtype=D, spread=0.5, log_scale=(-2.0, -1.2), opacity_logit=(-1.0, 2.0), sh_degree=1)
    cam = random_camera(7, width=20, height=16, distance=(2.0, 2.5))
    w_rgb, w_alpha = _weights((16, 20, 3), 3), _weights((16, 20), 4)

    def loss(means, quats, log_scales):
        cloud = GaussianCloud(means, quats, log_scales, g.opacity_logits, g.sh)
        out = rasterize(cloud, cam, background=(0.3, 0.3, 0.3))
        return (w_rgb * out.rgb).sum() + (w_alpha * out.alpha).sum()

    leaves = _leaves(g)[:3]
    analytic = torch.autograd.grad(loss(*leaves), leaves)
    with torch.no_grad():
        assert float(rasterize(g, cam).alpha.mean()) > 0.2  # the Gaussians cover the view
        base = [t.detach() for t in leaves]
        rng = torch.Generator().manual_seed(0)
        eps = 1e-6
        for i, name in enumerate(("means", "quats", "log_scales")):
            assert analytic[i].abs().max() > 0, name
            for _ in range(6):
                u = torch.randn(base[i].shape, dtype=D, generator=rng)
                u /= u.norm()
                plus = [b + eps * u if j == i else b for j, b in enumerate(base)]
                minus = [b - eps * u if j == i else b for j, b in enumerate(base)]
                numerical = float(loss(*plus) - loss(*minus)) / (2 * eps)
                assert abs(numerical - float((analytic[i] * u).sum())) <= 1e-6 + 1e-4 * abs(numerical), name


def test_geometry_gradients_leave_the_image_unchanged():
    g = random_cloud(120, seed=5)
    cam = random_camera(5, width=40, height=30)
    plain = rasterize(g, cam)
    means, quats, log_scales, logits, sh = _leaves(g)
    graded = rasterize(GaussianCloud(means, quats, log_scales, logits, sh), cam)
    for a, b in [(plain.rgb, graded.rgb), (plain.alpha, graded.alpha), (plain.depth, graded.depth)]:
        torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=2e-6)
    assert plain.projection is not None and not plain.projection.means2d.requires_grad
    assert graded.projection is not None and graded.projection.means2d.requires_grad
    graded.projection.means2d.retain_grad()  # what a densification strategy reads
    graded.rgb.sum().backward()
    assert graded.projection.means2d.grad is not None
    assert graded.projection.means2d.grad[graded.projection.visible].abs().sum() > 0
    for t in (means, quats, log_scales):
        assert t.grad is not None and t.grad.abs().sum() > 0
