import json

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nets import NetConfig
from recon.cli import main
from recon.inference import Predictor, fold_batchnorm
from test_checkpoints import random_networks, reference_files, write_folder


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    nets = random_networks(NetConfig(width=0.25), seed=5)
    weights = write_folder(reference_files(nets), root / "weights")
    frames = root / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in (1, 2, 10):  # natural order: 1, 2, 10 (a plain sort would put 10 before 2)
        cv2.imwrite(str(frames / f"{i}.png"), rng.integers(0, 256, (48, 80, 3), dtype=np.uint8))
    return root, nets, weights, frames


def _centre_crop(img, size):
    """The centred box of ``size``'s aspect (a frame of another aspect is cropped, not squashed),
    resized to ``size`` as the loader resizes (area when shrinking both sides, else bilinear)."""
    h, w = img.shape[:2]
    cw, ch = min(w, round(h * size[0] / size[1])), min(h, round(w * size[1] / size[0]))
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    img = img[y0:y0 + ch, x0:x0 + cw]
    shrink = size[0] < img.shape[1] and size[1] < img.shape[0]
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _load_rgb(path, size):
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    return torch.from_numpy(_centre_crop(img, size)).permute(2, 0, 1)[None]


def test_predict_folder_writes_documented_files(setup):
    root, nets, weights, frames = setup
    out = root / "out"
    rc = main(["predict", "--weights", str(weights), "--input", str(frames), "--out", str(out), "--size", "96x64",
               "--precision", "fp32", "--batch-size", "2", "--png", "--no-progress"])
    assert rc == 0
    disp, depth, poses = (np.load(out / f) for f in ("disp.npy", "depth.npy", "poses.npy"))
    assert disp.shape == (3, 64, 96) and disp.dtype == np.float32 and ((disp > 0) & (disp < 1)).all()
    assert depth.shape == (3, 64, 96) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 1 / (1 / 150 + (1 / 0.1 - 1 / 150) * disp.astype(np.float64)), rtol=1e-5)
    assert depth.min() >= 0.1 and depth.max() <= 150
    assert poses.shape == (2, 4, 4)
    summary = json.loads((out / "predict.json").read_text())
    assert summary["frames"] == ["1.png", "2.png", "10.png"] and summary["precision"] == "fp32"
    assert sorted(p.name for p in (out / "png").iterdir()) == ["1.png", "10.png", "2.png"]
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [".recon-output"]  # no temp files left

    # independent check: frame 0 disparity and pose of pair (source = frame 1, target = frame 0)
    f = [_load_rgb(frames / n, (96, 64)) for n in summary["frames"]]
    with torch.no_grad():
        np.testing.assert_allclose(disp[0], nets.depth(f[0]).disp[0][0, 0].numpy(), atol=1e-5)
        p = nets.pose(f[2], f[1])  # pair 1: source = frame 2 ("10.png"), target = frame 1
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p.axis_angle[0].double().numpy()).as_matrix()
    T[:3, 3] = p.translation[0].double().numpy()
    np.testing.assert_allclose(poses[1], T, atol=1e-6)


def test_predict_single_image_has_no_poses(setup, tmp_path):
    _, _, weights, frames = setup
    rc = main(["predict", "--weights", str(weights), "--input", str(frames / "2.png"), "--out", str(tmp_path),
               "--size", "64x64", "--no-progress"])
    assert rc == 0
    assert np.load(tmp_path / "disp.npy").shape == (1, 64, 64)
    assert not (tmp_path / "poses.npy").exists()


def test_predict_bad_inputs(setup, tmp_path, capsys):
    _, _, weights, frames = setup
    base = ["predict", "--weights", str(weights), "--out", str(tmp_path / "o"), "--no-progress"]
    with pytest.raises(SystemExit) as exit_:  # a flag's value: refused by the parser, as recon run's --size
        main(base + ["--input", str(frames), "--size", "60x32"])
    assert exit_.value.code == 2 and "multiples of 32" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(base + ["--input", str(tmp_path / "empty")]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["predict", "--weights", str(tmp_path / "nope"), "--input", str(frames), "--out", str(tmp_path / "o")]) == 2
    assert "weights not found" in capsys.readouterr().err


def test_fast_path_matches_fp32():
    nets = random_networks(NetConfig(width=0.25, use_af=False, use_of=False), seed=2)
    x = torch.rand(3, 3, 64, 64)
    fp32 = Predictor(nets, "cpu", "fp32", batch_size=2)
    fast = Predictor(nets, "cpu", "bf16", batch_size=2)
    d32, db = fp32.depth(x), fast.depth(x)
    assert db.dtype == torch.float32 and db.shape == (3, 1, 64, 64)
    assert ((db - d32).abs() / d32).mean() < 0.01
    T32, Tb = fp32.relative_poses(x, x.flip(0)), fast.relative_poses(x, x.flip(0))
    assert T32.dtype == torch.float64 and T32.shape == (3, 4, 4)
    assert (T32 - Tb).abs().max() < 1e-3


def test_fold_batchnorm_is_exact():
    nets = random_networks(NetConfig(width=0.25, use_af=False, use_of=False), seed=4)
    import copy

    folded = fold_batchnorm(copy.deepcopy(nets.depth))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(folded(x).disp[0], nets.depth(x).disp[0], atol=1e-5, rtol=1e-4)


def test_appearance_outputs():
    nets = random_networks(NetConfig(width=0.25), seed=6)
    x, y = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    out = Predictor(nets, "cpu", "fp32").appearance(x, y)
    assert out.af.shape == (2, 3, 64, 64) and out.of.shape == (2, 2, 64, 64)
    assert out.visibility.shape == (2, 1, 64, 64) and set(out.visibility.unique().tolist()) <= {0.0, 1.0}
    assert out.refined.min() >= 0 and out.refined.max() <= 1
    # refined = clamp(target + C * V)
    torch.testing.assert_close(out.refined, (y + out.af * out.visibility).clamp(0, 1))


def test_predict_monodepth2_flag_normalises_inputs_and_scales_poses(setup, tmp_path):
    """--monodepth2: the encoders see (x - 0.45) / 0.225 (Monodepth2's own preprocessing) and
    the pose translation is 10x the AF-SfMLearner scaling (0.01 vs 0.001)."""
    root, nets, weights, frames = setup
    out = tmp_path / "m2"
    rc = main(["predict", "--weights", str(weights), "--input", str(frames), "--out", str(out), "--size", "96x64",
               "--precision", "fp32", "--monodepth2", "--no-progress"])
    assert rc == 0
    disp, poses = np.load(out / "disp.npy"), np.load(out / "poses.npy")
    f = [_load_rgb(frames / n, (96, 64)) for n in ("1.png", "2.png", "10.png")]
    norm = [(x - 0.45) / 0.225 for x in f]
    with torch.no_grad():
        np.testing.assert_allclose(disp[0], nets.depth(norm[0]).disp[0][0, 0].numpy(), atol=1e-5)
        p = nets.pose(norm[1], norm[0])  # pose decoder scale 0.001 in `nets`
    np.testing.assert_allclose(poses[0][:3, 3], 10 * p.translation[0].double().numpy(), rtol=1e-4, atol=1e-9)


# --------------------------------------------------------------------------- inputs, size rule, provenance
def _write_clip(path, n=5, size=(80, 48), fps=8.0):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    for i in range(n):
        vw.write(cv2.resize(np.roll(base, i, axis=1), size, interpolation=cv2.INTER_LINEAR))
    vw.release()
    return path


def test_predict_recon_checkpoint_runs_at_its_trained_size_with_provenance(setup, tmp_path, monkeypatch):
    """A recon checkpoint trained at 128x64 runs at 128x64 without --size (the one size rule of
    load_weights); predict.json carries the checkpoint's SHA-256 and no absolute paths."""
    import hashlib

    from recon.checkpoints import save_checkpoint

    _, nets, _, frames = setup
    ckpt = save_checkpoint(tmp_path / "model.ckpt", nets, {"data": {"width": 128, "height": 64}})
    monkeypatch.chdir(tmp_path)
    rc = main(["predict", "--weights", str(ckpt), "--input", str(frames), "--out", "pred", "--precision", "fp32",
               "--no-progress"])
    assert rc == 0
    assert np.load(tmp_path / "pred" / "disp.npy").shape == (3, 64, 128)
    summary = json.loads((tmp_path / "pred" / "predict.json").read_text())
    assert summary["settings"]["size"] == [128, 64] and "training config" in summary["size_source"]
    prov = summary["provenance"]
    assert prov["weights_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest() and prov["recon_version"]
    assert prov["weights"] == "model.ckpt" and summary["settings"]["out"] == "pred"
    text = (tmp_path / "pred" / "predict.json").read_text()
    assert str(tmp_path) not in text and "/tmp/" not in text  # frames live under tmp_path too
    assert summary["outputs"]["disp"] == "disp.npy"
    # --size wins over the trained size
    assert main(["predict", "--weights", str(ckpt), "--input", str(frames), "--out", "pred2", "--size", "64x64",
                 "--no-progress"]) == 0
    assert np.load(tmp_path / "pred2" / "disp.npy").shape == (3, 64, 64)


def test_predict_on_video_writes_timestamps(setup, tmp_path):
    _, nets, weights, _ = setup
    clip = _write_clip(tmp_path / "clip.mp4")
    out = tmp_path / "out"
    rc = main(["predict", "--weights", str(weights), "--sequence", str(clip), "--out", str(out), "--size", "64x64",
               "--precision", "fp32", "--batch-size", "2", "--no-progress"])
    assert rc == 0  # no intrinsics needed for predict
    disp, poses, ts = (np.load(out / f) for f in ("disp.npy", "poses.npy", "timestamps.npy"))
    assert disp.shape == (5, 64, 64) and poses.shape == (4, 4, 4)
    np.testing.assert_allclose(ts, np.arange(5) / 8.0)
    summary = json.loads((out / "predict.json").read_text())
    assert summary["fps"] == 8.0 and summary["input"]["layout"] == "video" and summary["frames"][0] == "000000"
    # independent check of frame 3: decode it with OpenCV, resize as the loader does, run DepthNet
    cap = cv2.VideoCapture(str(clip))
    for _ in range(4):
        ok, bgr = cap.read()
    rgb = _centre_crop(np.ascontiguousarray(bgr[..., ::-1]).astype(np.float32) / 255, (64, 64))
    with torch.no_grad():
        ref = nets.depth(torch.from_numpy(rgb).permute(2, 0, 1)[None]).disp[0][0, 0].numpy()
    np.testing.assert_allclose(disp[3], ref, atol=1e-5)


def test_predict_on_sequence_specs_and_undistorts(setup, tmp_path):
    """scared/... specs and the download layout work; with distortion coefficients (here from
    --intrinsics) the network sees undistorted frames."""
    from data_fixtures import write_download, write_scared

    from recon.data import open_sequence

    _, nets, weights, _ = setup
    write_scared(tmp_path / "root" / "scared" / "dataset1" / "keyframe1")
    write_download(tmp_path / "root" / "scared" / "dataset_2" / "keyframe_1", n=3)
    base = ["predict", "--weights", str(weights), "--data-root", str(tmp_path / "root"), "--size", "64x64",
            "--precision", "fp32", "--no-progress"]
    assert main(base + ["--input", "scared/d1k1", "--out", str(tmp_path / "a")]) == 0
    assert np.load(tmp_path / "a" / "disp.npy").shape == (4, 64, 64)
    assert main(base + ["--input", "scared/d2k1", "--out", str(tmp_path / "b")]) == 0
    assert np.load(tmp_path / "b" / "poses.npy").shape == (2, 4, 4)
    # inline intrinsics with strong pincushion distortion for the 32x24 frames (the fixture's frames are
    # uniform: only the corners, which get no source pixels, change)
    spec = "30,30,16,12,0.4,0.1,0,0"
    assert main(base + ["--input", "scared/d1k1", "--intrinsics", spec, "--mask", "none",
                        "--out", str(tmp_path / "c")]) == 0
    summary = json.loads((tmp_path / "c" / "predict.json").read_text())
    assert summary["input"]["undistorted"] and summary["input"]["distortion"] == [0.4, 0.1, 0, 0]
    seq = open_sequence("scared/d1k1", tmp_path / "root", intrinsics=spec)
    x = torch.from_numpy(_centre_crop(seq.frame(2).image, (64, 64))).permute(2, 0, 1)[None]
    with torch.no_grad():
        ref = nets.depth(x).disp[0][0, 0].numpy()
    np.testing.assert_allclose(np.load(tmp_path / "c" / "disp.npy")[2], ref, atol=1e-5)
    assert np.abs(np.load(tmp_path / "a" / "disp.npy")[2] - ref).max() > 1e-3  # raw frames give another answer


def test_predict_error_leaves_nothing_and_rerun_removes_stale_files(setup, tmp_path, capsys):
    _, _, weights, frames = setup
    out = tmp_path / "out"
    base = ["predict", "--weights", str(weights), "--out", str(out), "--size", "64x64", "--no-progress"]
    assert main(base + ["--input", str(frames), "--png"]) == 0
    assert (out / "poses.npy").is_file() and (out / "png").is_dir()
    assert main(base + ["--input", str(frames / "2.png")]) == 0  # one image: no poses, no PNGs asked
    assert sorted(p.name for p in out.iterdir()) == [".recon-output", "depth.npy", "disp.npy", "mask.png", "predict.json"]
    import os
    umask = os.umask(0)
    os.umask(umask)
    assert all((p.stat().st_mode & 0o777) == 0o666 & ~umask for p in out.iterdir())  # not mkstemp's 0600
    # a frame that cannot be decoded half-way: exit 2, the previous results untouched, no stage left
    bad = tmp_path / "bad"
    bad.mkdir()
    for i in range(3):
        cv2.imwrite(str(bad / f"{i}.png"), np.full((48, 80, 3), 50 * i, np.uint8))
    (bad / "2.png").write_bytes(b"not a png")
    before = (out / "predict.json").read_text()
    assert main(base + ["--input", str(bad)]) == 2
    assert "2.png" in capsys.readouterr().err
    assert (out / "predict.json").read_text() == before
    assert sorted(p.name for p in out.iterdir()) == [".recon-output", "depth.npy", "disp.npy", "mask.png", "predict.json"]
