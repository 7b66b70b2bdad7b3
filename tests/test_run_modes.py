"""`recon run` as a user without ground truth runs it: a video + intrinsics, the scale modes,
re-runs into the same folder, provenance. GT is generated alongside but hidden from the run and
only used by the checks."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from recon.cli import main

DEMO = Path(__file__).resolve().parent.parent / "recon" / "assets" / "demo.ckpt"
N = 24


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    """A synthetic SCARED-layout sequence (with GT) and the same frames as clip.mp4 + K.txt (without)."""
    import cv2

    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("scene")
    seq = generate(SynthConfig(frames=N, seed=5), root / "synthetic" / "gt", progress=False)
    frames = sorted((seq / "image_02" / "data").glob("*.png"))
    user = root / "user"
    user.mkdir()
    writer = cv2.VideoWriter(str(user / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (320, 256))
    for f in frames:
        writer.write(cv2.imread(str(f)))
    writer.release()
    K = np.array([[0.82 * 320, 0, 160], [0, 1.02 * 256, 128], [0, 0, 1]])  # what the generator renders with
    np.savetxt(user / "K.txt", K)
    return {"root": root, "gt": seq, "video": user / "clip.mp4", "K": user / "K.txt"}


def _run(args: list[str]) -> dict:
    assert main(["run", "--no-progress", *args]) == 0
    out = Path(args[args.index("--out") + 1])
    return json.loads((out / "summary.json").read_text())


def _anchored_scale(T: np.ndarray, gt: np.ndarray) -> float:
    """Least-squares s with s * positions ~ GT positions; both worlds are the first camera."""
    p, g = T[:, :3, 3], gt[:, :3, 3]
    return float((p * g).sum() / (p * p).sum())


@pytest.fixture(scope="module")
def video_run(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("video")
    _run(["--sequence", str(scene["video"]), "--intrinsics", str(scene["K"]), "--out", str(out)])
    return out


@pytest.fixture(scope="module")
def gt_scaled_run(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gtscaled")
    _run(["--sequence", str(scene["gt"]), "--out", str(out), "--no-recording"])
    return out


def test_video_without_gt_is_in_relative_units(scene, video_run):
    import cv2

    s = json.loads((video_run / "summary.json").read_text())
    assert s["scale"]["mode"] == "relative" and s["units"]["name"] == "relative"
    assert s["evaluation"] == {} and s["frames"] == N
    assert "relative units" in (video_run / "mesh.ply").read_bytes()[:600].decode("ascii", "replace")
    with np.load(video_run / "depth.npz") as z:
        d0 = z["depth"][0]
    assert np.median(d0[d0 > 0]) == pytest.approx(1.0, rel=1e-4)  # the stated reference: frame 0's median = 1
    png = cv2.imread(str(video_run / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and len(np.unique(png)) > 2000  # precision kept in relative units
    from PIL import Image

    with Image.open(video_run / "depth" / "000003.png") as im:
        im.load()
        assert im.text["depth unit"] == "0.0001 relative units"
    head, *rows = (video_run / "trajectory.txt").read_text().splitlines()
    assert head.startswith("# ") and "relative units" in head and "metres" not in head  # the file says its unit
    stamps = [float(line.split(" ")[0]) for line in rows]
    np.testing.assert_allclose(stamps, np.arange(N) / 20.0, atol=1e-6)  # the video's frame rate
    assert s["fusion"]["voxel_size"] == pytest.approx(s["fusion"]["median_depth_first_keyframe"] / 80, rel=1e-6)


@pytest.mark.slow
def test_video_mesh_is_as_good_as_the_gt_scaled_run(scene, video_run, gt_scaled_run):
    """Aligned to the hidden GT through its trajectory only, the relative-units mesh is about as
    accurate as the mesh of the per-frame GT-scaled run on the same frames. Three alignments: the
    Sim(3) of the camera positions (Umeyama); the least-squares scale of the positions alone (both
    worlds are the first camera); and the depth's scale against its GT. (With ``--tracking none``,
    PoseNet's translations come out ~1.8x shorter than its depth implies here and the trajectory
    alignments put both meshes ~31 mm off; photo tracking, the default, makes the trajectory agree
    with the depth.)"""
    import trimesh

    from recon.data import open_sequence
    from recon.evaluation import surface_metrics
    from recon.metrics import umeyama_alignment
    from recon.trajectory import read_trajectory

    seq = open_sequence(str(scene["gt"]))
    gt_T = seq.poses()
    acc: dict[tuple[str, str], float] = {}
    for name, out, file_units_per_run_unit in (("video", video_run, 1000.0), ("gt", gt_scaled_run, 1.0)):
        # A relative-units TUM file holds the units as they are; read_trajectory takes them for
        # metres (x1000), hence the factor back to the mesh's units.
        T = read_trajectory(out / "trajectory.txt").T_world_cam
        T[:, :3, 3] /= file_units_per_run_unit
        mesh = trimesh.load(out / "mesh.ply", process=False)
        assert len(mesh.faces) > 1000
        v = np.asarray(mesh.vertices, np.float64)
        s, R, t = umeyama_alignment(T[:, :3, 3], gt_T[:, :3, 3])
        # the depth's own scale: the median over frames of each frame's GT / depth median ratio (one
        # frame's ratio is not it: the network's scale on frame 0 was 8 % off its mean here)
        with np.load(out / "depth.npz") as z:
            ratios = []
            for i, d in enumerate(z["depth"]):
                g = seq.frame(i, size=d.shape[::-1]).depth
                ok = (g > 0) & (d > 0)
                ratios.append(np.median(g[ok]) / np.median(d[ok]))
        s_depth = float(np.median(ratios))
        for how, aligned in (("sim3", s * v @ R.T + t), ("scale", v * _anchored_scale(T, gt_T)),
                             ("depth", v * s_depth)):
            acc[name, how] = surface_metrics((aligned, mesh.faces), seq.gt_mesh_path, n_samples=20000).accuracy
    for how in ("sim3", "scale", "depth"):
        assert acc["video", how] < 1.3 * acc["gt", how] + 1.0, acc


def test_fixed_scale_multiplies_network_depth(scene, tmp_path):
    import torch

    from recon.checkpoints import load_weights
    from recon.data import open_sequence
    from recon.geometry import disp_to_depth

    out = tmp_path / "fixed"
    s = _run(["--sequence", str(scene["video"]), "--intrinsics", str(scene["K"]), "--out", str(out), "--scale", "70",
              "--frames", "3", "--precision", "fp32", "--no-recording"])
    assert s["scale"]["mode"] == "fixed" and s["units"]["name"] == "mm"
    # Independently: the network's sigmoid output by hand, Monodepth2's disp_to_depth, times 70.
    nets = load_weights(DEMO).networks
    img = open_sequence(str(scene["video"]), intrinsics=str(scene["K"])).frame(2, size=(160, 128)).image
    with torch.no_grad():
        disp = nets.depth(torch.from_numpy(img).permute(2, 0, 1)[None]).disp[0][0, 0].numpy()
    with np.load(out / "depth.npz") as z:
        np.testing.assert_allclose(z["depth"][2], 70.0 * disp_to_depth(disp.astype(np.float64))[1], rtol=1e-4)


def test_stereo_scale_is_within_3_percent_of_the_gt_factor(tmp_path):
    """The stereo factor against the GT factor of the same frames: the median over those frames
    of median(GT depth) / median(network depth) on the GT-valid pixels."""
    from recon.data import open_sequence
    from recon.synth import SynthConfig, generate

    seq_dir = generate(SynthConfig(frames=12, seed=7, layout="scared-download"), tmp_path / "dl", progress=False)
    common = ["--sequence", str(seq_dir), "--no-recording", "--no-eval"]
    st = _run(common + ["--out", str(tmp_path / "s"), "--scale-mode", "stereo"])
    assert st["scale"]["mode"] == "stereo" and st["units"]["name"] == "mm"
    factor = st["scale"]["factor"]
    seq = open_sequence(str(seq_dir))
    with np.load(tmp_path / "s" / "depth.npz") as z:
        net = {int(i): d / factor for i, d in zip(z["frames"], z["depth"])}  # back to network units
    ratios = []
    for i in st["scale"]["frames"]:
        gt = seq.frame(i, size=tuple(st["size"])).depth
        valid = (gt > 1e-3) & (gt < 150)
        ratios.append(np.median(gt[valid]) / np.median(net[i][valid]))
    assert len(ratios) >= 3
    assert factor == pytest.approx(float(np.median(ratios)), rel=0.03)
    auto = _run(common + ["--out", str(tmp_path / "a"), "--frames", "4"])  # GT depth present: gt by default
    assert auto["scale"]["mode"] == "gt"


def test_scale_mode_errors(scene, tmp_path, capsys):
    base = ["run", "--no-progress", "--no-recording", "--frames", "3", "--out", str(tmp_path / "o")]
    video = ["--sequence", str(scene["video"]), "--intrinsics", str(scene["K"])]
    for extra, msg in ((["--scale-mode", "gt"], "needs GT depth"),
                       (["--scale-mode", "stereo"], "needs a right view"),
                       (["--scale-mode", "fixed"], "needs --scale"),
                       (["--scale", "5", "--scale-mode", "relative"], "drop one of them"),
                       (["--scale", "-2"], "must be a positive number"),
                       (["--scale", "1"], "is the scale right")):  # ~0.2 mm of depth: an empty surface
        assert main(base + video + extra) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        # one error line first; what the run noticed before failing follows it
        assert msg in err[0] and not any("Traceback" in e for e in err), err
        assert all(e.startswith("NOTICE") for e in err[1:]), err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_rerun_replaces_outputs_and_keeps_no_stale_files(scene, tmp_path):
    out = tmp_path / "again"
    args = ["--sequence", str(scene["video"]), "--intrinsics", str(scene["K"]), "--out", str(out), "--frames", "4"]
    old = os.umask(0o022)
    try:
        _run(args)
        assert (out / "recording.rrd").is_file()
        _run(args + ["--no-recording", "--stride", "2"])
    finally:
        os.umask(old)
    assert not (out / "recording.rrd").exists()  # not written this time: the old one is gone too
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{i:06d}.png" for i in range(4)]
    for name in ("mesh.ply", "points.ply", "trajectory.txt", "summary.json", "depth.npz", "config.yaml"):
        assert (out / name).stat().st_mode & 0o777 == 0o644, name
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [".recon-output"]  # the marker, no temps


def test_summary_provenance_and_no_machine_paths(scene, video_run):
    import hashlib

    import recon

    text = (video_run / "summary.json").read_text()
    s = json.loads(text)
    prov = s["provenance"]
    assert prov["recon_version"] == recon.__version__ and prov["date"][:4].isdigit()
    assert prov["weights_sha256"] == hashlib.sha256(DEMO.read_bytes()).hexdigest()
    for root in (str(scene["root"]), str(Path.cwd()), str(Path.home())):
        assert root not in text and root not in (video_run / "config.yaml").read_text()


def test_python_api(scene, tmp_path):
    import cv2

    import recon

    img = cv2.imread(str(sorted((scene["gt"] / "image_02" / "data").glob("*.png"))[0]))[..., ::-1]
    depth = recon.predict_depth(img)
    assert depth.shape == img.shape[:2] and depth.dtype == np.float32 and np.all(depth > 0)
    np.testing.assert_allclose(recon.predict_depth(img, scale=10.0), 10.0 * depth, rtol=1e-6)
    s = recon.reconstruct(str(scene["video"]), intrinsics=str(scene["K"]), out=str(tmp_path / "api"),
                          max_frames=4, recording={"enabled": False})
    assert s.scale.mode == "relative" and len(s.mesh.faces) > 0
    assert json.loads((tmp_path / "api" / "summary.json").read_text())["mesh"]["faces"] == len(s.mesh.faces)


@pytest.mark.slow
def test_summary_equals_the_eval_commands_on_the_run_files(scene, gt_scaled_run, tmp_path):
    """summary.json's metrics are those `recon eval-depth`, `eval-pose` and `eval-pointcloud`
    give on the run's own output files against the sequence's GT."""
    s = json.loads((gt_scaled_run / "summary.json").read_text())
    ev = s["evaluation"]
    gt = str(scene["gt"])
    for cmd, extra in (("eval-depth", ["--pred", str(gt_scaled_run), "--gt", gt]),
                       ("eval-pose", ["--pred", str(gt_scaled_run / "trajectory.txt"), "--gt", gt]),
                       ("eval-pointcloud", ["--pred", str(gt_scaled_run / "mesh.ply"), "--gt",
                                            str(scene["gt"] / "gt_mesh.ply"),
                                            "--samples", str(ev["mesh"]["n_samples"])])):
        out = tmp_path / f"{cmd}.json"
        assert main([cmd, *extra, "--json", str(out)]) == 0
        got = json.loads(out.read_text())
        if cmd == "eval-depth":
            for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1"):
                # depth.npz holds the scaled float32 maps; median scaling makes the factor cancel
                assert got[k]["mean"] == pytest.approx(ev["depth"][k]["mean"], rel=1e-5), k
        elif cmd == "eval-pose":
            for k in ("ate_sim3", "ate_snippet", "re_snippet"):
                # the TUM file's 6-decimal metres (1 um) are the only difference
                assert got[k] == pytest.approx(ev["pose"][k], rel=1e-3, abs=1e-3), k
        else:
            for k in ("accuracy", "completeness", "fscore"):
                assert got[k] == pytest.approx(ev["mesh"][k], rel=1e-4), k


def test_readme_python_snippet_runs(tmp_path, monkeypatch):
    """The README's Python section, run as written (on a short clip made as the README says)."""
    import re

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = text[text.index("## Python"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    assert main(["synth", "--format", "video", "--out", "clip/", "--frames", "5", "--no-progress"]) == 0
    image = np.zeros((256, 320, 3), np.uint8) + np.arange(320, dtype=np.uint8)[None, :, None]
    scope = {"image": image}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["depth"].shape == (256, 320)
    assert scope["summary"].units.name == "relative" and (tmp_path / "outputs" / "clip" / "mesh.ply").is_file()


def test_bad_video_and_intrinsics_inputs_exit_2_and_write_nothing(scene, tmp_path, capsys):
    data = scene["video"].read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 3])
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "alone").mkdir()
    (tmp_path / "alone" / "clip.mp4").write_bytes(data)  # no intrinsics file next to it
    (tmp_path / "nokeys.json").write_text('{"fx": 200, "fy": 200}')
    (tmp_path / "negative.txt").write_text("-200 0 160\n0 200 128\n0 0 1\n")
    (tmp_path / "wide.json").write_text('{"fx": 200, "fy": 200, "cx": 320, "cy": 120, "width": 640, "height": 240}')
    video, K = str(scene["video"]), str(scene["K"])
    cases = [
        ([str(tmp_path / "cut.mp4"), "--intrinsics", K], "cut.mp4"),
        ([str(tmp_path / "empty.mp4"), "--intrinsics", K], "empty.mp4"),
        ([video, "--intrinsics", str(tmp_path / "nokeys.json")], "nokeys.json"),
        ([video, "--intrinsics", str(tmp_path / "negative.txt")], "negative.txt"),
        ([video, "--intrinsics", str(tmp_path / "wide.json")], "wide.json"),
        ([video, "--intrinsics", "100,100,0"], "100,100,0"),
        ([str(tmp_path / "alone" / "clip.mp4")], "--intrinsics"),  # no intrinsics anywhere: say how to give them
    ]
    out = tmp_path / "out"
    for extra, named in cases:
        code = main(["run", "--no-progress", "--out", str(out), "--sequence", *extra])
        err = capsys.readouterr().err.strip()
        assert code == 2, (extra, err)
        assert named in err and "Traceback" not in err and len(err.splitlines()) == 1, (extra, err)
        assert not out.exists() or not any(out.iterdir()), extra


def test_undistortion_is_stated_in_the_summary(scene, tmp_path):
    """A calibration with distortion: frames are undistorted and summary.json says so."""
    K = np.loadtxt(scene["K"])
    spec = json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "dist": [-0.1, 0.01, 0, 0],
                       "width": 320, "height": 256})
    (tmp_path / "calib.json").write_text(spec)
    s = _run(["--sequence", str(scene["video"]), "--intrinsics", str(tmp_path / "calib.json"),
              "--out", str(tmp_path / "o"), "--frames", "4", "--no-recording"])
    assert s["input"]["undistorted"] is True and s["input"]["distortion"][:2] == [-0.1, 0.01]
    assert s["input"]["intrinsics_source"] == "calib.json"
    s = _run(["--sequence", str(scene["video"]), "--intrinsics", str(tmp_path / "calib.json"),
              "--out", str(tmp_path / "p"), "--frames", "4", "--no-recording", "--no-undistort"])
    assert s["input"]["undistorted"] is False


def test_eval_reads_a_relative_runs_depth_pngs_in_its_units(scene, video_run, tmp_path):
    """Without depth.npz, eval-depth reads depth/*.png in the step the run's summary states
    (1e-4 relative units here, not 0.01 mm): unscaled metrics match those of depth.npz."""
    import shutil

    pngs_only = tmp_path / "run"
    shutil.copytree(video_run / "depth", pngs_only / "depth")
    shutil.copy(video_run / "summary.json", pngs_only / "summary.json")
    got = {}
    for name, pred in (("npz", video_run), ("png", pngs_only)):
        out = tmp_path / f"{name}.json"
        assert main(["eval-depth", "--pred", str(pred), "--gt", str(scene["gt"]), "--no-median-scaling",
                     "--json", str(out)]) == 0
        got[name] = json.loads(out.read_text())
    for k in ("abs_rel", "rmse"):
        assert got["png"][k]["mean"] == pytest.approx(got["npz"][k]["mean"], rel=1e-3), k
