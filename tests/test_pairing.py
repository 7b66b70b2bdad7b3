"""Frames paired by frame number (datasets, export-gt, predict, recon run), the training
intrinsics option, `recon export-gt --split`, and the report of skipped split lines.

Expected values are computed here from the fixture's own definitions (``data_fixtures``: frame
colours, XYZ TIFFs, ``camera_pose``) and from the reference's formulas written out, never from
the code under test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from data_fixtures import H, W, camera_pose, expected_depth, frame_bgr, write_download, write_hamlyn, write_scared
from recon.cli import main
from recon.data import open_sequence
from recon.training.dataset import MISSING_FRAME, SEQUENCE_END, SnippetDataset, use_training_intrinsics
from recon.errors import ReconError

NET = (64, 48)
GAPPED = [1, 2, 3, 5, 6]  # frame numbers present: PNG 4 is missing


def rgb_of(frame_number: int) -> np.ndarray:
    """Mean RGB of the fixture's PNG ``frame_number`` (written from frame_bgr(number - 1))."""
    return frame_bgr(frame_number - 1)[0, 0, ::-1] / 255.0


def gapped_keyframe(kf: Path) -> Path:
    write_scared(kf, n=6)
    (kf / "image_02" / "data" / "0000000004.png").unlink()  # its GT files stay, as in a partial copy
    return kf


def scared_motion(a: int, b: int, pose=camera_pose) -> np.ndarray:
    """GT motion frame a -> frame b (numbers): camera-pose maps keyframe points into camera i
    (file index i = number - 1), so camera a -> keyframe -> camera b."""
    return pose(b - 1) @ np.linalg.inv(pose(a - 1))


def one_error_line(capsys, argv) -> str:
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert "Traceback" not in err and err.count("\n") == 1, err
    return err


# --------------------------------------------------------------------------- sequences number their frames
def test_sequences_number_frames_by_name(tmp_path):
    seq = open_sequence(str(gapped_keyframe(tmp_path / "kf")))
    assert seq.frame_ids == GAPPED and len(seq) == 5
    assert seq.gaps() == [(3, 5)] and seq.one_frame_pairs() == [0, 1, 3]
    assert seq.neighbour(2, 1) is None and seq.neighbour(3, -1) is None and seq.neighbour(3, 1) == 4
    assert list(seq.frame_steps()) == [0, 1, 2, 4, 5]
    assert seq.summary()["missing_frames"] == 1 and seq.summary()["frame_numbers"] == [1, 6]
    # GT of position 3 is frame number 5's (scene_points000004), not the missing frame's
    np.testing.assert_allclose(seq.frame(3).depth, expected_depth(4), atol=1e-5)

    ham = write_hamlyn(tmp_path / "rectified01", n=4)
    (ham / "color" / "0000000001.jpg").unlink()
    assert open_sequence(str(ham)).gaps() == [(0, 2)]


# --------------------------------------------------------------------------- training snippets
def test_snippets_pair_by_frame_number_and_report_skips(tmp_path):
    seq = open_sequence(str(gapped_keyframe(tmp_path / "kf")))
    ds = SnippetDataset.from_sequences([seq], size=NET)
    # frame 2 is the only target with both neighbours; 3 and 5 border the missing frame 4
    # (pairing by position would have given frame 3 the sources [2, 5]), 1 and 6 the ends
    assert len(ds) == 1 and ds.skipped == 4
    s = ds[0]
    for o, number in ((0, 2), (-1, 1), (1, 3)):
        np.testing.assert_allclose(s.images[o].mean(dim=(1, 2)).numpy(), rgb_of(number), atol=1e-6)
    assert {(t.frame_id, t.missing, t.reason) for t in ds.skipped_targets} == {
        (1, (0,), SEQUENCE_END), (3, (4,), MISSING_FRAME), (5, (4,), MISSING_FRAME), (6, (7,), SEQUENCE_END)}
    r = ds.report()
    assert (r["targets"], r["snippets"], r["skipped"]) == (5, 1, 4)
    assert r["skipped_by_reason"] == {MISSING_FRAME: 2, SEQUENCE_END: 2}
    assert "4 of 5 training targets skipped" in ds.skip_notice() and "2 next to a missing frame" in ds.skip_notice()


def test_split_lines_pair_by_number_and_name_their_line(tmp_path):
    gapped_keyframe(tmp_path / "scared" / "dataset1" / "keyframe1")
    split = tmp_path / "train.txt"
    split.write_text("dataset1/keyframe1 3 l\ndataset1/keyframe1 2 l\n")
    ds = SnippetDataset.from_split(split, scared_root=tmp_path / "scared", size=NET)
    assert len(ds) == 1
    (skip,) = ds.skipped_targets
    assert skip.frame_id == 3 and skip.reason == MISSING_FRAME and skip.line.endswith("train.txt:1")
    for o, number in ((-1, 1), (1, 3)):
        np.testing.assert_allclose(ds[0].images[o].mean(dim=(1, 2)).numpy(), rgb_of(number), atol=1e-6)

    split.write_text("dataset1/keyframe1 2 l\ndataset1/keyframe1 4 l\n")
    with pytest.raises(ReconError, match=r"train.txt:2: .*0000000004.png: frame 4 of dataset1/keyframe1"):
        SnippetDataset.from_split(split, scared_root=tmp_path / "scared", size=NET)


# --------------------------------------------------------------------------- the intrinsics option
def test_training_intrinsics_normalised_is_the_reference_formula(tmp_path):
    calib = np.array([[1100.0, 0, 600], [0, 1050, 530], [0, 0, 1]])  # for SCARED's 1280x1024 views
    kf = write_scared(tmp_path / "kf", n=3, calib_K=calib)
    w, h = 320, 256
    own = SnippetDataset.from_sequences([use_training_intrinsics(open_sequence(str(kf)), "calibration")], size=(w, h))
    np.testing.assert_allclose(own[0].K[0].numpy(), calib * [[w / 1280], [h / 1024], [1]], atol=1e-3)

    seq = use_training_intrinsics(open_sequence(str(kf)), "normalised")
    assert not seq.undistorting and seq.intrinsics_source.startswith("normalised")
    K = SnippetDataset.from_sequences([seq], size=(w, h))[0].K.numpy()
    for s in range(4):
        # the reference: K = [[0.82, 0, 0.5, 0], [0, 1.02, 0.5, 0], ...]; K[0, :] *= width // 2**s;
        # K[1, :] *= height // 2**s
        ws, hs = w // 2 ** s, h // 2 ** s
        np.testing.assert_allclose(K[s], [[0.82 * ws, 0, 0.5 * ws], [0, 1.02 * hs, 0.5 * hs], [0, 0, 1]], atol=1e-4)

    # a keyframe without any calibration trains with `calibration` only by mistake: refused
    dl = write_download(tmp_path / "dl" / "keyframe_1", n=3)
    with pytest.raises(ReconError, match="data.intrinsics=normalised"):
        use_training_intrinsics(open_sequence(str(dl)), "calibration")


def test_paper_presets_train_with_normalised_intrinsics():
    from pipelines.train_config import load_train_config

    configs = Path(__file__).resolve().parents[1] / "configs"
    for path in sorted(configs.glob("*.yaml")):
        want = "calibration" if path.name.startswith("demo") else "normalised"  # demo: synthetic, exact K
        assert load_train_config(path).data.intrinsics == want, path.name
    with pytest.raises(ReconError, match="intrinsics"):
        load_train_config(configs / "baseline.yaml", ["data.intrinsics=auto"])


def test_train_reports_skipped_lines_once_and_saves_the_choice(tmp_path, capsys):
    import torch

    from pipelines import train as T
    from pipelines.train_config import load_train_config

    torch.set_num_threads(1)
    gapped_keyframe(tmp_path / "scared" / "dataset1" / "keyframe1")
    split = tmp_path / "train.txt"
    split.write_text("".join(f"dataset1/keyframe1 {f} l\n" for f in GAPPED))
    cfg = load_train_config(Path(__file__).resolve().parents[1] / "configs" / "baseline.yaml", [
        f"data.train=[{split}]", f"data.data_root={tmp_path}", "data.width=64", "data.height=64",
        "data.batch_size=1", "data.num_workers=0", "data.augment=false", "nets.width=0.25", "init.imagenet=none",
        "device.device=cpu", "device.precision=fp32", "device.channels_last=false", "log.progress=false",
        "stages.0.max_steps=1", "checkpoint.per_epoch=false"])
    run = tmp_path / "run"
    result = T.train(cfg, run)
    said = [n for n in result.notices if "training targets skipped" in n]  # the CLI prints them after the result
    assert len(said) == 1 and "4 of 5 training targets skipped" in said[0]
    report = json.loads((run / "data.json").read_text())
    assert report == result.data
    assert report["skipped"] == 4 and report["skipped_by_reason"] == {MISSING_FRAME: 2, SEQUENCE_END: 2}
    assert report["intrinsics"] == "normalised" and any("train.txt:3" in e for e in report["skipped_examples"])
    assert "intrinsics: normalised" in (run / "config.yaml").read_text()
    assert str(tmp_path) not in (run / "data.json").read_text()  # no absolute machine paths


# --------------------------------------------------------------------------- export-gt
def test_export_gt_skips_the_motion_across_a_missing_frame(tmp_path, capsys):
    kf = gapped_keyframe(tmp_path / "kf")
    out = tmp_path / "gt.npz"
    assert main(["export-gt", "--sequence", str(kf), "--out", str(out), "--poses", "--fps", "10"]) == 0
    printed = capsys.readouterr()
    assert "NOTICE: 1 of 4 GT motions skipped" in printed.err and "NOTICE" not in printed.out
    printed = printed.err and "3 -> 5" in printed
    depth = np.load(out)["data"]
    np.testing.assert_allclose(depth, np.stack([expected_depth(f - 1) for f in GAPPED]), atol=1e-5)
    with np.load(tmp_path / "gt_poses.npz") as z:
        assert z["frames"].tolist() == [[1, 2], [2, 3], [5, 6]]
        np.testing.assert_allclose(z["data"], np.stack([scared_motion(a, b) for a, b in z["frames"]]), atol=1e-9)
    stamps = [float(line.split()[0]) for line in (tmp_path / "gt_trajectory.txt").read_text().splitlines()
              if not line.startswith("#")]
    np.testing.assert_allclose(stamps, [0.0, 0.1, 0.2, 0.4, 0.5])  # frame number f at (f - 1) / fps


def test_export_gt_split_equals_the_per_line_gt(tmp_path, capsys):
    root = tmp_path / "scared"
    write_scared(root / "dataset1" / "keyframe1", n=4)
    kf2 = write_scared(root / "dataset2" / "keyframe3", n=3)
    gt2 = kf2 / "image_02" / "data"
    for i in range(3):  # a second keyframe with its own depth and poses
        xyz = tifffile.imread(gt2 / "groundtruth" / f"scene_points{i:06d}.tiff")
        xyz[..., 2] += 100
        tifffile.imwrite(gt2 / "groundtruth" / f"scene_points{i:06d}.tiff", xyz, photometric="rgb")
        (gt2 / "frame_data" / f"frame_data{i:06d}.json").write_text(json.dumps({"camera-pose": camera_pose(3 * i).tolist()}))
    lines = [("dataset2/keyframe3", 2), ("dataset1/keyframe1", 3), ("dataset1/keyframe1", 4), ("dataset2/keyframe3", 1)]
    split = tmp_path / "test_files.txt"
    split.write_text("".join(f"{folder} {f} l\n" for folder, f in lines))
    out = tmp_path / "gt_depths.npz"
    argv = ["export-gt", "--split", str(split), "--out", str(out), "--poses", "--data-root", str(tmp_path)]
    assert main(argv) == 0
    printed = "".join(capsys.readouterr())  # the summary on stdout, the NOTICE on stderr
    assert "4 split lines" in printed and "2 of 3 GT motions skipped" in printed

    def line_depth(folder: str, f: int) -> np.ndarray:  # the reference's read: Z of the TIFF, left rows
        xyz = tifffile.imread(root / folder / "image_02" / "data" / "groundtruth" / f"scene_points{f - 1:06d}.tiff")
        return xyz[:H, :, 2]

    depth = np.load(out)["data"]
    assert depth.shape == (4, H, W) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, np.stack([line_depth(*e) for e in lines]), atol=1e-5)
    with np.load(tmp_path / "gt_depths_poses.npz") as z:  # only lines 2 -> 3 are consecutive frames of one keyframe
        assert z["lines"].tolist() == [[2, 3]] and z["frames"].tolist() == [[3, 4]]
        np.testing.assert_allclose(z["data"], scared_motion(3, 4)[None], atol=1e-9)
    assert not (tmp_path / "gt_depths_trajectory.txt").exists()


def test_bad_split_line_names_its_line_and_file(tmp_path, capsys):
    write_scared(tmp_path / "scared" / "dataset1" / "keyframe1", n=3)
    split = tmp_path / "test_files.txt"
    base = ["export-gt", "--split", str(split), "--out", str(tmp_path / "gt.npz"), "--data-root", str(tmp_path)]
    split.write_text("dataset1/keyframe1 1 l\ndataset7/keyframe1 1 l\n")
    err = one_error_line(capsys, base)
    assert "test_files.txt:2:" in err and "dataset7/keyframe1" in err
    split.write_text("dataset1/keyframe1 1 l\n\ndataset1/keyframe1 40 l\n")
    err = one_error_line(capsys, base)
    assert "test_files.txt:3:" in err and "0000000040.png" in err and "frame 40 of dataset1/keyframe1" in err
    assert not (tmp_path / "gt.npz").exists()


# --------------------------------------------------------------------------- predict and recon run
def test_predict_leaves_out_the_motion_across_a_missing_frame(tmp_path, capsys):
    kf = gapped_keyframe(tmp_path / "kf")
    out = tmp_path / "pred"
    assert main(["predict", "--weights", "recon/assets/demo.ckpt", "--input", str(kf), "--out", str(out),
                 "--size", "64x64", "--device", "cpu", "--no-progress"]) == 0
    assert "NOTICE: 1 of 4 motions skipped" in capsys.readouterr().err
    assert np.load(out / "poses.npy").shape == (3, 4, 4)
    assert np.load(out / "pose_frames.npy").tolist() == [[1, 2], [2, 3], [5, 6]]
    assert json.loads((out / "predict.json").read_text())["skipped_motions"] == [{"from": 3, "to": 5}]


def test_run_plan_reports_gaps_and_times_frames_by_number(tmp_path):
    from pipelines.run_config import RunConfig, TrackingConfig
    from pipelines.run_plan import make_plan
    from pipelines.run_stream import estimate_frames

    kf = gapped_keyframe(tmp_path / "kf")
    # the stream's own PoseNet chain (the default photo tracking asks PoseNet on demand instead)
    plan = make_plan(RunConfig(sequence=str(kf), device="cpu", precision="fp32", fps=10.0, size=(64, 64),
                               progress=False, verbose=False, tracking=TrackingConfig(method="none")))
    assert any("1 gap(s) in the frame numbers" in n and "frame 3 is followed by 5" in n for n in plan.notices)
    np.testing.assert_allclose(plan.timestamps, [0.0, 0.1, 0.2, 0.4, 0.5])
    frames = list(estimate_frames(plan))
    assert len(frames) == 5 and all(np.isfinite(f.T_world_cam).all() for f in frames)  # still one trajectory

    oracle = make_plan(RunConfig(sequence=str(kf), depth_source="gt", pose_source="gt", verbose=False))
    assert not any("gap" in n for n in oracle.notices)  # GT poses do not chain motions
