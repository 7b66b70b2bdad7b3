"""Error messages that name the real problem and the file (issue #30): each case is a mistake a
new user makes, answered with exit status 2 and one stderr line naming the culprit, and notices
that come after the error, never before it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from recon.cli import COMMANDS, build_parser, main
from recon.synth import SynthConfig, generate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
W, H, N = 64, 48, 3


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("msg")
    seq = generate(SynthConfig(frames=N, width=W, height=H, seed=8), root / "seq", progress=False)
    video = generate(SynthConfig(frames=N, width=W, height=H, seed=8), root / "vid", progress=False,
                     output_format="video")
    run = root / "outputs" / "clip"
    assert main(["run", "--sequence", str(seq), "--no-progress", "--no-recording", "--depth-source", "gt",
                 "--pose-source", "gt", "--out", str(run)]) == 0
    return {"seq": seq, "video": video / "clip.mp4", "run": run, "root": root}


def _error(capfd, args: list[str]) -> str:
    capfd.readouterr()
    assert main(args) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def test_a_run_folder_as_gt_says_it_holds_predictions(files, capfd):
    run = files["run"]
    line = _error(capfd, ["eval-depth", "--pred", str(run), "--gt", str(run)])
    assert f"--gt {run}: the output of recon run (estimates), not ground truth" in line
    assert "empty folder" not in line and ".npy" in line


def test_a_run_folder_as_a_sequence_is_not_called_empty(files, capfd):
    line = _error(capfd, ["info", "--sequence", str(files["run"])])
    assert f"{files['run']}: the output of recon run, not a sequence" in line and "empty" not in line


def test_a_folder_of_other_files_says_what_it_holds(tmp_path, capfd):
    (tmp_path / "notes.txt").write_text("x")
    line = _error(capfd, ["info", "--sequence", str(tmp_path)])
    assert f"{tmp_path}: no images, no video and no known layout (it holds notes.txt)" in line


def test_a_video_as_gt_says_a_video_holds_no_depth(files, capfd):
    line = _error(capfd, ["eval-depth", "--pred", str(files["run"]), "--gt", str(files["video"])])
    assert f"--gt {files['video']}: a video holds no depth ground truth" in line
    assert ".npy stack" in line and "key 'data'" in line and "sequence with GT depth" in line


@pytest.mark.parametrize("command", ["eval-depth", "eval-pointcloud"])
@pytest.mark.parametrize("value", [0.0, 500.0, np.nan])  # unknown everywhere, all beyond the 150 mm cap, NaN
def test_gt_without_a_valid_pixel_names_the_gt_file(files, tmp_path, capfd, command, value):
    gt = tmp_path / "gt.npy"
    np.save(gt, np.full((N, H, W), value, np.float32))
    line = _error(capfd, [command, "--pred", str(files["run"]), "--gt", str(gt), "--no-progress"])
    assert f"--gt {gt}: no valid GT pixel in any of its {N} paired frames" in line and "mm" in line


def test_a_prediction_that_never_evaluates_names_the_prediction(files, tmp_path, capfd):
    pred = tmp_path / "pred.npy"
    np.save(pred, np.zeros((N, H, W), np.float32))
    line = _error(capfd, ["eval-depth", "--pred", str(pred), "--gt", str(files["seq"]), "--no-progress"])
    assert f"--pred {pred}: none of its {N} frames could be evaluated" in line


def _ascii_ply(vertices: int, faces: int, vertex_rows: int, face_rows: int) -> str:
    head = ["ply", "format ascii 1.0", f"element vertex {vertices}", "property float x", "property float y",
            "property float z", f"element face {faces}", "property list uchar int vertex_indices", "end_header"]
    rows = [f"{i} {i % 2} {10 + i}" for i in range(vertex_rows)] + ["3 0 1 2"] * face_rows
    return "\n".join(head + rows) + "\n"


def _binary_ply(vertices: int, faces: int, keep: int) -> bytes:
    """A binary PLY of ``vertices`` float32 xyz rows and ``faces`` triangles, cut after ``keep`` bytes
    of its body (each vertex row 12 bytes, each face row 1 + 3 * 4 = 13 bytes)."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\nproperty float x\n"
            f"property float y\nproperty float z\nelement face {faces}\nproperty list uchar int vertex_indices\n"
            "end_header\n").encode()
    body = np.arange(vertices * 3, dtype="<f4").tobytes()
    tri = np.zeros(faces, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    tri["n"], tri["i"] = 3, [0, 1, 2]
    return head + (body + tri.tobytes())[:keep]


@pytest.mark.parametrize("content, declared, held", [
    (_ascii_ply(10, 2, 4, 0), "10 vertices", 4),
    (_ascii_ply(10, 5, 10, 3), "5 faces", 3),
    (_binary_ply(10, 4, 12 * 6 + 5), "10 vertices", 6),  # 6 whole vertex rows and a part of the 7th
    (_binary_ply(10, 4, 12 * 10 + 13 * 2 + 1), "4 faces", 2),
])
def test_a_truncated_ply_says_so(files, tmp_path, capfd, content, declared, held):
    cut = tmp_path / "cut.ply"
    cut.write_bytes(content.encode() if isinstance(content, str) else content)
    line = _error(capfd, ["eval-pointcloud", "--pred", str(files["run"] / "mesh.ply"), "--gt", str(cut)])
    assert f"{cut}: truncated PLY: its header declares {declared} but the file holds {held}" in line
    assert "crop" not in line


def test_a_complete_ply_is_not_called_truncated(tmp_path):
    from recon.pointcloud import check_ply_complete

    for name, content in (("a.ply", _ascii_ply(10, 5, 10, 5).encode()), ("b.ply", _binary_ply(10, 4, 10**6))):
        (tmp_path / name).write_bytes(content)
        check_ply_complete(tmp_path / name)  # raises on a cut file


def test_an_empty_mesh_file_and_a_folder_in_surface_mode(files, tmp_path, capfd):
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    assert f"{empty}: GT is an empty file (0 bytes)" in _error(
        capfd, ["eval-pointcloud", "--pred", str(files["run"] / "mesh.ply"), "--gt", str(empty)])
    line = _error(capfd, ["eval-pointcloud", "--pred", str(files["run"]), "--gt", str(files["seq"] / "gt_mesh.ply")])
    assert f"--pred {files['run']}: surface mode" in line and str(files["run"] / "mesh.ply") in line


def test_train_notices_come_after_its_error(tmp_path, tmp_path_factory, capfd):
    seq = tiny_train_sequence(tmp_path_factory, frames=4, seed=2)
    args = ["train", "--config", str(CONFIGS / "stage1.yaml"),
            *tiny_train_overrides(seq, "stages.0.max_steps=1", f"init.weights={tmp_path / 'nope.ckpt'}"),
            "--out", str(tmp_path / "run")]
    capfd.readouterr()
    assert main(args) == 2
    captured = capfd.readouterr()
    err = captured.err.strip().splitlines()
    assert err[0].startswith("recon train: error: ") and "nope.ckpt" in err[0]
    assert len(err) == 2 and err[1].startswith("NOTICE: ") and "training targets skipped" in err[1]
    assert "NOTICE" not in captured.out


def test_train_notices_go_to_stderr_after_the_result(tmp_path, tmp_path_factory, capfd):
    seq = tiny_train_sequence(tmp_path_factory, frames=4, seed=2)
    args = ["train", "--config", str(CONFIGS / "stage1.yaml"), *tiny_train_overrides(seq, "stages.0.max_steps=1"),
            "--out", str(tmp_path / "run")]
    capfd.readouterr()
    assert main(args) == 0
    captured = capfd.readouterr()
    assert json.loads(captured.out)["notices"] == [line for line in captured.err.splitlines() if line.startswith("NOTICE")]
    assert "training targets skipped" in captured.err and "NOTICE" not in captured.out.split('"notices"')[0]


def _bars() -> set[str]:
    """Commands that draw a progress bar (the rule of recon.progress: run, train, adapt, predict,
    synth over frames or steps; eval-depth, eval-pointcloud and export-gt over frames; info --check)."""
    return {"run", "train", "adapt", "predict", "synth", "eval-depth", "eval-pointcloud", "export-gt", "info"}


@pytest.mark.parametrize("command", sorted(_bars()))
def test_every_command_with_a_bar_takes_no_progress(command):
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    flags = {s for a in sub.choices[command]._actions for s in a.option_strings}
    assert command in COMMANDS and "--no-progress" in flags


def test_the_first_demo_run_honours_no_progress(tmp_path, monkeypatch):
    import pipelines.reconstruct as R

    calls = []
    monkeypatch.setattr(R, "generate", lambda cfg, folder, progress=True, overwrite=False: calls.append(progress))
    R.ensure_demo_sequence(str(tmp_path), verbose=True, progress=False)
    R.ensure_demo_sequence(str(tmp_path), verbose=True)
    assert calls == [False, True]


def test_recon_run_passes_no_progress_to_the_demo_sequence(tmp_path, monkeypatch):
    import pipelines.reconstruct as R

    seen = []

    def stop(data_root, verbose, progress=True):
        seen.append(progress)
        raise SystemExit(0)

    monkeypatch.setattr(R, "ensure_demo_sequence", stop)
    with pytest.raises(SystemExit):
        main(["run", "--no-progress", "--data-root", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["run", "--data-root", str(tmp_path)])
    assert seen == [False, True]


# ----------------------------------------------------------------------------- found by trying the commands
def test_a_run_folder_as_pose_gt_is_refused(files, capfd):
    run = files["run"]  # read before as its own GT: a perfect score of the run against itself
    line = _error(capfd, ["eval-pose", "--pred", str(run), "--gt", str(run)])
    assert f"--gt {run}: the output of recon run (estimates), not ground truth" in line and "TUM" in line
    line = _error(capfd, ["eval-depth", "--pred", str(run), "--gt", str(run / "depth.npz")])
    assert f"--gt {run / 'depth.npz'}: in the output of recon run (estimates), not ground truth" in line


def test_a_user_file_inside_a_run_folder_is_still_gt(files, tmp_path, capfd):
    from pipelines.evaluate import GT_FORMATS, refuse_non_gt

    mine = files["run"] / "my_gt.npz"  # not among the files the run wrote
    refuse_non_gt(mine, "depth", GT_FORMATS)


def test_a_video_as_pose_gt_says_a_video_holds_no_poses(files, capfd):
    line = _error(capfd, ["eval-pose", "--pred", str(files["run"]), "--gt", str(files["video"])])
    assert f"--gt {files['video']}: a video holds no pose ground truth" in line


def test_an_empty_array_file_is_called_empty(files, tmp_path, capfd):
    empty = tmp_path / "pred.npy"
    empty.write_bytes(b"")
    line = _error(capfd, ["eval-depth", "--pred", str(empty), "--gt", str(files["seq"])])
    assert f"{empty}: empty file (0 bytes)" in line


def test_a_mesh_as_depth_prediction_points_to_eval_pointcloud(files, capfd):
    line = _error(capfd, ["eval-depth", "--pred", str(files["run"] / "mesh.ply"), "--gt", str(files["seq"])])
    assert "unsupported prediction file" in line and "recon eval-pointcloud" in line


def test_export_gt_into_a_folder_names_a_file_to_use_before_reading(files, tmp_path, capfd):
    line = _error(capfd, ["export-gt", "--sequence", str(files["seq"]), "--out", str(tmp_path)])
    assert f"--out {tmp_path}: is a folder; pass a file path such as {tmp_path / 'gt_depths.npz'}" in line
    assert list(tmp_path.iterdir()) == []
