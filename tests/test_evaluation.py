"""recon.evaluation / recon.trajectory: the reference's loops on hand-computed cases, evo interop.

Expected values are worked out by hand in the comments (or restate the reference's published
formulas independently of recon's code), never copied from recon's output.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon import evaluation as E
from recon.cli import main
from recon.errors import ReconError
from recon.trajectory import associate, read_trajectory, write_tum


def _T(R=np.eye(3), t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _json(p):
    return json.loads(Path(p).read_text())


# --------------------------------------------------------------------------- the reference's pose loop
def test_snippet_ate_tail_windows_hand_computed():
    # N = 3 pure-translation motions: GT x-steps of 1, the prediction's last step has y = 1 too.
    # range(0, N - 1) -> windows i = 0 (motions 0..2, 4 positions) and i = 1 (motions 1..2, 3
    # positions); motion 2 alone never starts a window.
    gt = np.stack([_T(t=(1, 0, 0))] * 3)
    pred = np.stack([_T(t=(1, 0, 0)), _T(t=(1, 0, 0)), _T(t=(1, 1, 0))])
    r = E.M.reference_snippet_errors(pred, gt)
    assert list(r.start) == [0, 1] and list(r.n_positions) == [4, 3]
    # window 0: g = x 0,1,2,3; p = (0,0),(1,0),(2,0),(3,1): s = (1+4+9)/(1+4+10) = 14/15,
    # errors -1/15, -2/15, (-3/15, 14/15): sum |e|^2 = (1+4+9+196)/225 = 14/15
    # window 1: g = x 0,1,2; p = (0,0),(1,0),(2,1): s = 5/6, errors -1/6, (-2/6, 5/6): sum = 30/36
    assert r.scale == pytest.approx([14 / 15, 5 / 6])
    assert r.ate == pytest.approx([math.sqrt(14 / 15) / 4, math.sqrt(30 / 36) / 3])
    assert r.re == pytest.approx([0, 0], abs=1e-12)
    T_pred, T_gt = E.trajectory_from_motions(pred), E.trajectory_from_motions(gt)
    assert E.ate_snippet(T_pred, T_gt) == pytest.approx((math.sqrt(14 / 15) / 4 + math.sqrt(30 / 36) / 3) / 2)


def test_snippet_re_counts_identity_and_short_windows():
    # Pred rotates by theta about z per motion, GT not at all, no translation (any scale fits).
    # Window 0 (4 positions): angles 0, t, 2t, 3t -> 6t / 4; window 1 (3 positions): 0, t, 2t -> t.
    # Mean 1.25 t (full windows only would give 1.5 t; dividing by the k - 1 moved frames, 2 t).
    theta = 0.02
    gt = np.stack([_T()] * 3)
    pred = np.stack([_T(_rz(theta))] * 3)
    r = E.M.reference_snippet_errors(pred, gt)
    assert r.re == pytest.approx([1.5 * theta, theta])
    assert r.ate == pytest.approx([0, 0], abs=1e-12)
    assert E.re_snippet(E.trajectory_from_motions(pred), E.trajectory_from_motions(gt)) == pytest.approx(1.25 * theta)


def test_snippet_chain_is_the_references_right_product():
    # The reference chains P_j = P_{j-1} @ M: with M_0 = (Rz 90deg, t = x) and M_1 = (I, t = x) the
    # GT positions are 0, (1,0,0), t0 + R0 t1 = (1,1,0). Pred: two x-steps -> 0, (1,0,0), (2,0,0).
    # s = (1 + 2) / (1 + 4) = 3/5; errors (-2/5, 0), (1/5, -1): sum = 4/25 + 1/25 + 1 = 6/5.
    # RE: GT rotations I, Rz90, Rz90 vs identity: (0 + pi/2 + pi/2) / 3.
    gt = np.stack([_T(_rz(math.pi / 2), (1, 0, 0)), _T(t=(1, 0, 0))])
    pred = np.stack([_T(t=(1, 0, 0)), _T(t=(1, 0, 0))])
    r = E.M.reference_snippet_errors(pred, gt)
    assert len(r.ate) == 1
    assert r.ate[0] == pytest.approx(math.sqrt(6 / 5) / 3)
    assert r.re[0] == pytest.approx(math.pi / 3)


def test_pose_metrics_scale_invariant_and_reference_std():
    rng = np.random.default_rng(0)
    motions = np.stack([_T(_rz(rng.normal(scale=0.05)), rng.normal(size=3)) for _ in range(9)])
    noisy = motions.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.1, size=(9, 3))
    gt, pred = E.trajectory_from_motions(motions), E.trajectory_from_motions(noisy)
    a = E.pose_metrics(pred, gt)
    pred_scaled = pred.copy()
    pred_scaled[:, :3, 3] *= 0.01  # PoseNet's unknown scale: every metric fits its own scale
    b = E.pose_metrics(pred_scaled, gt)
    assert b.ate_snippet == pytest.approx(a.ate_snippet) and b.ate_sim3 == pytest.approx(a.ate_sim3)
    per = np.array([s["ate"] for s in a.per_snippet])
    assert a.n_snippets == 8 and a.ate_snippet_std == pytest.approx(np.sqrt(np.mean((per - per.mean()) ** 2)))
    assert a.ate_snippet_ci95[0] <= a.ate_snippet <= a.ate_snippet_ci95[1]
    d = a.to_dict()
    assert d["ate_snippet"] == a.ate_snippet and isinstance(d["ate_snippet_ci95"], list)
    json.dumps(d)  # serialisable as is
    with pytest.raises(ReconError, match="at least 3"):
        E.pose_metrics(pred[:2], gt[:2])


def test_motions_round_trip():
    rng = np.random.default_rng(1)
    T = np.stack([_T(_rz(a), rng.normal(size=3)) for a in rng.normal(size=6)])
    T = np.linalg.inv(T[0]) @ T  # camera 0 at the origin
    np.testing.assert_allclose(E.trajectory_from_motions(E.motions_from_trajectory(T)), T, atol=1e-12)
    # entry i maps camera-i points into camera i+1: a point fixed in the world
    p_world = np.array([1.0, 2.0, 3.0, 1.0])
    m = E.motions_from_trajectory(T)
    np.testing.assert_allclose(m[2] @ (np.linalg.inv(T[2]) @ p_world), np.linalg.inv(T[3]) @ p_world, atol=1e-12)


# --------------------------------------------------------------------------- trajectory files
def test_tum_in_metres_and_seconds(tmp_path):
    T = np.stack([_T(t=(0, 0, 0)), _T(_rz(0.1), (1000.0, -250.0, 12.5))])  # mm
    p = write_tum(tmp_path / "t.txt", T, [0.0, 1 / 30])
    lines = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")]
    v = [float(x) for x in lines[1].split(" ")]
    assert v[0] == pytest.approx(1 / 30) and v[1:4] == pytest.approx([1.0, -0.25, 0.0125])  # metres
    assert v[4:6] == pytest.approx([0, 0]) and v[6] == pytest.approx(math.sin(0.05)) and v[7] == pytest.approx(math.cos(0.05))
    t = read_trajectory(p)
    np.testing.assert_allclose(t.T_world_cam, T, atol=1e-9)  # back in mm
    np.testing.assert_allclose(t.timestamps, [0, 1 / 30])


def _evo_read_tum(path):
    """evo's TUM reader as written in evo.tools.file_interface (csv_read_matrix with delim " " and
    comment_str "#", then exactly 8 float entries a row): (N, 8) array."""
    import csv

    with open(path) as f:
        rows = list(csv.reader((ln for ln in f if not ln.startswith("#")), delimiter=" "))
    assert rows and all(len(r) == 8 for r in rows), "TUM trajectory files must have 8 entries per row"
    return np.array(rows).astype(float)


def test_tum_files_say_their_unit_and_convention_and_still_read(tmp_path):
    T = np.stack([_T(t=(0, 0, 0)), _T(_rz(0.1), (1000.0, -250.0, 12.5))])  # mm
    p = write_tum(tmp_path / "m.txt", T, [0.0, 0.5])
    head = p.read_text().splitlines()[0]
    assert head.startswith("# ") and "metres" in head and "camera-to-world" in head and "timestamps in s" in head
    assert "xyzw" in head
    np.testing.assert_allclose(_evo_read_tum(p)[:, 1:4], [[0, 0, 0], [1.0, -0.25, 0.0125]])  # evo reads metres
    np.testing.assert_allclose(read_trajectory(p).T_world_cam, T, atol=1e-9)  # recon reads mm
    rel = write_tum(tmp_path / "rel.txt", T / 100.0, [0.0, 0.5], units="relative")  # relative units as they are
    head = rel.read_text().splitlines()[0]
    assert head.startswith("# ") and "relative units" in head and "metres" not in head
    np.testing.assert_allclose(_evo_read_tum(rel)[:, 1:4], [[0, 0, 0], [10.0, -2.5, 0.125]])
    with pytest.raises(ValueError, match="units"):
        write_tum(tmp_path / "x.txt", T, units="mm")


def test_kitti_npz_arr0_and_unknown_format(tmp_path):
    T = _T(_rz(0.3), (0.5, 0.0, -2.0))  # KITTI in metres
    (tmp_path / "k.txt").write_text(" ".join(f"{x:.12g}" for x in T[:3].ravel()) + "\n")
    k = read_trajectory(tmp_path / "k.txt")
    assert k.timestamps is None
    np.testing.assert_allclose(k.T_world_cam[0, :3, 3], [500.0, 0.0, -2000.0])
    np.testing.assert_allclose(k.T_world_cam[0, :3, :3], T[:3, :3], atol=1e-12)
    np.savez(tmp_path / "p.npz", np.stack([T, T]))  # positional: key arr_0
    assert len(read_trajectory(tmp_path / "p.npz")) == 2
    (tmp_path / "bad.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(ReconError, match="unknown trajectory format"):
        read_trajectory(tmp_path / "bad.txt")


def test_associate_hand_computed():
    # est 0.0 -> ref 0.005 (#0); 0.1 -> 0.095 (#2, nearer than 0.05); 0.2 -> 0.2 (#3); 0.5: none
    ie, ir = associate([0.0, 0.1, 0.2, 0.5], [0.005, 0.05, 0.095, 0.2, 0.3], max_diff=0.01)
    assert list(ie) == [0, 1, 2] and list(ir) == [0, 2, 3]
    # the longer list is searched: here ref is shorter
    ie, ir = associate([0.0, 0.004, 0.1], [0.003, 0.1], max_diff=0.01)
    assert list(ir) == [0, 1] and list(ie) == [1, 2]


def test_associate_equals_evo():
    sync = pytest.importorskip("evo.core.sync")
    rng = np.random.default_rng(2)
    ref = np.cumsum(rng.uniform(0.02, 0.05, 80))
    est = np.sort(ref[::3] + rng.uniform(-0.015, 0.015, len(ref[::3])))
    ie, ir = associate(est, ref, 0.01)
    evo_e, evo_r = sync.matching_time_indices(est, ref, 0.01)
    assert list(ie) == list(evo_e) and list(ir) == list(evo_r)


# --------------------------------------------------------------------------- eval-pose CLI, evo
def _trajectory(n, seed):
    rng = np.random.default_rng(seed)
    motions = np.stack([_T(_rz(rng.normal(scale=0.05)) @ cv2.Rodrigues(rng.normal(scale=0.03, size=3))[0],
                           rng.normal(scale=2.0, size=3)) for _ in range(n - 1)])
    return E.trajectory_from_motions(motions)


def test_eval_pose_subsampled_prediction_is_associated(tmp_path):
    gt = _trajectory(30, 3)
    pred = gt.copy()
    pred[:, :3, 3] += np.random.default_rng(4).normal(scale=0.3, size=(30, 3))
    ts = np.arange(30) / 30.0
    write_tum(tmp_path / "gt.txt", gt, ts)
    keep = np.arange(0, 30, 2)
    write_tum(tmp_path / "est.txt", pred[keep], ts[keep] + 0.004)  # every 2nd frame, 4 ms late
    assert main(["eval-pose", "--pred", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "gt.txt"),
                 "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert r["association"]["method"] == "timestamps" and r["association"]["n_matched"] == 15
    assert r["ate_sim3"] == pytest.approx(E.pose_metrics(pred[keep], gt[keep]).ate_sim3, rel=1e-6)
    # 10 ms is evo's default window: 20 ms late matches nothing -> one-line error, exit 2
    write_tum(tmp_path / "late.txt", pred[keep], ts[keep] + 0.02)
    assert main(["eval-pose", "--pred", str(tmp_path / "late.txt"), "--gt", str(tmp_path / "gt.txt")]) == 2


def test_eval_pose_mismatched_lengths_without_timestamps(tmp_path, capsys):
    gt = _trajectory(10, 5)
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "short.npy", gt[:7])
    assert main(["eval-pose", "--pred", str(tmp_path / "short.npy"), "--gt", str(tmp_path / "gt.npy")]) == 2
    err = capsys.readouterr().err
    assert "short.npy" in err and "timestamps" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    (tmp_path / "five.txt").write_text("0 1 2 3 4\n")
    assert main(["eval-pose", "--pred", str(tmp_path / "five.txt"), "--gt", str(tmp_path / "gt.npy")]) == 2
    assert "unknown trajectory format" in capsys.readouterr().err


def test_evo_ape_equals_recon_eval_pose(tmp_path):
    pytest.importorskip("evo")
    exe = Path(sys.executable).with_name("evo_ape")
    if not exe.is_file():
        pytest.skip("evo_ape not installed next to this interpreter")
    gt = _trajectory(25, 6)
    gt[:, :3, 3] *= 50.0  # steps of ~100 mm: evo's 6 printed decimals (of metres) resolve the error
    pred = gt.copy()
    pred[:, :3, 3] = pred[:, :3, 3] * 0.02 + np.random.default_rng(7).normal(scale=0.3, size=(25, 3))
    ts = np.arange(25) / 30.0
    write_tum(tmp_path / "gt.txt", gt, ts)
    write_tum(tmp_path / "est.txt", pred, ts)
    keep = np.arange(1, 25, 3)  # a subsampled estimate, 3 ms late: evo associates by timestamp
    write_tum(tmp_path / "sub.txt", pred[keep], ts[keep] + 0.003)
    env = {**os.environ, "HOME": str(tmp_path)}  # evo writes its settings under ~/.evo
    for est in ("est.txt", "sub.txt"):
        out = subprocess.run([str(exe), "tum", str(tmp_path / "gt.txt"), str(tmp_path / est), "-as"],
                             capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        assert "APE w.r.t. translation part (m)" in out.stdout
        rmse_m = float(next(line.split()[1] for line in out.stdout.splitlines() if line.strip().startswith("rmse")))
        assert main(["eval-pose", "--pred", str(tmp_path / est), "--gt", str(tmp_path / "gt.txt"),
                     "--json", str(tmp_path / "o.json")]) == 0
        ate_mm = _json(tmp_path / "o.json")["ate_sim3"]
        assert rmse_m > 1e-3 and ate_mm / 1000.0 == pytest.approx(rmse_m, abs=5e-7)  # evo prints 6 decimals


# --------------------------------------------------------------------------- depth
def test_disparity_resized_before_inversion_hand_computed():
    # OpenCV's bilinear resize maps output pixel x' to source x = (x' + 0.5) w / W - 0.5, clamped at
    # the borders. Disparity [0.1, 0.5] at width 2 -> width 4: x = -0.25, 0.25, 0.75, 1.25 ->
    # [0.1, 0.2, 0.4, 0.5] -> depth [10, 5, 2.5, 2]. Resizing depth [10, 2] instead gives
    # [10, 8, 4, 2] (what recon used to do).
    disp = np.array([[0.1, 0.5]])
    gt = np.array([[10.0, 5.0, 2.5, 2.0]])
    proto = E.DepthProtocol(median_scaling=False)
    ev = E.DepthEvaluator(proto, pred_kind="disparity")
    assert ev.add(0, disp, gt).metrics["abs_rel"] == pytest.approx(0, abs=1e-12)
    depth_first = E.DepthEvaluator(proto).add(0, 1.0 / disp, gt).metrics["abs_rel"]
    assert depth_first == pytest.approx((0 + 3 / 5 + 1.5 / 2.5 + 0) / 4)  # |8-5|/5, |4-2.5|/2.5
    # DepthNet's sigmoid output: scaled = 1/150 + (1/0.1 - 1/150) s (disp_to_depth)
    lo, hi = 1 / 150, 1 / 0.1
    sig = (disp - lo) / (hi - lo)
    assert E.DepthEvaluator(proto, pred_kind="sigmoid").add(0, sig, gt).metrics["abs_rel"] == pytest.approx(0, abs=1e-9)


def _reference_depth_errors(pred_disp, gt_depth, min_depth=1e-3, max_depth=150.0):
    """evaluate_depth.py's per-frame steps restated: resize disparity, invert, mask, median, clamp."""
    h, w = gt_depth.shape
    pred_depth = 1 / cv2.resize(pred_disp, (w, h))
    mask = np.logical_and(gt_depth > min_depth, gt_depth < max_depth)
    p, g = pred_depth[mask], gt_depth[mask]
    p = p * (np.median(g) / np.median(p))
    p = np.clip(p, min_depth, max_depth)
    thresh = np.maximum(g / p, p / g)
    return {"abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
            "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
            "a1": (thresh < 1.25).mean(), "a2": (thresh < 1.25**2).mean(), "a3": (thresh < 1.25**3).mean()}


def test_depth_evaluator_equals_reference_steps_on_noisy_disparity():
    rng = np.random.default_rng(8)
    gt = rng.uniform(20, 160, (3, 36, 44))  # some beyond the 150 mm cap
    gt[:, :4] = 0
    disp = (1 / gt[:, ::2, ::2].clip(1, None) * rng.uniform(0.5, 1.5, (3, 18, 22)) * 40.0).astype(np.float64)
    ev = E.DepthEvaluator(E.DepthProtocol(), pred_kind="disparity")
    for i in range(3):
        row = ev.add(i, disp[i], gt[i])
        ref = _reference_depth_errors(disp[i], gt[i])
        for k, v in ref.items():
            assert row.metrics[k] == pytest.approx(v, rel=1e-12, abs=1e-15)
    res = ev.result()
    assert res.n_frames == 3 and res.n_frames_excluded == 0
    d = res.to_dict()
    assert d["protocol"] == {"min_depth": 1e-3, "max_depth": 150.0, "median_scaling": True, "pred_kind": "disparity"}
    assert d["abs_rel"]["mean"] == pytest.approx(np.mean([r.metrics["abs_rel"] for r in res.per_frame]))


def test_depth_evaluator_excludes_and_median_ratio():
    ev = E.DepthEvaluator()
    assert ev.add(0, np.ones((4, 4)), np.zeros((4, 4))) is None  # no valid GT
    assert ev.warnings[-1]["kind"] == "no_valid_gt" and ev.means() is None
    with pytest.raises(ReconError, match="no frame could be evaluated"):
        ev.result()
    gt = np.array([[10.0, 20.0, 30.0, 200.0]])  # 200 is beyond the cap: not used by the ratio
    pred = np.array([[1.0, 2.0, 4.0, 1.0]])
    assert E.median_ratio(pred, gt) == pytest.approx(20.0 / 2.0)
    assert ev.add(1, pred, gt).scale == pytest.approx(10.0)
    with pytest.raises(ReconError, match="min-depth"):
        E.DepthProtocol(min_depth=5, max_depth=1)


def test_eval_depth_cli_scaled_disp_arr0_and_keyframes(tmp_path):
    rng = np.random.default_rng(9)
    gt = rng.uniform(20, 100, (5, 16, 20)).astype(np.float32)
    np.savez(tmp_path / "gt.npz", gt)  # positional: key arr_0
    np.save(tmp_path / "disps.npy", (1.0 / gt[:, ::2, ::2] * 3.0).astype(np.float32))  # the reference's saved file
    assert main(["eval-depth", "--pred", str(tmp_path / "disps.npy"), "--gt", str(tmp_path / "gt.npz"),
                 "--scaled-disp", "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert r["protocol"]["pred_kind"] == "disparity" and r["n_frames"] == 5
    for i, row in enumerate(r["per_frame"]):
        ref = _reference_depth_errors(np.load(tmp_path / "disps.npy")[i].astype(np.float64), gt[i].astype(np.float64))
        assert row["abs_rel"] == pytest.approx(ref["abs_rel"], rel=1e-6)
    # a keyframe-only `recon run` folder: depth.npz holds the frames' GT indices
    run = tmp_path / "run"
    run.mkdir()
    np.savez(run / "depth.npz", depth=gt[[0, 2, 4]] * 2.0, frames=np.array([0, 2, 4]))
    assert main(["eval-depth", "--pred", str(run), "--gt", str(tmp_path / "gt.npz"), "--json", str(tmp_path / "k.json")]) == 0
    k = _json(tmp_path / "k.json")
    assert [f["frame"] for f in k["per_frame"]] == [0, 2, 4] and k["n_frames_total"] == 3
    assert k["abs_rel"]["mean"] == pytest.approx(0, abs=1e-6)
    assert main(["eval-pointcloud", "--pred", str(run), "--gt", str(tmp_path / "gt.npz"), "--json", str(tmp_path / "c.json")]) == 0
    assert [f["frame"] for f in _json(tmp_path / "c.json")["per_frame"]] == [0, 2, 4]
    np.savez(run / "depth.npz", depth=gt[[0, 2, 4]] * 2.0, frames=np.array([0, 2, 9]))  # 9 > 4
    assert main(["eval-depth", "--pred", str(run), "--gt", str(tmp_path / "gt.npz")]) == 2


def test_help_states_protocols(capsys):
    for cmd, words in (("eval-depth", ("resized as disparity", "median(gt)/median(pred)", "save_pred_disps")),
                       ("eval-pose", ("range(0, N - 1)", "sqrt(sum |s p - g|^2) / k", "evo_ape", "radians")),
                       ("eval-pointcloud", ("Crop rule", "point_cloud.obj", "cloud-to-cloud"))):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        out = " ".join(capsys.readouterr().out.split())
        for w in words:
            assert w in out, (cmd, w)
