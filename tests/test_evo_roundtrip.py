"""The evo round trip (issue #30): recon's own files, fed to evo, give every pose associated and
the ATE ``recon eval-pose`` reports, in the unit it names. Skipped where evo is not installed
(``pip install evo``: a second implementation, for this check only)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recon.cli import main

EVO_APE = Path(sys.executable).with_name("evo_ape")
pytestmark = pytest.mark.skipif(not EVO_APE.is_file(), reason="evo_ape not installed next to this interpreter")

RUN = ["--no-progress", "--no-recording", "--tracking", "none"]


def _evo(tmp_path: Path, fmt: str, gt: Path, est: Path) -> tuple[float, int]:
    """(RMSE in metres, poses associated) as evo_ape prints them, with Sim(3) alignment."""
    env = {**os.environ, "HOME": str(tmp_path)}  # evo keeps its settings under ~/.evo
    out = subprocess.run([str(EVO_APE), fmt, str(gt), str(est), "-as", "-v"], capture_output=True, text=True,
                         env=env, timeout=180, cwd=tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    assert "(m)" in out.stdout  # evo's unit for the translation part
    rmse = float(next(ln.split()[1] for ln in out.stdout.splitlines() if ln.strip().startswith("rmse")))
    # "Found N of max. M possible matching timestamps between..."
    found = next(ln for ln in out.stdout.splitlines() if ln.startswith("Found ") and "matching timestamps" in ln)
    return rmse, int(found.split()[1])


def _evo_kitti(tmp_path: Path, gt: Path, est: Path) -> float:
    """RMSE in metres of ``evo_ape kitti`` (KITTI files pair poses by line: no timestamps)."""
    env = {**os.environ, "HOME": str(tmp_path)}
    out = subprocess.run([str(EVO_APE), "kitti", str(gt), str(est), "-as"], capture_output=True, text=True,
                         env=env, timeout=180, cwd=tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    return float(next(ln.split()[1] for ln in out.stdout.splitlines() if ln.strip().startswith("rmse")))


def _eval_pose(tmp_path: Path, pred: Path, gt: Path) -> dict:
    report = tmp_path / "eval.json"
    assert main(["eval-pose", "--pred", str(pred), "--gt", str(gt), "--json", str(report)]) == 0
    return json.loads(report.read_text())


def _to_kitti(tum: Path, kitti: Path) -> int:
    """A TUM file (timestamp t q_xyzw, metres) rewritten as KITTI (top 3x4, metres), by hand."""
    rows = np.loadtxt(tum, comments="#")
    out = []
    for r in rows:
        x, y, z, w = r[4:8] / np.linalg.norm(r[4:8])
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        out.append(np.hstack([R, r[1:4, None]]).ravel())
    np.savetxt(kitti, np.asarray(out), fmt="%.9f")
    return len(out)


def test_video_at_25_fps_round_trips_through_evo(tmp_path):
    clip, gt_tree = tmp_path / "clip", tmp_path / "gt"
    assert main(["synth", "--frames", "24", "--size", "96x64", "--seed", "8", "--format", "video",
                 "--out", str(clip), "--gt-dir", str(gt_tree), "--no-progress"]) == 0
    out = tmp_path / "run"
    assert main(["run", "--sequence", str(clip / "clip.mp4"), "--intrinsics", str(clip / "K.txt"),
                 "--out", str(out), *RUN]) == 0
    gt_txt = tmp_path / "gt.txt"
    assert main(["export-gt", "--sequence", str(gt_tree), "--out", str(gt_txt), "--no-progress"]) == 0
    est = out / "trajectory.txt"
    n = len(np.loadtxt(est, comments="#"))
    assert n == 24 and len(np.loadtxt(gt_txt, comments="#")) == 24
    rmse, pairs = _evo(tmp_path, "tum", gt_txt, est)
    assert pairs == n  # every pose associated: both files on the sequence's one clock
    recon = _eval_pose(tmp_path, est, gt_txt)
    assert recon["units"]["ate_sim3_m"] == "m" and rmse > 0
    assert recon["ate_sim3_m"] == pytest.approx(rmse, abs=1e-6)  # evo prints 6 decimals

    kitti_gt, kitti_est = tmp_path / "gt.kitti", tmp_path / "est.kitti"
    _to_kitti(gt_txt, kitti_gt)
    _to_kitti(est, kitti_est)
    rmse_k = _evo_kitti(tmp_path, kitti_gt, kitti_est)
    assert _eval_pose(tmp_path, kitti_est, kitti_gt)["ate_sim3_m"] == pytest.approx(rmse_k, abs=1e-6)
    assert rmse_k == pytest.approx(rmse, abs=2e-6)


def test_frame_folder_at_30_fps_round_trips_through_evo(tmp_path):
    """A folder of frames has no clock of its own: recon's default 30 fps, the same for the run
    and export-gt given the same --fps."""
    import shutil

    tree = tmp_path / "tree"
    assert main(["synth", "--frames", "20", "--size", "96x64", "--seed", "9", "--out", str(tree),
                 "--no-progress"]) == 0
    seq = json.loads((tree / "sequence.json").read_text())
    frames = tmp_path / "frames"
    frames.mkdir()
    images = sorted((tree / "image_02" / "data").glob("*.png")) if (tree / "image_02").is_dir() else []
    if not images:
        images = sorted(p for p in tree.rglob("*.png") if "depth" not in p.as_posix() and "mask" not in p.name)
    for i, p in enumerate(images[:20]):
        shutil.copy(p, frames / f"{i:04d}.png")
    K = np.asarray(seq["K"]) if "K" in seq else None
    if K is None:
        pytest.skip("synthetic tree without K in sequence.json")
    np.savetxt(tmp_path / "K.txt", K)
    out = tmp_path / "run"
    assert main(["run", "--sequence", str(frames), "--intrinsics", str(tmp_path / "K.txt"), "--out", str(out),
                 "--fps", "30", *RUN]) == 0
    gt_txt = tmp_path / "gt.txt"
    assert main(["export-gt", "--sequence", str(tree), "--out", str(gt_txt), "--fps", "30", "--no-progress"]) == 0
    est = out / "trajectory.txt"
    rmse, pairs = _evo(tmp_path, "tum", gt_txt, est)
    assert pairs == 20
    assert _eval_pose(tmp_path, est, gt_txt)["ate_sim3_m"] == pytest.approx(rmse, abs=1e-6)
