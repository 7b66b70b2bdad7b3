"""`recon eval-depth / eval-pose / eval-pointcloud / export-gt` end to end on tiny files."""

import json
import math

import cv2
import numpy as np
import pytest
import trimesh

from recon.cli import main
from recon.trajectory import write_tum

# The documented JSON keys (the commands' --help epilogs), written out independently of the code.
DEPTH_KEYS = {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "n_frames", "n_frames_total",
              "n_frames_excluded", "per_frame", "warnings", "protocol", "units", "compare", "settings"}
DEPTH_FRAME_KEYS = {"frame", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "scale", "n_valid",
                    "n_excluded", "n_nonfinite"}
# Issue 13: ate_snippet / re_snippet are now the reference's numbers (floats, its windows and
# normalisation; RE in radians), the old RMSE variant is ate_window_rmse; pairing is reported.
POSE_KEYS = {"ate_sim3", "ate_sim3_m", "sim3_scale", "ate_snippet", "ate_snippet_std", "ate_snippet_ci95", "re_snippet",
             "re_snippet_std", "re_snippet_ci95", "ate_window_rmse", "rpe_trans", "rpe_rot", "n_poses", "n_snippets",
             "track_length", "per_snippet", "units", "association", "plot", "settings"}
PC_KEYS = {"mode", "accuracy", "sq_rel", "rmse_log", "completeness", "chamfer", "fscore", "n_frames",
           "n_frames_total", "n_frames_excluded", "per_frame", "warnings", "protocol", "units", "settings"}
MESH_KEYS = {"mode", "accuracy", "completeness", "chamfer", "fscore", "precision", "recall", "tau", "n_pred_points",
             "n_gt_points", "pred_kind", "gt_kind", "crop_margin", "n_samples", "seed", "units", "settings"}
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Issue 30: every metric names its unit (lengths: mm, the GT's unit; ate_sim3_m: metres, as evo).
DEPTH_UNITS = {"abs_rel": "ratio", "sq_rel": "mm", "rmse": "mm", "rmse_log": "log ratio", "a1": "fraction",
               "a2": "fraction", "a3": "fraction", "scale": "ratio", "min_depth": "mm", "max_depth": "mm"}


@pytest.fixture
def depth_files(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.uniform(10, 120, (6, 24, 32)).astype(np.float32)
    gt[:, :3] = 0  # unknown rows
    pred = (gt * 2.0 + rng.normal(0, 2.0, gt.shape))[:, ::2, ::2].astype(np.float32)  # half size, noisy
    np.savez(tmp_path / "gt.npz", data=gt)
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "pred.npy", pred)
    return tmp_path


def _json(path):
    return json.loads(path.read_text())


def test_eval_depth_json_keys_ci_and_self_compare(depth_files, capsys):
    d = depth_files
    rc = main(["eval-depth", "--pred", str(d / "pred.npy"), "--gt", str(d / "gt.npz"), "--json", str(d / "o.json"),
               "--compare", str(d / "pred.npy")])
    assert rc == 0
    r = _json(d / "o.json")
    assert set(r) == DEPTH_KEYS
    assert r["n_frames"] == 6 and r["n_frames_excluded"] == 0 and r["warnings"] == []
    for k in METRICS:
        assert set(r[k]) == {"mean", "ci95"}
        lo, hi = r[k]["ci95"]
        assert lo <= r[k]["mean"] <= hi
        assert r[k]["mean"] == pytest.approx(np.mean([f[k] for f in r["per_frame"]]))
        c = r["compare"]["metrics"][k]
        assert c["t_test_p"] >= 0.05 and c["wilcoxon_p"] >= 0.05  # identical inputs: no difference
    assert r["per_frame"][0].keys() == DEPTH_FRAME_KEYS
    assert r["per_frame"][0]["scale"] == pytest.approx(0.5, rel=0.05)
    out = capsys.readouterr().out
    assert "| abs_rel |" in out and "Wilcoxon" in out


def test_eval_depth_compare_detects_worse_prediction(depth_files):
    d = depth_files
    rng = np.random.default_rng(1)
    worse = np.load(d / "pred.npy") * rng.uniform(0.7, 1.3, (6, 12, 16)).astype(np.float32)
    np.save(d / "worse.npy", worse)
    assert main(["eval-depth", "--pred", str(d / "pred.npy"), "--gt", str(d / "gt.npy"), "--compare",
                 str(d / "worse.npy"), "--json", str(d / "o.json")]) == 0
    c = _json(d / "o.json")["compare"]["metrics"]["abs_rel"]
    assert c["t_test_p"] < 0.05 and c["mean_diff"] < 0


def test_eval_depth_disp_and_predict_folder(tmp_path):
    from recon.geometry import depth_to_disp

    gt = np.random.default_rng(2).uniform(10, 100, (3, 16, 20)).astype(np.float32)
    (tmp_path / "p").mkdir()
    np.save(tmp_path / "p" / "disp.npy", depth_to_disp(gt).astype(np.float32))
    np.save(tmp_path / "gt.npy", gt)
    assert main(["eval-depth", "--pred", str(tmp_path / "p"), "--gt", str(tmp_path / "gt.npy"), "--disp",
                 "--no-median-scaling", "--json", str(tmp_path / "o.json")]) == 0
    assert _json(tmp_path / "o.json")["abs_rel"]["mean"] == pytest.approx(0, abs=1e-5)


def test_eval_depth_run_folder_pngs(tmp_path):
    gt = np.random.default_rng(3).uniform(10, 100, (2, 16, 20)).astype(np.float32)
    (tmp_path / "run" / "depth").mkdir(parents=True)
    for i, g in enumerate(gt):
        cv2.imwrite(str(tmp_path / "run" / "depth" / f"{i:06d}.png"), np.round(g / 0.01).astype(np.uint16))
    np.save(tmp_path / "gt.npy", gt)
    assert main(["eval-depth", "--pred", str(tmp_path / "run"), "--gt", str(tmp_path / "gt.npy"),
                 "--no-median-scaling", "--json", str(tmp_path / "o.json")]) == 0
    assert _json(tmp_path / "o.json")["rmse"]["mean"] < 0.01  # 0.01 mm quantisation


def test_eval_depth_reads_the_unit_a_depth_png_states(tmp_path):
    """Without a summary.json, the PNGs' own 'depth unit' text chunk gives the step (here 0.1 mm)."""
    from recon.pngtext import add_png_text

    gt = np.random.default_rng(4).uniform(10, 100, (2, 16, 20)).astype(np.float32)
    (tmp_path / "run" / "depth").mkdir(parents=True)
    for i, g in enumerate(gt):
        ok, buf = cv2.imencode(".png", np.round(g / 0.1).astype(np.uint16))
        (tmp_path / "run" / "depth" / f"{i:06d}.png").write_bytes(add_png_text(buf, {"depth unit": "0.1 mm"}))
    np.save(tmp_path / "gt.npy", gt)
    assert main(["eval-depth", "--pred", str(tmp_path / "run"), "--gt", str(tmp_path / "gt.npy"),
                 "--no-median-scaling", "--json", str(tmp_path / "o.json")]) == 0
    assert _json(tmp_path / "o.json")["rmse"]["mean"] < 0.05  # read as 0.1 mm steps (not 0.01 mm: 90 % off)


def test_eval_depth_bad_inputs(depth_files, capsys):
    d = depth_files
    np.save(d / "short.npy", np.load(d / "pred.npy")[:4])
    out = d / "never.json"
    assert main(["eval-depth", "--pred", str(d / "short.npy"), "--gt", str(d / "gt.npy"), "--json", str(out)]) == 2
    assert "4 frames" in capsys.readouterr().err and not out.exists()
    (d / "junk.npy").write_bytes(b"not a numpy file at all")
    assert main(["eval-depth", "--pred", str(d / "junk.npy"), "--gt", str(d / "gt.npy"), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert "junk.npy" in err and "Traceback" not in err and not out.exists()
    np.savez(d / "wrongkey.npz", depth=np.ones((6, 4, 4)))
    assert main(["eval-depth", "--pred", str(d / "pred.npy"), "--gt", str(d / "wrongkey.npz")]) == 2
    assert "'data'" in capsys.readouterr().err
    assert main(["eval-depth", "--pred", str(d / "missing.npy"), "--gt", str(d / "gt.npy")]) == 2
    # all GT invalid -> error, nothing written
    np.save(d / "zeros.npy", np.zeros((6, 24, 32), np.float32))
    assert main(["eval-depth", "--pred", str(d / "pred.npy"), "--gt", str(d / "zeros.npy"), "--json", str(out)]) == 2
    assert not out.exists()
    assert not list(d.glob(".never.json*"))  # no temporary left behind


def test_eval_depth_warnings_for_empty_gt_frame_and_nan(depth_files):
    d = depth_files
    gt = np.load(d / "gt.npy")
    gt[2] = 0  # frame 2: no valid GT
    np.save(d / "gt2.npy", gt)
    pred = np.load(d / "pred.npy")
    pred[4, 5, 5], pred[4, 6, 6], pred[4, 7, 7] = np.nan, np.inf, -np.inf
    np.save(d / "pred2.npy", pred)
    assert main(["eval-depth", "--pred", str(d / "pred2.npy"), "--gt", str(d / "gt2.npy"), "--json", str(d / "o.json")]) == 0
    r = _json(d / "o.json")
    assert r["n_frames"] == 5 and r["n_frames_excluded"] == 1 and r["n_frames_total"] == 6
    kinds = {(w["frame"], w["kind"]): w["count"] for w in r["warnings"]}
    assert kinds[(2, "no_valid_gt")] == 1
    assert kinds[(4, "nonfinite_pred")] == 3
    f4 = next(f for f in r["per_frame"] if f["frame"] == 4)
    assert f4["n_nonfinite"] == 3 and f4["n_excluded"] > 0
    assert all(math.isfinite(f4[k]) for k in METRICS)


def test_eval_depth_names_units_in_json_and_table(depth_files, capsys):
    d = depth_files
    assert main(["eval-depth", "--pred", str(d / "pred.npy"), "--gt", str(d / "gt.npz"), "--json", str(d / "o.json")]) == 0
    assert _json(d / "o.json")["units"] == DEPTH_UNITS
    table = capsys.readouterr().out
    assert "| metric | unit | mean | 95% CI |" in table
    assert "| rmse | mm |" in table and "| abs_rel | ratio |" in table and "| a1 | fraction |" in table


# --------------------------------------------------------------------------- pose
def _trajectory(n=12, seed=0):
    from recon.geometry import axis_angle_to_matrix_np

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = axis_angle_to_matrix_np(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), 0))
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)), 0)
    return T


def test_eval_pose_tum_relative_and_plot(tmp_path):
    gt = _trajectory()
    write_tum(tmp_path / "gt.txt", gt)
    # recon predict's poses.npy: entry i maps camera i into camera i+1 = inv(T_{i+1}) @ T_i, at scale 0.1
    pred = gt.copy()
    pred[:, :3, 3] *= 0.1
    rel = np.linalg.inv(pred[1:]) @ pred[:-1]
    np.save(tmp_path / "poses.npy", rel)
    png = tmp_path / "traj.png"
    assert main(["eval-pose", "--pred", str(tmp_path / "poses.npy"), "--relative", "--gt", str(tmp_path / "gt.txt"),
                 "--plot", str(png), "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert set(r) == POSE_KEYS
    # 11 motions: the reference's loop has windows i = 0..9 (range(0, N - 1)), the last two shorter
    assert r["n_poses"] == 12 and r["n_snippets"] == 10 and len(r["per_snippet"]) == 10
    assert [s["n_positions"] for s in r["per_snippet"]] == [5] * 8 + [4, 3]
    assert r["ate_snippet"] == pytest.approx(0, abs=1e-6) and r["ate_window_rmse"] == pytest.approx(0, abs=1e-6)
    assert r["ate_sim3"] == pytest.approx(0, abs=1e-6) and r["sim3_scale"] == pytest.approx(10.0)
    assert r["re_snippet"] == pytest.approx(0, abs=1e-6) and r["rpe_rot"] == pytest.approx(0, abs=1e-5)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > img.shape[0]
    left, right = img[:, : img.shape[1] // 2], img[:, img.shape[1] // 2 :]
    for half in (left, right):  # both panels have red (prediction) and green (GT) ink
        assert np.any((half[..., 2] > 150) & (half[..., 1] < 80))
        assert np.any((half[..., 1] > 100) & (half[..., 2] < 80))


def _umeyama_rmse(P, G):
    """Sim(3)-aligned position RMSE (Umeyama 1991), written out here as evo computes it."""
    mp, mg = P.mean(0), G.mean(0)
    p, g = P - mp, G - mg
    U, D, Vt = np.linalg.svd(g.T @ p / len(P))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (p ** 2).sum(1).mean()
    return float(np.sqrt((((s * (R @ p.T)).T - g) ** 2).sum(1).mean()))


def test_eval_pose_on_tum_metres_reports_mm_and_evo_metres(tmp_path, capsys):
    """Two TUM files in metres (as evo reads them): ate_sim3 in mm, ate_sim3_m = what evo prints (m),
    and both the JSON and the table say which is which."""
    gt = _trajectory(12, seed=3)
    pred = gt.copy()
    pred[:, :3, 3] = 0.5 * pred[:, :3, 3] + np.random.default_rng(4).normal(scale=2.0, size=(12, 3))  # mm
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", pred)
    assert main(["eval-pose", "--pred", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "gt.txt"),
                 "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    m = {n: np.loadtxt(tmp_path / f"{n}.txt", comments="#")[:, 1:4] for n in ("gt", "est")}  # metres
    expected_m = _umeyama_rmse(m["est"], m["gt"])
    assert r["ate_sim3_m"] == pytest.approx(expected_m, rel=1e-6)
    assert r["ate_sim3"] == pytest.approx(1000 * expected_m, rel=1e-6)
    assert r["units"]["ate_sim3"] == "mm" and r["units"]["ate_sim3_m"] == "m"
    assert {r["units"][k] for k in ("ate_snippet", "rpe_trans", "ate_window_rmse")} == {"mm"}
    assert r["units"]["re_snippet"] == "rad" and r["units"]["rpe_rot"] == "deg" and r["units"]["sim3_scale"] == "ratio"
    table = capsys.readouterr().out
    assert "| metric | unit | value | 95% CI |" in table
    assert f"| ate_sim3 | mm | {1000 * expected_m:.4f} |" in table and f"| ate_sim3_m | m | {expected_m:.6f} |" in table
    assert "| re_snippet | rad |" in table and "| rpe_rot | deg |" in table


def test_eval_pose_npy_noise_and_bad_input(tmp_path, capsys):
    gt = _trajectory(10, seed=1)
    pred = gt.copy()
    pred[:, :3, 3] += np.random.default_rng(2).normal(scale=0.2, size=(10, 3))
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "pred.npy", pred)
    assert main(["eval-pose", "--pred", str(tmp_path / "pred.npy"), "--gt", str(tmp_path / "gt.npy"),
                 "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert 0 < r["ate_sim3"] < 0.3 and r["ate_snippet_ci95"][0] <= r["ate_snippet"] <= r["ate_snippet_ci95"][1]
    np.save(tmp_path / "short.npy", pred[:7])
    assert main(["eval-pose", "--pred", str(tmp_path / "short.npy"), "--gt", str(tmp_path / "gt.npy")]) == 2
    assert "7 poses" in capsys.readouterr().err
    bad = pred.copy()
    bad[3, 0, 3] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    assert main(["eval-pose", "--pred", str(tmp_path / "nan.npy"), "--gt", str(tmp_path / "gt.npy")]) == 2
    (tmp_path / "bad.txt").write_text("0 1 2 3\n")
    assert main(["eval-pose", "--pred", str(tmp_path / "bad.txt"), "--gt", str(tmp_path / "gt.npy")]) == 2


# --------------------------------------------------------------------------- point cloud
def test_eval_pointcloud_depth_mode(tmp_path):
    H, W = 48, 64
    y, x = np.mgrid[0:H, 0:W]
    gt = (40.0 + 0.2 * x + 0.1 * y)[None].repeat(3, 0).astype(np.float32)  # slanted plane
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "same.npy", gt * 3.0)
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "same.npy"), "--gt", str(tmp_path / "gt.npy"),
                 "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert set(r) == PC_KEYS and r["mode"] == "depth"
    assert {k: r["units"][k] for k in ("accuracy", "sq_rel", "rmse_log", "completeness", "chamfer", "fscore")} == \
        {"accuracy": "mm", "sq_rel": "mm", "rmse_log": "log ratio", "completeness": "mm", "chamfer": "mm",
         "fscore": "fraction"}
    assert r["accuracy"]["mean"] == pytest.approx(0, abs=1e-4) and r["fscore"]["mean"] == 1.0  # float32 rounding
    # K defaults to the SCARED normalised K at the GT size
    assert r["settings"]["K"][0][0] == pytest.approx(0.82 * W) and r["settings"]["K"][1][2] == pytest.approx(0.5 * H)
    # explicit intrinsics file
    np.savetxt(tmp_path / "K.txt", np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]))
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "same.npy"), "--gt", str(tmp_path / "gt.npy"),
                 "--intrinsics", str(tmp_path / "K.txt"), "--json", str(tmp_path / "o2.json")]) == 0
    assert _json(tmp_path / "o2.json")["settings"]["K"][0][0] == 50.0
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "same.npy"), "--gt", str(tmp_path / "gt.npy"),
                 "--stride", "2", "--json", str(tmp_path / "o3.json")]) == 0
    assert _json(tmp_path / "o3.json")["per_frame"][0]["n_valid"] == (H // 2) * (W // 2)
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "same.npy"), "--gt", str(tmp_path / "gt.npy"),
                 "--stride", "0"]) == 2


def test_eval_pointcloud_mesh_mode(tmp_path):
    quad = trimesh.Trimesh(vertices=[[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    quad.export(tmp_path / "gt.ply")
    quad.copy().apply_translation([0, 0, 1.0]).export(tmp_path / "pred.ply")
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "pred.ply"), "--gt", str(tmp_path / "gt.ply"),
                 "--samples", "20000", "--tau", "2", "--json", str(tmp_path / "o.json")]) == 0
    r = _json(tmp_path / "o.json")
    assert set(r) == MESH_KEYS and r["mode"] == "mesh"
    assert r["units"] == {"accuracy": "mm", "completeness": "mm", "chamfer": "mm", "precision": "fraction",
                          "recall": "fraction", "fscore": "fraction", "tau": "mm", "crop_margin": "mm"}
    assert r["accuracy"] == pytest.approx(1.0, abs=0.05) and r["fscore"] == 1.0
    (tmp_path / "broken.ply").write_text("ply\nthis is not a mesh\n")
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "broken.ply"), "--gt", str(tmp_path / "gt.ply")]) == 2


# --------------------------------------------------------------------------- export-gt on a SCARED-layout folder
def _write_scared(root, n=4, W=32, H=24):
    """A tiny SCARED keyframe in the reference's extracted layout (FACTS.md), written by hand."""
    from recon.geometry import axis_angle_to_matrix_np

    d = root / "image_02" / "data"
    (d / "groundtruth").mkdir(parents=True)
    (d / "frame_data").mkdir()
    rng = np.random.default_rng(7)
    depths, cams = [], []
    for i in range(n):
        cv2.imwrite(str(d / f"{i + 1:010d}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        z = rng.uniform(20, 80, (H, W)).astype(np.float32)
        z[0, 0] = 0  # unknown
        xyz_bgr = np.dstack([z, np.zeros_like(z), np.zeros_like(z)])  # channels [Z, Y, X] as read by OpenCV
        cv2.imwrite(str(d / "groundtruth" / f"scene_points{i:06d}.tiff"), xyz_bgr)
        cam = np.eye(4)  # camera-pose: keyframe camera -> camera i
        cam[:3, :3] = axis_angle_to_matrix_np(rng.normal(scale=0.1, size=3))
        cam[:3, 3] = rng.normal(size=3) * 2
        K = [[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1]]
        (d / "frame_data" / f"frame_data{i:06d}.json").write_text(json.dumps(
            {"camera-pose": cam.tolist(), "camera-calibration": {"KL": K, "DL": [0] * 5}}))
        depths.append(z)
        cams.append(cam)
    return np.stack(depths), np.stack(cams)


def test_export_gt_and_eval_from_sequence(tmp_path):
    pytest.importorskip("recon.data", reason="sequence loader")
    from recon import data

    if not hasattr(data, "open_sequence"):
        pytest.skip("recon.data.open_sequence not available yet")
    seq = tmp_path / "kf"
    depths, cams = _write_scared(seq)
    out = tmp_path / "gt_depths.npz"
    assert main(["export-gt", "--sequence", str(seq), "--out", str(out), "--poses"]) == 0
    with np.load(out) as z:
        assert z.files == ["data"]
        np.testing.assert_allclose(z["data"], depths, rtol=1e-6)
    with np.load(tmp_path / "gt_depths_poses.npz") as z:
        rel = z["data"]
    assert rel.shape == (3, 4, 4)
    for i in range(1, 4):  # FACTS.md: pose_i . pose_{i-1}^-1, mapping camera i-1 into camera i
        np.testing.assert_allclose(rel[i - 1], cams[i] @ np.linalg.inv(cams[i - 1]), atol=1e-9)
    # the exports evaluate against the sequence itself with zero error
    np.save(tmp_path / "pred.npy", depths * 2.0)
    assert main(["eval-depth", "--pred", str(tmp_path / "pred.npy"), "--gt", str(seq), "--json", str(tmp_path / "d.json")]) == 0
    assert _json(tmp_path / "d.json")["abs_rel"]["mean"] == pytest.approx(0, abs=1e-6)
    assert main(["eval-pose", "--pred", str(tmp_path / "gt_depths_poses.npz"), "--relative", "--gt", str(seq),
                 "--snippet", "3", "--json", str(tmp_path / "p.json")]) == 0
    assert _json(tmp_path / "p.json")["ate_sim3"] == pytest.approx(0, abs=1e-6)
    assert main(["export-gt", "--sequence", str(tmp_path / "nothing_here"), "--out", str(out)]) == 2


def test_synthetic_sequence_end_to_end(tmp_path):
    synth = pytest.importorskip("recon.synth", reason="synthetic generator")
    if not hasattr(synth, "generate"):
        pytest.skip("recon.synth.generate not available yet")
    seq = synth.generate(synth.SynthConfig(frames=6, width=64, height=48), tmp_path / "syn", progress=False)
    out = tmp_path / "gt.npz"
    assert main(["export-gt", "--sequence", str(seq), "--out", str(out), "--poses"]) == 0
    with np.load(out) as z:
        depth = z["data"]
    assert depth.shape == (6, 48, 64) and (depth > 0).any()
    assert main(["eval-pose", "--pred", str(tmp_path / "gt_poses.npz"), "--relative", "--gt", str(seq),
                 "--snippet", "3", "--json", str(tmp_path / "p.json")]) == 0
    assert _json(tmp_path / "p.json")["ate_sim3"] == pytest.approx(0, abs=1e-6)
    np.save(tmp_path / "pred.npy", depth * 0.5)
    assert main(["eval-pointcloud", "--pred", str(tmp_path / "pred.npy"), "--gt", str(seq),
                 "--json", str(tmp_path / "c.json")]) == 0
    r = _json(tmp_path / "c.json")
    assert r["accuracy"]["mean"] == pytest.approx(0, abs=1e-4)
    K_seq = json.loads((seq / "sequence.json").read_text())["K"]  # K from the sequence, not the default
    np.testing.assert_allclose(r["settings"]["K"], K_seq, rtol=1e-6)
    mesh = seq / "gt_mesh.ply"
    assert main(["eval-pointcloud", "--pred", str(mesh), "--gt", str(mesh), "--samples", "5000",
                 "--json", str(tmp_path / "m.json")]) == 0
    # two independent uniform samplings of one surface: mean NN distance ~ 0.5 sqrt(area / n)
    area = trimesh.load(mesh, force="mesh").area
    assert _json(tmp_path / "m.json")["accuracy"] < math.sqrt(area / 5000)
