"""One clock for a sequence's frames (``recon.trajectory.sequence_timestamps``): a 25 fps video's
trajectory from ``recon run`` and its GT tree's TUM export from ``recon export-gt`` carry the same
timestamps, so every pose associates; ``eval-pose`` refuses a silent subset and a snippet longer
than the trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from recon.cli import main
from recon.synth.writer import VIDEO_FPS
from recon.trajectory import read_trajectory, write_tum


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    root = tmp_path_factory.mktemp("clock")
    assert main(["synth", "--format", "video", "--out", str(root / "v"), "--gt-dir", str(root / "gt"), "--frames", "10",
                 "--size", "64x64", "--seed", "3", "--no-progress"]) == 0
    return root


def test_run_and_export_gt_share_the_clock(clip, capsys):
    out = clip / "run"
    assert main(["run", "--sequence", str(clip / "v" / "clip.mp4"), "--intrinsics", str(clip / "v" / "K.txt"),
                 "--no-progress", "--no-recording", "--out", str(out)]) == 0
    assert main(["export-gt", "--sequence", str(clip / "gt"), "--poses", "--out", str(clip / "gt.npz")]) == 0
    run_t = read_trajectory(out / "trajectory.txt").timestamps
    gt_t = read_trajectory(clip / "gt_trajectory.txt").timestamps
    np.testing.assert_allclose(run_t, np.arange(10) / VIDEO_FPS, atol=1e-9)  # the video's 25 fps, not 30
    np.testing.assert_allclose(gt_t, run_t, atol=1e-9)
    capsys.readouterr()
    assert main(["eval-pose", "--pred", str(out / "trajectory.txt"), "--gt", str(clip / "gt_trajectory.txt"),
                 "--json", str(clip / "p.json")]) == 0
    import json

    a = json.loads((clip / "p.json").read_text())["association"]
    assert a["n_matched"] == a["n_pred"] == a["n_gt"] == 10


def _tum(path, n, fps=25.0, start=0):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * 0.001 + 0.0005 * np.sin(np.arange(n))
    T[:, 2, 3] = 0.002 * np.arange(n) ** 1.5 * 1e-1
    write_tum(path, T, (np.arange(n) + start) / fps)
    return path


def test_a_clock_mismatch_is_refused_unless_asked(tmp_path, capsys):
    """Prediction timed at 30 fps, GT at 25 fps: a third of the predicted poses pair."""
    pred, gt = _tum(tmp_path / "p.txt", 30, fps=30.0), _tum(tmp_path / "g.txt", 30)
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt)]) == 2
    err = capsys.readouterr().err
    assert "p.txt (30 poses)" in err and "g.txt (30 poses)" in err and "--allow-subset" in err
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt), "--allow-subset"]) == 0


def test_a_prediction_of_some_gt_frames_is_accepted(tmp_path):
    pred, gt = _tum(tmp_path / "p.txt", 8, start=1), _tum(tmp_path / "g.txt", 10)
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt)]) == 0


def test_a_snippet_longer_than_the_trajectory_is_refused(tmp_path, capsys):
    pred, gt = _tum(tmp_path / "p.txt", 10), _tum(tmp_path / "g.txt", 10)
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt), "--snippet", "50"]) == 2
    assert "--snippet 50" in capsys.readouterr().err
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt), "--snippet", "10"]) == 0
