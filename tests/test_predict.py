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


def _load_rgb(path, size):
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if size[0] < img.shape[1] else cv2.INTER_LINEAR)
    return torch.from_numpy(img).permute(2, 0, 1)[None]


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
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left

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
    assert main(base + ["--input", str(frames), "--size", "60x32"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(base + ["--input", str(tmp_path / "empty")]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["predict", "--weights", str(tmp_path / "nope"), "--input", str(frames), "--out", str(tmp_path)]) == 2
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
