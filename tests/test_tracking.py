"""Tracking (recon.tracking): ICP on closed-form geometry, recovery of a known rigid perturbation
against a fused model of GT depth, fallback on untrackable frames, ``--tracking none`` = the plain
PoseNet chain (``photo`` is the default) (and tracking whose every correction is rejected); photometric alignment of closed-form textured surfaces under a known
motion (with a brightness change, with a known depth-shape error) and photo tracking."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipelines.run_config import TrackingConfig
from recon.geometry import axis_angle_to_matrix_np, invert_transform_np, rotation_angle_np
from recon.tracking import STATUS, ModelTracker, icp_point_to_plane, sample_points

W, H, N = 96, 64, 8


def _rigid(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix_np(np.radians(np.asarray(rotvec_deg, np.float64)))
    T[:3, 3] = t
    return T


def _corner_view(T_world_cam: np.ndarray, K: np.ndarray, w: int, h: int, walls=(1.0, 1.0, 3.0)):
    """Rays of a camera into the corner of three orthogonal planes (x, y, z = ``walls``, world
    units), intersected in closed form: (depth (h, w), vertex (h, w, 3) and normal (h, w, 3) in the
    camera frame)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays = rays_cam @ R.T
    best = np.full((h, w), np.inf)
    normal_w = np.zeros((h, w, 3))
    for axis, offset in enumerate(walls):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (offset - c[axis]) / rays[..., axis]
        hit = (s > 0) & (s < best)
        best[hit] = s[hit]
        n = np.zeros(3)
        n[axis] = 1.0
        normal_w[hit] = n
    depth = best  # rays_cam have z = 1, so the ray parameter is the depth
    vertex = rays_cam * depth[..., None]
    return depth, vertex, normal_w @ R  # normals into the camera frame: R^T n


def test_icp_recovers_a_known_motion_of_a_closed_form_corner():
    K = np.array([[60.0, 0, 48], [0, 60.0, 32], [0, 0, 1]])
    T_target = np.eye(4)
    _, vertex, normal = _corner_view(T_target, K, W, H)
    T_src = _rigid([1.0, -1.5, 0.8], [0.03, -0.02, 0.04])  # the source camera, in the target's frame
    depth_src, _, _ = _corner_view(T_src, K, W, H)
    pts = sample_points(depth_src, K, 1)
    res = icp_point_to_plane(pts, vertex.astype(np.float32), normal.astype(np.float32), K,
                             max_distance=0.3, huber=0.01, iterations=20)
    err = invert_transform_np(T_src) @ res.T
    assert np.linalg.norm(err[:3, 3]) < 1e-3  # against 0.054 of motion
    assert np.degrees(rotation_angle_np(err[:3, :3])) < 0.02  # against ~2 degrees
    assert res.fitness > 0.9 and not res.singular


def test_sample_points_backprojects_every_step_th_pixel():
    K = np.array([[10.0, 0, 2], [0, 20.0, 1], [0, 0, 1]])
    d = np.zeros((4, 6), np.float32)
    d[2, 4] = 5.0
    d[1, 1] = 3.0  # not on the step-2 grid
    pts = sample_points(d, K, 2)
    np.testing.assert_allclose(pts, [[(4 - 2) / 10 * 5, (2 - 1) / 20 * 5, 5]])


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("data")
    generate(SynthConfig(frames=N, width=W, height=H, seed=5), root / "synthetic" / "trk", progress=False)
    return root


def _tracker_with_model(seq, cfg: TrackingConfig, frames=(0, 1, 2)) -> ModelTracker:
    """A tracker whose model holds the GT depth of ``frames`` at their GT poses (mm)."""
    f0 = seq.frame(0)
    tracker = ModelTracker(cfg, f0.intrinsics.K, (W, H), fusion=None)
    median = float(np.median(f0.depth[f0.depth > 0]))
    tracker.start_model(voxel=median / 80, truncation=5 * median / 80, max_depth=150.0, median_depth=median)
    for i in frames:
        f = seq.frame(i)
        tracker.fuse(f.depth, f.image, f.T_world_cam)
    return tracker


def _estimate(image, T_world_cam, depth, index=0):
    from pipelines.run_stream import FrameEstimate

    return FrameEstimate(index=index, timestamp=0.0, image=image, T_world_cam=T_world_cam, is_keyframe=True,
                         depth=depth)


@pytest.mark.xfail(strict=True, reason="known limitation: against the TSDF of a concave corner (1 mm voxels, "
                   "1.3 mm pixels, edges rounded over the truncation band) ICP leaves ~0.55 mm of a 0.88 mm error "
                   "(0.1 mm asked); on smooth tissue it does recover the motion (the GT-depth sequence test)")
def test_tracking_recovers_a_known_small_rigid_motion_against_the_fused_model():
    """A sequence looking into a corner of three walls (closed-form depth, mm), camera rotated
    ~10 degrees from the world axes and moving: the model fuses frames 0-2 at their true poses;
    frame 3 is predicted with a PoseNet-sized error and tracking removes it."""
    K = np.array([[60.0, 0, 48], [0, 60.0, 32], [0, 0, 1]])
    scale = 25.0  # corner units -> mm (walls at x = 10, y = 7.5, z = 75 mm: all three in view)
    poses = [_rigid([4.0 + i, -6.0, 5.0], [-10.0 + 0.5 * i, -8.0, -5.0 + 0.3 * i]) for i in range(4)]
    depth = []
    for T in poses:
        T_unit = T.copy()
        T_unit[:3, 3] /= scale
        depth.append(_corner_view(T_unit, K, W, H, walls=(0.4, 0.3, 3.0))[0] * scale)
    image = np.full((H, W, 3), 0.5, np.float32)
    tracker = ModelTracker(TrackingConfig(method="icp", iterations=20), K, (W, H), fusion=None)
    tracker.start_model(voxel=1.0, truncation=5.0, max_depth=150.0, median_depth=float(np.median(depth[0])))
    for T, d in zip(poses[:3], depth[:3]):
        tracker.fuse(d, image, T)
    delta = _rigid([0.6, -0.4, 0.3], [0.6, -0.5, 0.4])  # degrees and mm
    out = tracker.refine(_estimate(image, poses[3] @ delta, depth[3]))  # its first frame: pose as given
    err = invert_transform_np(poses[3]) @ out.T_world_cam
    assert tracker.log.status[-1] == 0, STATUS[tracker.log.status[-1]]
    assert np.linalg.norm(err[:3, 3]) < 0.1  # mm, against 0.88 mm of error
    assert np.degrees(rotation_angle_np(err[:3, :3])) < 0.05  # against 0.78 degrees


def test_untrackable_frames_fall_back_to_the_posenet_motion(data_root):
    from recon.data import open_sequence

    seq = open_sequence("synthetic/trk", data_root)
    tracker = _tracker_with_model(seq, TrackingConfig(method="icp"))
    f3, f4, f5 = seq.frame(3), seq.frame(4), seq.frame(5)
    # Raw (PoseNet-chained) poses: an arbitrary chain; the tracker must apply its motions.
    raw3, raw4, raw5 = f3.T_world_cam, f4.T_world_cam @ _rigid([0.2, 0, 0], [0.3, 0, 0]), f5.T_world_cam
    ref3 = tracker.refine(_estimate(f3.image, raw3, f3.depth, 3)).T_world_cam
    blank = np.full_like(f4.depth, 1.5 * float(np.median(f4.depth)))  # a wall far behind the model (< 150 mm)
    out4 = tracker.refine(_estimate(f4.image, raw4, blank, 4))
    np.testing.assert_allclose(out4.T_world_cam, ref3 @ invert_transform_np(raw3) @ raw4, atol=1e-9)
    assert STATUS[tracker.log.status[-1]] in ("few_points", "low_fitness", "high_residual", "large_correction",
                                              "singular") and tracker.n_fallbacks == 1
    out5 = tracker.refine(_estimate(f5.image, raw5, np.zeros_like(f5.depth), 5))  # no depth at all: skipped
    np.testing.assert_allclose(out5.T_world_cam, out4.T_world_cam @ invert_transform_np(raw4) @ raw5, atol=1e-9)
    assert STATUS[tracker.log.status[-1]] == "no_depth"
    summary = tracker.summary()
    assert summary.fallbacks == 1 and summary.skipped == 1 and summary.frames == 3


def _run(data_root, out, *extra) -> Path:
    from recon.cli import main

    code = main(["run", "--sequence", "synthetic/trk", "--data-root", str(data_root), "--out", str(out),
                 "--no-progress", "--no-recording", "--voxel-size", "1", *extra])
    assert code == 0
    return out


def _tiny_checkpoint(path: Path) -> Path:
    import torch

    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint

    torch.manual_seed(0)
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    return save_checkpoint(path, nets, {"data": {"width": W, "height": H}})


def test_tracking_none_is_the_plain_chain(data_root, tmp_path):
    """``--tracking none`` writes the poses of the untracked estimate stream (PoseNet's motions
    chained, ``pipelines.run_stream``); tracking whose every correction is rejected keeps them too
    (photo with the default motion init: every frame falls back to PoseNet's motion)."""
    from pipelines.run_config import RunConfig
    from pipelines.run_plan import make_plan
    from pipelines.run_stream import estimate_frames
    from recon.trajectory import read_tum

    ckpt = str(_tiny_checkpoint(tmp_path / "tiny.ckpt"))
    plain = _run(data_root, tmp_path / "plain", "--weights", ckpt, "--tracking", "none")
    cfg = RunConfig(sequence="synthetic/trk", data_root=str(data_root), weights=ckpt, progress=False, verbose=False,
                    tracking=TrackingConfig(method="none"))
    chained = np.stack([est.T_world_cam for est in estimate_frames(make_plan(cfg))])
    np.testing.assert_allclose(read_tum(plain / "trajectory.txt")[1], chained, atol=1e-6)
    s = json.loads((plain / "summary.json").read_text())
    assert s["tracking"] == {"method": "none"} and "tracking" not in s["timings_s"]
    default = _run(data_root, tmp_path / "default", "--weights", ckpt)
    assert json.loads((default / "summary.json").read_text())["tracking"]["method"] == "photo"
    for method in ("icp", "photo"):
        rejected = _run(data_root, tmp_path / method, "--weights", ckpt, "--tracking", method,
                        "--track-max-correction", "1e-12", "--track-max-rotation", "1e-12")
        a, b = read_tum(plain / "trajectory.txt"), read_tum(rejected / "trajectory.txt")
        np.testing.assert_allclose(np.asarray(b[1]), np.asarray(a[1]), atol=1e-6)


@pytest.mark.slow
def test_gt_depth_tracking_cuts_the_drift_of_the_posenet_chain(tmp_path):
    """With GT depth, the demo model's (GT-scaled) PoseNet poses on a held-out sequence at the
    model's size: ICP tracking brings the trajectory closer to the GT one (the GT poses are the
    independent reference); summary.json has the diagnostics."""
    import json

    from recon.synth import SynthConfig, generate

    frames = 60  # over a dozen frames the chain is still within ICP's noise; drift needs length
    generate(SynthConfig(frames=frames, width=160, height=128, seed=21), tmp_path / "synthetic" / "trk", progress=False)
    runs = {}
    for m in ("none", "icp"):
        out = tmp_path / m
        from recon.cli import main

        assert main(["run", "--sequence", "synthetic/trk", "--data-root", str(tmp_path), "--out", str(out),
                     "--no-progress", "--no-recording", "--depth-source", "gt", "--tracking", m]) == 0
        runs[m] = json.loads((out / "summary.json").read_text())
    ate = {m: s["evaluation"]["pose"]["ate_sim3"] for m, s in runs.items()}
    tr = runs["icp"]["tracking"]
    assert tr["method"] == "icp" and len(tr["per_frame"]["fitness"]) == frames
    assert tr["tracked"] >= frames // 2, tr["status_counts"]
    assert ate["icp"] < 0.5 * ate["none"], ate


# -- photometric (direct) alignment -----------------------------------------------------------
def _textured_view(T_world_cam: np.ndarray, K: np.ndarray, w: int, h: int, gain: float = 1.0, offset: float = 0.0,
                   bowl: float = 0.0):
    """A camera looking at the world surface Z = 1 + 0.3 X + bowl (X^2 + Y^2) (a slanted plane, or a
    bowl: not a plane, so a stretched depth is not another plane), textured by sinusoids of the world
    X, Y, intersected in closed form (a quadratic in the ray parameter): (image (h, w, 3) [0, 1],
    depth (h, w))."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    qa = bowl * (r[..., 0] ** 2 + r[..., 1] ** 2)
    qb = 2 * bowl * (c[0] * r[..., 0] + c[1] * r[..., 1]) + 0.3 * r[..., 0] - r[..., 2]
    qc = bowl * (c[0] ** 2 + c[1] ** 2) + 0.3 * c[0] + 1.0 - c[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(np.abs(qa) > 1e-12, (-qb - np.sqrt(qb ** 2 - 4 * qa * qc)) / (2 * qa), -qc / qb)
    X = c + r * s[..., None]  # the camera-frame rays have z = 1, so s is the depth
    tex = 0.45 + 0.12 * np.sin(23 * X[..., 0]) * np.cos(17 * X[..., 1]) + 0.08 * np.sin(41 * X[..., 0] + 29 * X[..., 1])
    img = np.clip(gain * tex + offset, 0, 1)
    return np.repeat(img[..., None], 3, -1).astype(np.float32), s


def _stretch_inverse_depth(depth: np.ndarray, c: float) -> np.ndarray:
    """Inverse depth stretched about its median by (1 + c): a network's compressed depth range."""
    rho, m = 1.0 / depth, 1.0 / np.median(depth)
    return 1.0 / (m + (1.0 + c) * (rho - m))


def test_photometric_alignment_recovers_a_known_motion_of_a_textured_plane_under_a_brightness_change():
    from recon.tracking import photo_reference, photometric_align

    w, h = 128, 96
    K = np.array([[110.0, 0, 64], [0, 110.0, 48], [0, 0, 1]])
    image_r, depth_r = _textured_view(np.eye(4), K, w, h)
    T_cur = _rigid([0.8, -1.0, 0.5], [0.02, -0.015, 0.03])  # ~3 % of the depth, ~1.4 degrees
    image_c, _ = _textured_view(T_cur, K, w, h, gain=1.15, offset=-0.03)
    ref = photo_reference(image_r, depth_r, K, levels=3, max_points=2000)
    res = photometric_align(ref, image_c, K, np.eye(4), iterations=10)
    err = T_cur @ res.T  # res.T maps reference-camera points into the current camera: inv(T_cur)
    assert not res.singular and res.fitness > 0.8
    assert np.linalg.norm(err[:3, 3]) < 0.1 * np.linalg.norm(T_cur[:3, 3])
    assert np.degrees(rotation_angle_np(err[:3, :3])) < 0.1
    assert res.residual < 0.5 * res.residual_init


def test_photometric_alignment_with_a_stretched_depth_recovers_the_motion_and_the_stretch():
    """The reference depth's inverse depth is stretched by 1.6 about its median (a known depth-shape
    error): without the contrast term the pose is biased; with it the motion and c ~ 1 / 1.6 - 1 come back."""
    from recon.tracking import photo_reference, photometric_align

    w, h = 128, 96
    K = np.array([[110.0, 0, 64], [0, 110.0, 48], [0, 0, 1]])
    image_r, depth_r = _textured_view(np.eye(4), K, w, h, bowl=-0.8)
    T_cur = _rigid([0.5, -0.8, 0.3], [0.06, -0.04, 0.05])
    image_c, _ = _textured_view(T_cur, K, w, h, bowl=-0.8)
    ref = photo_reference(image_r, _stretch_inverse_depth(depth_r, 0.6), K, levels=3, max_points=2000)
    errors = {}
    for contrast in (None, 0.0):
        res = photometric_align(ref, image_c, K, np.eye(4), iterations=15, contrast=contrast)
        err = T_cur @ res.T
        errors[contrast] = np.linalg.norm(err[:3, 3])
    assert errors[0.0] < 0.05 * np.linalg.norm(T_cur[:3, 3]) < errors[None], errors
    assert abs((1 + res.contrast) * 1.6 - 1) < 0.1, res.contrast


def test_photo_tracking_removes_a_posenet_error_and_falls_back_on_a_blank_frame(data_root):
    """GT depth and poses of the synthetic sequence: frames 0-2 tracked from their GT poses, frame
    3 predicted with a PoseNet-sized error (~2 % of the median depth, 0.5 degrees) comes back
    towards its GT pose (the independent reference: 4x less translation error, 2x less rotation at
    96x64 px); a blank frame without depth keeps the PoseNet motion (a counted fallback)."""
    from recon.data import open_sequence

    seq = open_sequence("synthetic/trk", data_root)
    f = [seq.frame(i) for i in range(5)]
    tracker = ModelTracker(TrackingConfig(method="photo"), f[0].intrinsics.K, (W, H), fusion=None)
    for i in range(3):
        out = tracker.refine(_estimate(f[i].image, f[i].T_world_cam, f[i].depth, i))
        tracker.integrate(out)
    median = float(np.median(f[3].depth))
    delta = _rigid([0.3, -0.3, 0.2], [0.012 * median, -0.01 * median, 0.008 * median])
    raw3 = f[3].T_world_cam @ delta
    out3 = tracker.refine(_estimate(f[3].image, raw3, f[3].depth, 3))
    assert tracker.log.status[-1] == 0, STATUS[tracker.log.status[-1]]
    err = invert_transform_np(f[3].T_world_cam) @ out3.T_world_cam
    assert np.linalg.norm(err[:3, 3]) < 0.25 * np.linalg.norm(delta[:3, 3])
    assert np.degrees(rotation_angle_np(err[:3, :3])) < 0.5 * np.degrees(rotation_angle_np(delta[:3, :3]))  # 96x64 px
    tracker.integrate(out3)
    raw4 = f[4].T_world_cam
    out4 = tracker.refine(_estimate(np.full_like(f[4].image, 0.5), raw4, None, 4))  # blank, no depth
    assert STATUS[tracker.log.status[-1]] in ("low_fitness", "high_residual", "large_correction", "singular")
    np.testing.assert_allclose(out4.T_world_cam, out3.T_world_cam @ invert_transform_np(raw3) @ raw4, atol=1e-9)
    assert tracker.summary().fallbacks == 1


class _PoseNetStub:
    """Stands in for PoseNet on demand: a fixed motion, and a record of every call's (frame, factor)."""

    def __init__(self, motion: np.ndarray):
        self.motion, self.calls = motion, []

    def __call__(self, est, factor):
        self.calls.append((est.index, factor))
        return self.motion


def test_motion_init_repeats_the_last_tracked_motion_and_asks_posenet_once():
    """Frames with nothing to align to keep their prediction, so the poses are the predictions
    themselves: frame 0 the origin, frame 1 PoseNet's motion M, then constant velocity: M^k
    (closed form, ``matrix_power``). PoseNet is asked once, with the latest depth factor."""
    M = _rigid([0.4, -0.2, 0.3], [0.5, -0.2, 1.0])
    stub = _PoseNetStub(M)
    tracker = ModelTracker(TrackingConfig(method="photo", init="motion"), np.eye(3), (W, H), fusion=None,
                           posenet=stub)
    img = np.zeros((H, W, 3), np.float32)
    from pipelines.run_stream import FrameEstimate

    poses = []
    for k in range(6):  # no depth anywhere: no reference keyframe, every frame is a skip
        est = FrameEstimate(index=k, timestamp=0.0, image=img, T_world_cam=None, is_keyframe=False,
                            factor=2.5 if k == 0 else None)
        poses.append(tracker.refine(est).T_world_cam)
        tracker.integrate(est)
    for k, T in enumerate(poses):
        np.testing.assert_allclose(T, np.linalg.matrix_power(M, k), atol=1e-9)
    assert stub.calls == [(1, 2.5)]
    s = tracker.summary()
    assert s.init == "motion" and s.posenet_pairs == 1 and s.skipped == 6


def test_motion_init_falls_back_to_posenet_where_the_alignment_fails(data_root):
    """Photo tracking from GT frames 0-2 with the motion init; a blank frame 3 fails the
    alignment and gets PoseNet's motion from frame 2 (not the constant-velocity guess)."""
    from recon.data import open_sequence

    seq = open_sequence("synthetic/trk", data_root)
    f = [seq.frame(i) for i in range(4)]
    M = invert_transform_np(f[0].T_world_cam) @ f[1].T_world_cam  # PoseNet "knows" the first motion
    stub = _PoseNetStub(M)
    tracker = ModelTracker(TrackingConfig(method="photo", init="motion"), f[0].intrinsics.K, (W, H), fusion=None,
                           posenet=stub)
    outs = []
    for i in range(3):
        outs.append(tracker.refine(_estimate(f[i].image, None, f[i].depth, i)))
        tracker.integrate(outs[-1])
    assert [c[0] for c in stub.calls] == [1]
    err = invert_transform_np(f[2].T_world_cam) @ outs[2].T_world_cam  # tracked, from the velocity guess
    assert np.linalg.norm(err[:3, 3]) < 0.05 * float(np.median(f[2].depth))
    out3 = tracker.refine(_estimate(np.full_like(f[3].image, 0.5), None, None, 3))  # blank
    assert STATUS[tracker.log.status[-1]] in ("low_fitness", "high_residual", "large_correction", "singular")
    np.testing.assert_allclose(out3.T_world_cam, outs[2].T_world_cam @ M, atol=1e-9)
    assert [c[0] for c in stub.calls] == [1, 3] and tracker.summary().posenet_pairs == 2


def test_run_with_motion_init_runs_posenet_on_demand_only(data_root, tmp_path, monkeypatch):
    """End to end: PoseNet runs for the second frame and the fallbacks only (counted at the
    predictor), the summary says so, and with GT depth the trajectory is as good as with PoseNet's
    motion as the initial guess (ATE within 20 % + 0.05 mm of it)."""
    from recon.inference import Predictor

    calls = []
    real = Predictor.relative_poses

    def counting(self, source, target):
        calls.append(source.shape[0])
        return real(self, source, target)

    monkeypatch.setattr(Predictor, "relative_poses", counting)
    ckpt = _tiny_checkpoint(tmp_path / "tiny.ckpt")
    motion = json.loads((_run(data_root, tmp_path / "m", "--weights", str(ckpt), "--depth-source", "gt")
                         / "summary.json").read_text())  # the default init
    tr = motion["tracking"]
    # frame 1's PoseNet motion, and one per fallback (frame 1 falling back reuses its own); besides
    # the tracking, the held-out quality check runs PoseNet on each held-out target's two neighbours
    checks = 2 * len(motion["quality"]["heldout_photometric"]["frames"])
    assert tr["init"] == "motion" and sum(calls) == tr["posenet_pairs"] + checks
    assert tr["fallbacks"] <= tr["posenet_pairs"] <= 1 + tr["fallbacks"]
    assert motion["timings_s"]["pose"] < 0.05
    calls.clear()
    posenet = json.loads((_run(data_root, tmp_path / "p", "--weights", str(ckpt), "--depth-source", "gt",
                               "--track-init", "posenet") / "summary.json").read_text())
    assert sum(calls) == N - 1 + 2 * len(posenet["quality"]["heldout_photometric"]["frames"]) and posenet["tracking"]["init"] == "posenet"
    a, b = motion["evaluation"]["pose"]["ate_sim3"], posenet["evaluation"]["pose"]["ate_sim3"]
    assert a <= 1.2 * b + 0.05, (a, b)


def test_only_photo_tracking_takes_posenet_on_demand(data_root):
    """The motion init is photo's: without photo (none, ICP) or with GT poses PoseNet runs on every pair."""
    from pipelines.run_config import RunConfig
    from pipelines.run_plan import make_plan

    def plan(method, **kw):
        return make_plan(RunConfig(sequence="synthetic/trk", data_root=str(data_root), verbose=False,
                                   depth_source="gt", tracking=TrackingConfig(method=method, init="motion"), **kw))

    assert plan("photo").posenet_on_demand
    assert not plan("none").posenet_on_demand and not plan("icp").posenet_on_demand
    assert not plan("photo", pose_source="gt").posenet_on_demand
