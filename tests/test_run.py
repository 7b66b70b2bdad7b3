"""`recon run` end to end on a tiny synthetic sequence (96x64, 10 frames).

Geometry is checked independently of the pipeline: exact point-to-mesh distances with trimesh,
the GT poses from the sequence files, colours re-projected into the images by hand.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from recon.cli import main

W, H, N = 96, 64, 10
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("data")
    generate(SynthConfig(frames=N, width=W, height=H, seed=3), root / "synthetic" / "tiny", progress=False)
    return root


@pytest.fixture(scope="module")
def oracle_out(data_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("oracle")
    code = main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                 "--depth-source", "gt", "--pose-source", "gt", "--voxel-size", "1", "--no-progress"])
    assert code == 0
    return out


def _seq(data_root):
    from recon.data import open_sequence

    return open_sequence("synthetic/tiny", data_root)


def _tiny_checkpoint(path: Path, use_flow: bool = True, poison: str | None = None) -> Path:
    import torch

    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint

    torch.manual_seed(0)
    nets = Networks(NetConfig(width=0.25, use_af=use_flow, use_of=use_flow))
    if poison is not None:  # a broken model: NaN weights in one network
        with torch.no_grad():
            for p in getattr(nets, poison).parameters():
                p.fill_(float("nan"))
    return save_checkpoint(path, nets, {"data": {"width": W, "height": H}})


def _gt_points(seq) -> np.ndarray:
    """GT surface seen by the cameras: every frame's GT depth back-projected with its GT pose (by hand)."""
    pts = []
    for i in range(len(seq)):
        f = seq.frame(i)
        K = f.intrinsics.K
        v, u = np.nonzero(f.depth > 0)
        z = f.depth[v, u]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        pts.append(cam[::5] @ f.T_world_cam[:3, :3].T + f.T_world_cam[:3, 3])
    return np.concatenate(pts)


@pytest.mark.slow
def test_oracle_mesh_matches_gt_mesh(data_root, oracle_out):
    import trimesh

    seq = _seq(data_root)
    pred = trimesh.load(oracle_out / "mesh.ply", process=False)
    gt = trimesh.load(seq.gt_mesh_path, process=False)
    rng = np.random.default_rng(0)
    samples, _ = trimesh.sample.sample_surface(pred, 4000, seed=0)
    _, d_acc, _ = trimesh.proximity.closest_point(gt, samples)  # mesh -> GT, exact
    G = _gt_points(seq)
    G = G[rng.choice(len(G), size=min(4000, len(G)), replace=False)]
    _, d_comp, _ = trimesh.proximity.closest_point(pred, G)  # seen GT -> mesh, exact
    assert d_acc.mean() < 0.5, d_acc.mean()
    assert d_comp.mean() < 0.5, d_comp.mean()


def test_outputs_load_with_expected_counts_and_colours(data_root, oracle_out):
    import json

    import open3d as o3d
    import trimesh

    summary = json.loads((oracle_out / "summary.json").read_text())
    assert summary["frames"] == N and summary["keyframes"] == N
    tm = trimesh.load(oracle_out / "mesh.ply", process=False)
    om = o3d.io.read_triangle_mesh(str(oracle_out / "mesh.ply"))
    assert len(tm.vertices) == len(om.vertices) == summary["mesh"]["vertices"] > 100
    assert len(tm.faces) == len(om.triangles) == summary["mesh"]["faces"]
    np.testing.assert_allclose(np.asarray(om.vertex_colors) * 255, tm.visual.vertex_colors[:, :3], atol=0.51)
    # Colours come from the images: project the vertices into frame 0 and compare by hand.
    f = _seq(data_root).frame(0)
    K, T = f.intrinsics.K, f.T_world_cam
    cam = (tm.vertices - T[:3, 3]) @ T[:3, :3]
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    u, v = np.rint(uv).astype(int).T
    inside = (u >= 2) & (u < W - 2) & (v >= 2) & (v < H - 2) & (cam[:, 2] > 0)
    inside[inside] &= np.abs(cam[inside, 2] - f.depth[v[inside], u[inside]]) < 1.0  # visible in frame 0
    assert inside.sum() > 100
    fused = tm.visual.vertex_colors[inside, :3] / 255.0
    err = np.abs(fused - f.image[v[inside], u[inside]])
    # Fused colours average frames under moving endoscope light: close to frame 0's pixels, and far
    # closer than the same colours matched to the wrong pixels.
    perm = np.random.default_rng(0).permutation(int(inside.sum()))  # the same pixels, shuffled
    wrong = np.abs(fused - f.image[v[inside][perm], u[inside][perm]])
    assert np.median(err) < 0.08 and np.median(err) < 0.5 * np.median(wrong)

    tp = trimesh.load(oracle_out / "points.ply", process=False)
    op = o3d.io.read_point_cloud(str(oracle_out / "points.ply"))
    assert len(tp.vertices) == len(op.points) == summary["points"] > 100
    np.testing.assert_allclose(np.asarray(op.colors) * 255, tp.colors[:, :3], atol=0.51)


def _ply_header(path: Path) -> str:
    return path.read_bytes().split(b"end_header", 1)[0].decode("ascii", "replace")


def test_ply_outputs_say_their_unit_and_have_normals_towards_the_cameras(data_root, oracle_out):
    """Both PLYs state mm in their header and carry nx ny nz; the normals point from the surface
    towards the (GT) camera centres, on the side the cameras saw it from."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    seq = _seq(data_root)
    centres = np.stack([seq.frame(i).T_world_cam[:3, 3] for i in range(N)])
    for name in ("mesh.ply", "points.ply"):
        head = _ply_header(oracle_out / name)
        assert "comment recon (units: mm)" in head and "millimetres" in head, name
        assert "property float nx" in head and "property float nz" in head, name
    om = o3d.io.read_triangle_mesh(str(oracle_out / "mesh.ply"))
    op = o3d.io.read_point_cloud(str(oracle_out / "points.ply"))
    assert om.has_vertex_normals() and op.has_normals()
    for xyz, n in ((np.asarray(om.vertices), np.asarray(om.vertex_normals)), (np.asarray(op.points), np.asarray(op.normals))):
        to_cam = centres[cKDTree(centres).query(xyz)[1]] - xyz
        cos = np.einsum("ij,ij->i", n, to_cam) / np.linalg.norm(to_cam, axis=1)
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert np.mean(cos > 0) > 0.97 and np.median(cos) > 0.5


def test_mesh_units_m_writes_metres_and_eval_reads_them_back(data_root, oracle_out, tmp_path):
    import trimesh

    out = tmp_path / "m"
    assert main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                 "--depth-source", "gt", "--pose-source", "gt", "--voxel-size", "1", "--no-progress",
                 "--no-recording", "--mesh-units", "m"]) == 0
    for name in ("mesh.ply", "points.ply"):
        head = _ply_header(out / name)
        assert "comment recon (units: m)" in head and "metres" in head and "millimetres" not in head, name
        mm = trimesh.load(oracle_out / name, process=False).vertices
        np.testing.assert_allclose(trimesh.load(out / name, process=False).vertices, mm / 1000.0, rtol=1e-6, atol=1e-9)
    # eval-pointcloud reads the metres back as mm: the mm run's numbers against the GT mesh
    import json

    gt_mesh = str(_seq(data_root).gt_mesh_path)
    for run, js in ((out, "m.json"), (oracle_out, "mm.json")):
        assert main(["eval-pointcloud", "--pred", str(run / "mesh.ply"), "--gt", gt_mesh, "--samples", "5000",
                     "--json", str(tmp_path / js)]) == 0
    r_m, r_mm = (json.loads((tmp_path / js).read_text()) for js in ("m.json", "mm.json"))
    assert r_mm["accuracy"] < 2.0 and r_m["n_gt_points"] == r_mm["n_gt_points"]  # the same crop: same unit
    assert r_m["accuracy"] == pytest.approx(r_mm["accuracy"], rel=1e-3)
    s_mm, s_m = (json.loads((d / "summary.json").read_text()) for d in (oracle_out, out))
    assert s_m["settings"]["output"]["mesh_units"] == "m" and s_m["units"]["name"] == "mm"  # the run itself stays mm
    assert s_m["evaluation"]["mesh"]["accuracy"] == pytest.approx(s_mm["evaluation"]["mesh"]["accuracy"])


def test_trajectory_and_depth_outputs(data_root, oracle_out):
    import cv2

    from recon.trajectory import read_tum

    seq = _seq(data_root)
    head, *lines = (oracle_out / "trajectory.txt").read_text().splitlines()
    assert head.startswith("# ") and "metres" in head and "camera-to-world" in head  # the file says its unit
    assert len(lines) == N and all(len(line.split(" ")) == 8 for line in lines)
    _, T = read_tum(oracle_out / "trajectory.txt")
    gt = np.stack([seq.frame(i).T_world_cam for i in range(N)])
    np.testing.assert_allclose(T, gt, atol=1e-4)

    pngs = sorted((oracle_out / "depth").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i:06d}.png" for i in range(N)]
    d3 = cv2.imread(str(pngs[3]), cv2.IMREAD_UNCHANGED)
    assert d3.dtype == np.uint16
    from PIL import Image

    with Image.open(pngs[3]) as im:  # the file says its unit (a tEXt chunk, read by Pillow)
        im.load()
        assert im.text["depth unit"] == "0.01 mm" and "0 = no depth" in im.text["Description"]
    np.testing.assert_allclose(d3 / 100.0, seq.frame(3).depth, atol=0.0051)  # units of 0.01 mm
    with np.load(oracle_out / "depth.npz") as z:
        assert z["depth"].shape == (N, H, W) and z["depth"].dtype == np.float32
        np.testing.assert_allclose(z["depth"][3], seq.frame(3).depth, atol=1e-5)
        np.testing.assert_array_equal(z["frames"], np.arange(N))


def test_recording_has_the_entities(oracle_out):
    from rerun.chunk import RrdReader

    schema = RrdReader(str(oracle_out / "recording.rrd")).store().schema()
    paths = set(schema.entity_paths())
    for p in ("/world/trajectory", "/world/camera", "/world/camera/image", "/world/camera/depth", "/world/mesh"):
        assert p in paths, paths
    assert any(p.startswith("/world/points/") for p in paths)
    kinds = set(schema.archetypes())
    for a in ("LineStrips3D", "Transform3D", "Pinhole", "EncodedImage", "DepthImage", "Points3D", "Mesh3D"):
        assert f"rerun.archetypes.{a}" in kinds, kinds


@pytest.mark.slow
def test_killed_run_leaves_no_partial_mesh(data_root, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "recon", "run", "--sequence", "synthetic/tiny", "--data-root", str(data_root),
           "--out", str(out), "--depth-source", "gt", "--pose-source", "gt", "--batch-size", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if list(out.glob(".recon-partial-*/depth/000000.png")):  # first frames written: kill now
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    visible = [p.name for p in out.iterdir() if not p.name.startswith(".")]
    assert visible == []
    assert not list(out.rglob("mesh.ply"))


def test_failure_midway_cleans_up(data_root, tmp_path, monkeypatch):
    import pipelines.run_sinks as run_module

    real = run_module.write_ply

    def failing(path, *a, **k):
        if Path(path).name == "points.ply":  # mesh.ply is already staged by now
            raise KeyboardInterrupt
        return real(path, *a, **k)

    monkeypatch.setattr(run_module, "write_ply", failing)  # where the run looks it up
    out = tmp_path / "interrupted"
    code = main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                 "--depth-source", "gt", "--pose-source", "gt", "--no-progress", "--no-eval", "--frames", "3"])
    assert code == 130
    assert not out.exists()  # the run made the folder, and removed it again with nothing in it


@pytest.mark.slow
def test_network_mode_end_to_end(data_root, tmp_path):
    import json

    from rerun.chunk import RrdReader

    ckpt = _tiny_checkpoint(tmp_path / "tiny.ckpt")
    out = tmp_path / "net"
    code = main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                 "--weights", str(ckpt), "--no-progress", "--stride", "2", "--precision", "fp32"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["depth_source"] == s["pose_source"] == "net" and s["keyframes"] == N // 2
    assert s["scale"]["mode"] == "gt" and s["units"]["name"] == "mm"
    assert set(s["evaluation"]["depth"]) >= {"abs_rel", "rmse", "a1"} and "ate_sim3" in s["evaluation"]["pose"]
    assert "accuracy" in s["evaluation"]["mesh"]
    ev = s["evaluation"]  # every number names its unit (issue 30)
    assert ev["depth"]["units"]["rmse"] == "mm" and ev["depth"]["units"]["abs_rel"] == "ratio"
    assert ev["pose"]["units"]["ate_sim3"] == "mm" and ev["pose"]["ate_sim3_m"] == pytest.approx(ev["pose"]["ate_sim3"] / 1000)
    assert ev["mesh"]["units"]["accuracy"] == "mm" and ev["mesh"]["units"]["completeness_seen"] == "mm"
    with np.load(out / "depth.npz") as z:
        depth = z["depth"]
    # Per-frame median scaling: each frame's median over GT-valid pixels equals the GT median.
    seq = _seq(data_root)
    gt = seq.frame(4).depth
    valid = (gt > 1e-3) & (gt < 150)
    assert np.median(depth[4][valid]) == pytest.approx(np.median(gt[valid]), rel=1e-3)
    paths = set(RrdReader(str(out / "recording.rrd")).store().schema().entity_paths())
    assert {"/flow/appearance", "/flow/optical", "/flow/visibility", "/flow/refined"} <= paths


def test_broken_model_nan_is_named(data_root, tmp_path, capsys):
    for net, what in (("depth", "depth"), ("pose", "pose")):
        ckpt = _tiny_checkpoint(tmp_path / f"nan_{net}.ckpt", use_flow=False, poison=net)
        out = tmp_path / f"nan_{net}"
        code = main(["run", "--sequence", "synthetic/tiny", "--data-root", str(data_root), "--out", str(out),
                     "--weights", str(ckpt), "--no-progress", "--no-recording", "--precision", "fp32"])
        err = capsys.readouterr().err
        assert code == 2
        assert f"frame {0 if net == 'depth' else 1}: the network produced NaN/inf {what}" in err
        assert not (out / "mesh.ply").exists()


def test_bad_inputs_exit_2(data_root, tmp_path, capsys):
    base = ["run", "--data-root", str(data_root), "--no-progress", "--no-recording", "--no-eval"]
    cases = [
        (["--sequence", "synthetic/nope"], "not found"),
        (["--sequence", "synthetic/tiny", "--weights", str(tmp_path / "missing.ckpt")], "weights not found"),
        (["--sequence", "synthetic/tiny", "--depth-source", "gt", "--pose-source", "gt", "--max-depth", "1"],
         "no keyframe has depth within the depth cap"),
        (["--sequence", "synthetic/tiny", "--depth-source", "gt", "--pose-source", "gt", "--block-count", "2"],
         "--block-count"),
    ]
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    cases.append((["--sequence", "synthetic/tiny", "--weights", str(bad)], str(bad)))
    for extra, msg in cases:
        code = main(base + extra + ["--out", str(tmp_path / "o"), "--frames", "3"])
        err = capsys.readouterr().err
        assert code == 2, (extra, err)
        assert msg in err and "Traceback" not in err, (extra, err)
    assert not (tmp_path / "o" / "mesh.ply").exists()


def test_default_falls_back_to_oracle_without_demo_weights(data_root, tmp_path, monkeypatch, capsys):
    import hashlib

    import pipelines.reconstruct as rc
    import pipelines.run_plan as plan
    from pipelines.run_config import EvaluationConfig, RecordingConfig

    off = dict(progress=False, recording=RecordingConfig(enabled=False), evaluation=EvaluationConfig(enabled=False),
               max_frames=3)
    monkeypatch.setattr(plan, "DEMO_WEIGHTS", tmp_path / "absent.ckpt")
    s = rc.reconstruct(rc.RunConfig(sequence="synthetic/tiny", data_root=str(data_root), out=str(tmp_path / "d"), **off))
    assert "NOTICE" in capsys.readouterr().err
    assert s.depth_source == s.pose_source == "gt" and s.provenance.weights is None
    demo = _tiny_checkpoint(tmp_path / "demo.ckpt", use_flow=False)
    monkeypatch.setattr(plan, "DEMO_WEIGHTS", demo)
    s = rc.reconstruct(rc.RunConfig(sequence="synthetic/tiny", data_root=str(data_root), out=str(tmp_path / "e"),
                                    precision="fp32", **off))
    assert s.depth_source == s.pose_source == "net"
    assert s.provenance.weights_sha256 == hashlib.sha256(demo.read_bytes()).hexdigest()


def test_demo_sequence_is_regenerated_when_made_by_an_older_generator(tmp_path, monkeypatch):
    import json

    import pipelines.reconstruct as R
    import recon.synth as synth

    calls = []
    monkeypatch.setattr(R, "generate", lambda cfg, folder, progress=True, overwrite=False: calls.append(overwrite))
    folder = tmp_path / "synthetic" / "demo"
    folder.mkdir(parents=True)
    (folder / "sequence.json").write_text(json.dumps({"version": synth.GENERATOR_VERSION}))
    assert R.ensure_demo_sequence(str(tmp_path), verbose=False) == folder and calls == []  # current: kept
    (folder / "sequence.json").write_text(json.dumps({"version": synth.GENERATOR_VERSION - 1}))
    R.ensure_demo_sequence(str(tmp_path), verbose=False)
    (folder / "sequence.json").unlink()
    R.ensure_demo_sequence(str(tmp_path), verbose=False)
    assert calls == [True, True]  # older version and missing: regenerated in place
