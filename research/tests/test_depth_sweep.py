"""Closed-form checks of the depth sweep of ``research.diagnostics`` (issue 14): a fronto-parallel
textured plane seen after a sideways translation, so the source is the target shifted by a known
number of pixels and scaling the depth by (1 + e) scales that shift by 1 / (1 + e)."""

import numpy as np
import pytest
import torch

from recon import losses
from research.diagnostics import (DEPTH_OFFSETS, depth_regions, depth_sweep, fill_outside, per_pixel_minimum)

H, W, Z, FX, TX = 24, 40, 50.0, 100.0, 2.0  # shift = FX * TX / Z = 4 px at the true depth
SHIFT = FX * TX / Z


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.2, 0.7, size=(3, H, W))
    tgt = np.empty_like(src)
    tgt[:, :, : W - 4] = src[:, :, 4:]  # target(u) = source(u + 4)
    tgt[:, :, W - 4:] = src[:, :, -1:]  # out of view there (not tested)
    K = torch.tensor([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], dtype=torch.float64)[None]
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 0, 3] = TX  # target points -> source camera: x + TX
    depth = torch.full((1, 1, H, W), Z, dtype=torch.float64)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)[None]  # noqa: E731
    return f(src), f(tgt), depth, T, K


# pixels whose 3x3 window stays inside both images for every e (largest shift 4 / 0.8 = 5 px)
TESTED = np.zeros((H, W), bool)
TESTED[:, 1:W - 7] = True


def _at(curves, e):
    return curves[int(np.argmin(np.abs(DEPTH_OFFSETS - e)))]


def test_l1_curves_match_closed_form_interpolation():
    src, tgt, depth, T, K = _scene()
    curves = depth_sweep(src, {"none": tgt}, depth, T, K, alpha=0.0)["none"].numpy()
    s = src[0].double().numpy()
    for i, e in enumerate(DEPTH_OFFSETS):
        x = np.arange(W) + SHIFT / (1 + e)  # where each target pixel samples the source
        x0 = np.floor(x).astype(int).clip(0, W - 1)
        x1 = (x0 + 1).clip(0, W - 1)
        w1 = x - np.floor(x)
        warped = s[:, :, x0] * (1 - w1) + s[:, :, x1] * w1
        expected = np.abs(warped - tgt[0].double().numpy()).mean(0)
        np.testing.assert_allclose(curves[i][TESTED], expected[TESTED], atol=2e-6)


def test_argmin_is_the_true_depth_without_brightness_change():
    src, tgt, depth, T, K = _scene()
    curves = depth_sweep(src, {"none": tgt}, depth, T, K)["none"]
    assert float(_at(curves, 0.0)[TESTED].max()) < 1e-5  # float32 sampling
    argmin, curvature, at_edge = per_pixel_minimum(DEPTH_OFFSETS, curves)
    assert not at_edge[TESTED].any()
    assert (curves.argmin(0)[TESTED] == int(np.argmin(np.abs(DEPTH_OFFSETS)))).all()  # the lowest sample: e = 0
    # the parabola refines a kinked (|shift|-like) minimum to a fraction of the 1e-2 step
    assert float(argmin[TESTED].abs().max()) < 4e-3
    assert float(curvature[TESTED].min()) > 0
    # the sweep's Phi at e = 0 is the training Phi of the source registered by the 4 px flow
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0] = SHIFT
    from recon import geometry

    direct = losses.photometric_error(geometry.warp_by_flow(src, flow), tgt)[0, 0].double()
    np.testing.assert_allclose(_at(curves, 0.0)[TESTED].numpy(), direct[TESTED].numpy(), atol=1e-6)


def test_brightness_change_raises_the_loss_and_gt_calibration_removes_it():
    src, tgt, depth, T, K = _scene(1)
    gain = 1.25
    changed = tgt.clone()
    changed[..., : W // 2] *= gain  # a multiplicative brightness change on the left half (max 0.875)
    C = tgt - changed  # the perfect calibration: -(gain - 1) I_t on the left, 0 on the right
    ones = torch.ones(1, 1, H, W)
    refined = {"none": changed, "gt": losses.calibrate_brightness(changed, C, ones)}
    curves = depth_sweep(src, refined, depth, T, K)
    left, right = TESTED.copy(), TESTED.copy()
    left[:, W // 2 - 1:] = False  # away from the seam by the SSIM window
    right[:, : W // 2 + 1] = False
    none0, gt0 = _at(curves["none"], 0.0), _at(curves["gt"], 0.0)
    assert float(none0[left].mean()) > 0.02  # L1 alone: 0.15 * 0.25 * mean(I_t) ~ 0.017, SSIM adds
    assert float(none0[right].max()) < 1e-5
    assert float(gt0[TESTED].max()) < 1e-5  # float32 sampling
    argmin, _, at_edge = per_pixel_minimum(DEPTH_OFFSETS, curves["gt"])
    assert not at_edge[TESTED].any() and float(argmin[TESTED].abs().max()) < 4e-3
    assert (curves["gt"].argmin(0)[TESTED] == int(np.argmin(np.abs(DEPTH_OFFSETS)))).all()


def test_per_pixel_minimum_of_parabolas_is_exact():
    rng = np.random.default_rng(2)
    e0 = torch.as_tensor(rng.uniform(-0.15, 0.15, size=(5, 6)))
    a = torch.as_tensor(rng.uniform(0.5, 3.0, size=(5, 6)))
    off = torch.as_tensor(DEPTH_OFFSETS).view(-1, 1, 1)
    argmin, curvature, at_edge = per_pixel_minimum(DEPTH_OFFSETS, a * (off - e0) ** 2 + 0.1)
    assert not at_edge.any()
    np.testing.assert_allclose(argmin.numpy(), e0.numpy(), atol=1e-9)
    np.testing.assert_allclose(curvature.numpy(), 2 * a.numpy(), rtol=1e-9)
    # a minimum beyond the sweep is flagged and clamped to the grid's end
    argmin, curvature, at_edge = per_pixel_minimum(DEPTH_OFFSETS, (off - 0.5) ** 2 + 0 * e0)
    assert at_edge.all() and torch.allclose(argmin, torch.full_like(argmin, 0.2)) and (curvature == 0).all()


def test_fill_outside_feathers_two_rings_and_keeps_the_visible_values():
    C = torch.full((1, 3, 12, 12), 0.3)
    vis = torch.zeros(1, 1, 12, 12)
    vis[..., :, :5] = 1
    out = fill_outside(C, vis, rings=2)
    assert torch.allclose(out[..., :, :7], torch.full_like(out[..., :, :7], 0.3))
    assert (out[..., :, 7:] == 0).all()


@pytest.mark.parametrize("band", [1, 2])
def test_depth_regions_partition_the_valid_pixels(band):
    vis = torch.ones(20, 30)
    vis[:, 25:] = 0
    V = vis.clone()
    V[5:8, 10:12] = 0
    spec = torch.zeros(3, 20, 30)
    spec[:, 10:, :] = 0.1
    r = depth_regions(vis, V, spec, torch.ones(20, 30), band=band)
    parts = r["border"].int() + r["vis_edge"].int() + r["interior"].int()
    assert torch.equal(parts > 0, r["all"]) and int(parts.max()) == 1
    assert torch.equal(r["specular"] | r["non_specular"], r["all"]) and not (r["specular"] & r["non_specular"]).any()
    assert r["vis_edge"][6, 10 - band] and not r["interior"][6, 10 - band]
    assert r["interior"][15, 15] and not r["all"][15, 26]


def test_restoring_slope_and_tile_minimum_of_parabolas():
    from research.diagnostics import block_minimum, image_minimum, restoring_slope

    off = torch.as_tensor(DEPTH_OFFSETS).view(-1, 1, 1)
    centre = torch.zeros(32, 48, dtype=torch.float64)
    centre[:16, :16], centre[16:, 32:] = 0.12, -0.05  # two tiles off the truth, the rest at it
    curves = 2.0 * (off - centre) ** 2
    slope, sides = restoring_slope(DEPTH_OFFSETS, curves, 0.10)
    # at the truth both sides pull back with 2 a 0.1 = 0.4; with the minimum at 0.12, +0.1 is pulled away
    assert torch.allclose(slope[20, 20], torch.tensor(0.4, dtype=torch.float64)) and sides[20, 20] == 1
    assert sides[0, 0] == 0.5 and torch.allclose(slope[0, 0], torch.tensor(0.4, dtype=torch.float64))
    mask = torch.ones(32, 48, dtype=torch.bool)
    argmin, at_edge = block_minimum(DEPTH_OFFSETS, curves, mask, block=16)
    np.testing.assert_allclose(argmin, [0.12, 0, 0, 0, 0, -0.05], atol=1e-9)
    assert not at_edge.any()
    mask[:, 24:] = False  # tiles with under half their pixels in the mask are dropped
    assert block_minimum(DEPTH_OFFSETS, curves, mask, block=16)[0].size == 4
    e, edge = image_minimum(DEPTH_OFFSETS, curves, torch.ones(32, 48, dtype=torch.bool))
    assert not edge and abs(e - float(centre.mean())) < 1e-9  # the mean of parabolas of equal width
