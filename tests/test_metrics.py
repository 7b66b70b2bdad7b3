"""recon.metrics / recon.stats against hand-computed values and closed-form cases."""

import math

import numpy as np
import pytest
import trimesh

from recon import metrics as M
from recon.stats import ci95, paired_tests, summarize


# --------------------------------------------------------------------------- depth
def test_depth_metrics_hand_computed():
    gt = np.array([[10.0, 10.0, 10.0, 10.0]])
    pred = np.array([[10.0, 12.0, 14.0, 20.0]])  # ratios 1, 1.2, 1.4, 2
    m = M.depth_metrics(pred, gt, median_scaling=False)
    assert m["abs_rel"] == pytest.approx((0 + 0.2 + 0.4 + 1.0) / 4)  # |d*-d|/d* = 0, 2/10, 4/10, 10/10
    assert m["sq_rel"] == pytest.approx((0 + 4 + 16 + 100) / 10 / 4)  # = 3.0
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 4 + 16 + 100) / 4))  # sqrt(30)
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.2) ** 2 + math.log(1.4) ** 2 + math.log(2) ** 2) / 4))
    assert m["a1"] == 0.5  # 1, 1.2 < 1.25
    assert m["a2"] == 0.75  # 1.4 < 1.5625
    assert m["a3"] == 0.75  # 2 > 1.953125


def test_median_scale_and_scaled_metrics():
    gt = np.array([[10.0, 10.0, 10.0, 10.0]])
    pred = np.array([[10.0, 12.0, 14.0, 20.0]])
    mask = np.ones_like(gt, bool)
    assert M.median_scale(pred, gt, mask) == pytest.approx(10.0 / 13.0)  # median(pred) = (12+14)/2
    m = M.depth_metrics(pred, gt)
    scaled = pred[0] * 10 / 13
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs(10 - scaled) / 10))


def test_gt_validity_and_clamping():
    # pixel 1 has no GT, pixel 2 is above max_depth: only pixels 0 and 3 count
    gt = np.array([[100.0, 0.0, 200.0, 10.0]])
    pred = np.array([[300.0, 5.0, 5.0, 10.0]])
    m = M.depth_metrics(pred, gt, max_depth=150, median_scaling=False)
    # pred 300 is clamped to 150: abs_rel = (|100-150|/100 + 0) / 2
    assert m["abs_rel"] == pytest.approx(0.25)
    assert m["rmse"] == pytest.approx(math.sqrt(50**2 / 2))


@pytest.mark.parametrize("c", [0.01, 0.37, 3.0, 250.0])
def test_constant_multiple_perfect_only_with_median_scaling(c):
    rng = np.random.default_rng(1)
    gt = rng.uniform(5, 140, (12, 16))
    m = M.depth_metrics(gt * c, gt)
    assert m["abs_rel"] == pytest.approx(0, abs=1e-12) and m["rmse"] == pytest.approx(0, abs=1e-9)
    assert m["a1"] == 1.0
    raw = M.depth_metrics(gt * c, gt, median_scaling=False)
    assert raw["abs_rel"] > 0.05


def test_prediction_resized_bilinear_to_gt_size():
    import cv2

    rng = np.random.default_rng(2)
    gt = rng.uniform(20, 100, (24, 32))
    pred = rng.uniform(20, 100, (12, 16))
    up = cv2.resize(pred, (32, 24), interpolation=cv2.INTER_LINEAR)
    expected = M.depth_errors(gt.ravel(), up.ravel())
    got = M.depth_metrics(pred, gt, median_scaling=False)
    for k in M.DEPTH_METRICS:
        assert got[k] == pytest.approx(expected[k])


def test_nonfinite_prediction_counted_and_excluded():
    gt = np.full((4, 4), 10.0)
    pred = np.full((4, 4), 10.0)
    pred[0, 0], pred[1, 2] = np.nan, np.inf
    pred[3, 3] = 20.0
    f = M.prepare_depth_frame(pred, gt, median_scaling=False)
    assert f.n_nonfinite_input == 2 and f.n_excluded == 2 and f.n_valid == 14
    m = M.depth_errors(gt[f.mask], f.pred[f.mask])
    assert m["abs_rel"] == pytest.approx(1.0 / 14)  # only pixel (3,3) is wrong, by 100%


def test_frame_without_valid_gt_reports_problem():
    f = M.prepare_depth_frame(np.ones((3, 3)), np.zeros((3, 3)))
    assert f.problem and f.n_gt_valid == 0
    with pytest.raises(ValueError):
        M.depth_metrics(np.ones((3, 3)), np.zeros((3, 3)))


# --------------------------------------------------------------------------- pose helpers
def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _poses(R, t):
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def _random_trajectory(n, rng):
    R = np.stack([_rot(rng.normal(size=3), 0.05 * i) for i in range(n)])
    t = np.cumsum(rng.normal(size=(n, 3)), axis=0) * 3.0
    return _poses(R, t)


def _apply_sim3(T, s, R, t):
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(30, 3))
    R = _rot([1, 2, 3], 0.8)
    Y = 2.5 * X @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t_est = M.umeyama_alignment(X, Y)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t_est, [1.0, -2.0, 0.5], atol=1e-10)
    # a reflection in the data must still give a proper rotation
    s2, R2, _ = M.umeyama_alignment(X, X * [1, 1, -1])
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_ate_invariant_to_global_similarity():
    rng = np.random.default_rng(4)
    gt = _random_trajectory(20, rng)
    pred = gt.copy()
    pred[:, :3, 3] += rng.normal(scale=0.3, size=(20, 3))
    pred[:, :3, :3] = pred[:, :3, :3] @ np.stack([_rot(rng.normal(size=3), 0.02) for _ in range(20)])
    moved = _apply_sim3(pred, 0.013, _rot([0.3, -1, 2], 2.1), np.array([40.0, -7.0, 3.0]))
    a, b = M.ate_snippets(pred, gt), M.ate_snippets(moved, gt)
    np.testing.assert_allclose(a.ate, b.ate, rtol=1e-9)
    np.testing.assert_allclose(a.re, b.re, atol=1e-9)
    assert a.ate.mean() > 0
    assert M.ate_sim3(moved, gt) == pytest.approx(M.ate_sim3(pred, gt), rel=1e-9)
    # and a perfect prediction up to similarity scores zero
    assert M.ate_sim3(_apply_sim3(gt, 7.0, _rot([1, 0, 0], 1.0), np.ones(3)), gt) == pytest.approx(0, abs=1e-9)


def test_snippet_ate_known_perturbation():
    d = 0.1
    gt = _poses(np.eye(3), np.array([[j, 0.0, 0.0] for j in range(5)]))
    e = np.array([0, d, -d, d, -d])  # z noise, orthogonal to every GT position
    pred = _poses(np.eye(3), np.array([[j, 0.0, e[j]] for j in range(5)]))
    # s = sum g.p / sum |p|^2 = 30 / (30 + 4 d^2); error_j = (s-1) g_j + s e_j, orthogonal parts
    s = 30 / (30 + 4 * d**2)
    sq = (s - 1) ** 2 * 30 + s**2 * 4 * d**2
    r = M.ate_snippets(pred, gt, snippet=5)
    assert len(r.ate) == 1
    assert r.scale[0] == pytest.approx(s)
    assert r.ate[0] == pytest.approx(math.sqrt(sq / 5))
    assert r.ate_sfmlearner[0] == pytest.approx(math.sqrt(sq) / 5)
    assert r.re[0] == pytest.approx(0, abs=1e-12)


def test_snippet_rotation_error_known():
    theta = 0.03
    gt = _poses(np.eye(3), np.array([[j, 0.0, 0.0] for j in range(6)]))
    pred = gt.copy()
    pred[1:, :3, :3] = _rot([0, 0, 1], theta)  # every frame after the first rotated by theta
    r = M.ate_snippets(pred, gt, snippet=5)
    # snippet 0: frames 1..4 each off by theta; snippet 1 starts at a rotated frame: relative rotations exact
    assert r.re[0] == pytest.approx(math.degrees(theta))
    assert r.re[1] == pytest.approx(0, abs=1e-9)


def test_ate_sim3_known_perturbation():
    d = 0.1
    g = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]], float)
    e = np.array([d, -d, d, -d])  # z noise: zero mean and orthogonal to g's x and y columns
    gt = _poses(np.eye(3), g)
    pred = _poses(np.eye(3), g + np.c_[np.zeros((4, 2)), e])
    # Umeyama: cross-covariance = diag(1, 1, 0) -> R = I, t = 0, s = 2 / (2 + d^2) (pred variance 2 + d^2)
    s = 2 / (2 + d**2)
    expected = math.sqrt((s - 1) ** 2 * 2 + s**2 * d**2)
    assert M.align_sim3(pred, gt)[1] == pytest.approx(s)
    assert M.ate_sim3(pred, gt) == pytest.approx(expected)


def test_rpe_known_translation_noise():
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.normal(size=(10, 3)), 0)
    e = rng.normal(scale=0.2, size=(10, 3))
    gt, pred = _poses(np.eye(3), t), _poses(np.eye(3), t + e)
    r = M.rpe(pred, gt, scale=1.0)
    de = np.diff(e, axis=0)  # identity rotations: relative error = e_{i+1} - e_i
    assert r["rpe_trans"] == pytest.approx(math.sqrt(np.mean(np.sum(de**2, 1))))
    assert r["rpe_rot"] == pytest.approx(0, abs=1e-9)


# --------------------------------------------------------------------------- point clouds
def _plane_points(z, step=0.05, half=5.0):
    x, y = np.meshgrid(np.arange(-half, half + 1e-9, step), np.arange(-half, half + 1e-9, step))
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]


def test_cloud_metrics_self_and_shift():
    G = _plane_points(30.0)
    m0 = M.cloud_metrics(G, G)
    assert m0["accuracy"] == 0 and m0["completeness"] == 0 and m0["fscore"] == 1.0
    m1 = M.cloud_metrics(G + [0, 0, 1.0], G, tau=1.5)
    assert m1["accuracy"] == pytest.approx(1.0, abs=1e-9)  # every point exactly above a GT point
    assert m1["chamfer"] == pytest.approx(1.0, abs=1e-9)
    assert M.cloud_metrics(G + [0, 0, 1.0], G, tau=0.5)["fscore"] == 0.0


def test_pointcloud_frame_self_zero_and_1mm_shift():
    H, W = 128, 160
    gt = np.full((H, W), 20.0)  # fronto-parallel plane, 20 mm
    K = np.array([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1]])
    f = M.prepare_depth_frame(gt * 4.2, gt)  # any scale: median scaling makes it GT
    m = M.pointcloud_frame_metrics(f, gt, K)
    assert m["accuracy"] == pytest.approx(0, abs=1e-9) and m["sq_rel"] == pytest.approx(0, abs=1e-9)
    # GT shifted by 1 mm along the optical axis (no median scaling, which would undo it)
    f1 = M.prepare_depth_frame(gt + 1.0, gt, median_scaling=False)
    m1 = M.pointcloud_frame_metrics(f1, gt, K)
    assert m1["accuracy"] == pytest.approx(1.0, abs=0.05)
    # per-point ranges scale like depth on a ray: rmse_log = log(21/20)
    assert m1["rmse_log"] == pytest.approx(math.log(21 / 20))


def test_surface_metrics_plane_shift():
    from recon.evaluation import surface_metrics

    quad = trimesh.Trimesh(vertices=[[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    shifted = quad.copy()
    shifted.apply_translation([0, 0, 1.0])
    same = surface_metrics(quad, quad, n_samples=20000)
    assert same.accuracy < 0.05  # different seeds: sampling spacing only
    m = surface_metrics(shifted, quad, n_samples=20000)
    assert m.accuracy == pytest.approx(1.0, abs=0.05) and m.completeness == pytest.approx(1.0, abs=0.05)
    # GT given as a cloud of an observed part: completeness only over it (cloud used as is)
    seen = _plane_points(0.0, step=0.1, half=1.0)
    m2 = surface_metrics(quad, seen, n_samples=20000)
    assert m2.gt_kind == "cloud" and m2.n_gt_points == len(seen)
    assert m2.completeness < 0.05 and m2.accuracy > 1.0
    # deterministic with a fixed seed
    assert surface_metrics(shifted, quad, n_samples=5000, seed=3) == surface_metrics(shifted, quad, n_samples=5000, seed=3)


# --------------------------------------------------------------------------- stats
def test_ci95_hand_computed():
    lo, hi = ci95([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, s = sqrt(5/3), t(0.975, 3) = 3.182446 (tables): half-width 3.182446 * s / 2
    half = 3.182446 * math.sqrt(5 / 3) / 2
    assert lo == pytest.approx(2.5 - half, abs=1e-5) and hi == pytest.approx(2.5 + half, abs=1e-5)
    s = summarize([1.0, 2.0, 3.0, 4.0])
    assert s["ci95"][0] < s["mean"] < s["ci95"][1]
    assert ci95([5.0]) == (5.0, 5.0)


def test_paired_tests():
    rng = np.random.default_rng(6)
    a = rng.normal(size=40)
    same = paired_tests(a, a.copy())
    assert same["t_test_p"] == 1.0 and same["wilcoxon_p"] == 1.0
    diff = paired_tests(a + 1.0 + rng.normal(scale=0.1, size=40), a)
    assert diff["t_test_p"] < 1e-6 and diff["wilcoxon_p"] < 1e-6
    # a few zero differences are kept, not an error
    b = a.copy()
    b[:20] += 0.5
    assert 0 <= paired_tests(a, b)["wilcoxon_p"] < 0.05


def test_subsample_frame_keeps_geometry():
    from recon.geometry import backproject_np

    rng = np.random.default_rng(8)
    H, W = 24, 32
    gt = rng.uniform(20, 60, (H, W))
    K = np.array([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1]])
    f = M.prepare_depth_frame(gt * 2, gt)
    sub, g2, K2 = M.subsample_frame(f, gt, K, 3)
    # the points of the kept pixels are exactly the full-resolution points at those pixels
    np.testing.assert_allclose(backproject_np(g2, K2), backproject_np(gt, K)[::3, ::3], atol=1e-9)
    assert sub.n_valid == f.mask[::3, ::3].sum()
    assert M.pointcloud_frame_metrics(sub, g2, K2)["accuracy"] == pytest.approx(0, abs=1e-9)
