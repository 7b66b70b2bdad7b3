"""Closed-form checks of ``research.diagnostics.objective_at_geometries`` (issue 14): the data term at
the trained and at the true geometry, on a fronto-parallel textured plane seen after a sideways
translation (the target is the source shifted by FX * TX / Z = 4 px)."""

import numpy as np
import pytest
import torch

from recon import losses
from research.diagnostics import objective_at_geometries, warped_data_term

H, W, Z, FX, TX = 24, 40, 50.0, 100.0, 2.0
SHIFT = int(FX * TX / Z)


def _pair(offset=0.0, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0.2, 0.7, size=(3, H, W))
    tgt = np.repeat(src[:, :, -1:], W, axis=2)  # columns whose source point is out of view: border padding
    tgt[:, :, : W - SHIFT] = src[:, :, SHIFT:]
    tgt = tgt + offset  # a uniform brightness change (the "lighting")
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)[None]  # noqa: E731
    K = torch.tensor([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1]], dtype=torch.float64)[None]
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 0, 3] = TX
    change = torch.full((1, 3, H, W), offset)
    return {"source": f(src), "target": f(tgt), "depth": torch.full((1, 1, H, W), Z), "T_src_tgt": T, "K": K,
            "lighting": change, "brightness": change}


class FakePredictor:
    """A DepthNet of constant depth and a PoseNet of a fixed sideways motion, in network units."""

    def __init__(self, depth, tx):
        self.d, self.tx = depth, tx

    def depth(self, images):
        return torch.full((images.shape[0], 1, H, W), self.d)

    def relative_poses(self, source, target):
        T = torch.eye(4, dtype=torch.float64).repeat(source.shape[0], 1, 1)
        T[:, 0, 3] = self.tx
        return T


def test_data_term_is_the_mean_of_phi_of_the_hand_warped_source():
    gt = _pair()
    d = warped_data_term(gt["source"], gt["target"], gt["depth"], gt["T_src_tgt"], gt["K"])
    # the true warp is an integer shift with border padding: the warped source is the target itself
    assert d.shape == (1,) and d[0] < 1e-6
    shifted = torch.cat([gt["source"][..., 1:], gt["source"][..., -1:]], -1)  # a 1 px shift: depth 4/1 x Z
    expected = losses.photometric_error(shifted, gt["target"]).mean().item()
    got = warped_data_term(gt["source"], gt["target"], gt["depth"] * 4.0, gt["T_src_tgt"], gt["K"])[0]
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_right_geometry_in_network_units_scores_as_the_truth():
    gt = _pair()
    # depth and motion both twice the truth: the same warp; the swaps convert through the depth ratio
    res = objective_at_geometries(FakePredictor(2 * Z, 2 * TX), gt)["none"]
    for g in ("trained", "gt", "gt_depth_net_pose", "net_depth_gt_pose"):
        assert res[g][0] < 1e-6, g


def test_a_wrong_motion_is_seen_and_blamed_on_posenet():
    gt = _pair()
    # DepthNet right up to scale (2 x Z), PoseNet's motion twice too long for that scale
    res = objective_at_geometries(FakePredictor(2 * Z, 4 * TX), gt)["none"]
    assert res["gt"][0] < 1e-6
    assert res["trained"][0] > 0.01
    assert res["net_depth_gt_pose"][0] < 1e-6  # the network's depth in mm (x 0.5) with the true motion
    assert res["gt_depth_net_pose"][0] > 0.01  # the network's motion in mm (x 0.5) is 2 TX: wrong


def test_oracle_target_removes_a_uniform_brightness_change():
    gt = _pair(offset=0.1)
    res = objective_at_geometries(FakePredictor(Z, TX), gt)
    assert res["none"]["gt"][0] > 0.01  # the change alone costs the true geometry
    assert res["oracle"]["gt"][0] < 1e-5 and res["gt_full"]["gt"][0] < 1e-5


def test_motion_errors_closed_form():
    from research.diagnostics import motion_errors

    def T(angle_deg, t):
        a = np.deg2rad(angle_deg)
        M = np.eye(4)
        M[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]  # about y
        M[:3, 3] = t
        return M

    net = torch.tensor(np.stack([T(0.1, [0.01, 0, 0]), T(1.0, [0, 0.02, 0])]))
    gt = torch.tensor(np.stack([T(1.0, [2.0, 0, 0]), T(1.0, [2.0, 0, 0])]))
    e = motion_errors(net, gt, torch.tensor([100.0, 100.0]))
    np.testing.assert_allclose(e["rotation_error_deg"], [0.9, 0.0], atol=1e-9)
    np.testing.assert_allclose(e["rotation_net_deg"], [0.1, 1.0], atol=1e-9)
    np.testing.assert_allclose(e["rotation_gt_deg"], [1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(e["translation_direction_error_deg"], [0.0, 90.0], atol=1e-6)
    np.testing.assert_allclose(e["translation_length_ratio"], [0.5, 1.0], atol=1e-12)


def _rot(axis, angle_deg, t=(0.0, 0.0, 0.0)):
    """4x4 with the rotation of ``angle_deg`` about the unit ``axis`` (Rodrigues by hand) and ``t``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    M = np.eye(4)
    M[:3, :3] = np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx
    M[:3, 3] = t
    return M


def test_rotation_along_gt_is_the_share_of_the_true_rotation_turned():
    from research.diagnostics import rotation_along_gt

    gt = torch.tensor(np.stack([_rot([0, 1, 0], 1.0)] * 4))
    net = torch.tensor(np.stack([_rot([0, 1, 0], 0.5), _rot([0, 1, 0], -1.0), _rot([1, 0, 0], 1.0),
                                 _rot([1, 1, 0], 2 ** 0.5)]))
    # half the angle; the opposite way; a perpendicular axis; sqrt(2) deg about the diagonal = 1 deg about y + 1 about x
    np.testing.assert_allclose(rotation_along_gt(net, gt), [0.5, -1.0, 0.0, 1.0], atol=1e-9)


class RotatingPredictor:
    """PoseNet: a fixed rotation about y and a translation (network units); DepthNet: GT / 4."""

    def __init__(self, angle_deg, t, gt_depth):
        self.T, self.d = torch.tensor(_rot([0, 1, 0], angle_deg, t))[None], gt_depth

    def depth(self, images):
        return self.d / 4

    def relative_poses(self, source, target):
        return self.T.repeat(source.shape[0], 1, 1)


def test_motion_scores_of_a_posenet_that_turns_a_tenth():
    """The GT pair turns 1 deg about y and moves 2 mm along x; the PoseNet turns 0.1 deg and moves
    0.25 network units along x, i.e. 1 mm at DepthNet's scale of 1/4 (GT = 4 x DepthNet)."""
    from research.diagnostics import motion_scores

    gt = _pair()
    gt["T_src_tgt"] = torch.tensor(_rot([0, 1, 0], 1.0, (2.0, 0, 0)))[None]
    s = motion_scores(RotatingPredictor(0.1, (0.25, 0, 0), gt["depth"]), gt)
    np.testing.assert_allclose(s["pose_rotation_deg"], [0.1], atol=1e-9)
    np.testing.assert_allclose(s["gt_rotation_deg"], [1.0], atol=1e-9)
    np.testing.assert_allclose(s["pose_rotation_error_deg"], [0.9], atol=1e-9)
    np.testing.assert_allclose(s["pose_rotation_along_gt"], [0.1], atol=1e-9)
    np.testing.assert_allclose(s["pose_translation_direction_error_deg"], [0.0], atol=1e-6)
    np.testing.assert_allclose(s["pose_translation_length_ratio"], [0.5], atol=1e-6)


def _slanted_pair(angle_deg=1.0, h=48, w=64, f=60.0):
    """A smooth texture on a surface whose depth runs from 30 mm (top row) to 90 (bottom), seen
    after a pure turn of ``angle_deg`` about the camera's y axis: target = source sampled at the
    rotation's pixels. A sideways translation shifts near rows more than far ones, so it cannot
    stand in for the turn here (on a fronto-parallel plane it nearly could)."""
    import torch.nn.functional as F

    from recon import geometry

    g = torch.Generator().manual_seed(0)
    src = F.avg_pool2d(torch.rand(1, 3, h + 8, w + 8, generator=g), 5, 1)[..., :h, :w] * 0.6 + 0.2
    depth = torch.linspace(30, 90, h).view(1, 1, h, 1).expand(1, 1, h, w).contiguous()
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float64)[None]
    T = torch.tensor(_rot([0, 1, 0], angle_deg))[None]
    pix, _ = geometry.rigid_flow_pixels(depth.double(), T, K)
    tgt = geometry.sample(src, pix.float(), padding_mode="border")
    return src, tgt, depth, K, T


def test_fit_motion_recovers_a_turn_the_objective_can_tell_from_a_translation():
    from research.diagnostics import fit_motion, motion_errors, warped_data_term

    src, tgt, depth, K, T = _slanted_pair(1.0)
    start = torch.eye(4, dtype=torch.float64)[None]
    fit = fit_motion(src, tgt, depth, K, start, steps=150, lr=0.02)
    e = motion_errors(fit, T, torch.ones(1))
    assert e["rotation_net_deg"][0] == pytest.approx(1.0, abs=0.05)
    assert e["rotation_error_deg"][0] < 0.05 and fit[0, :3, 3].norm() < 0.05  # mm: no translation needed
    # without rotation the best translation is left with a larger data term than the true turn's
    flat = fit_motion(src, tgt, depth, K, start, rotation=False, steps=150, lr=0.02)
    assert motion_errors(flat, T, torch.ones(1))["rotation_net_deg"][0] < 0.01
    d_true, d_flat = warped_data_term(src, tgt, depth, T, K)[0], warped_data_term(src, tgt, depth, flat, K)[0]
    assert d_flat > 2 * d_true + 1e-3
