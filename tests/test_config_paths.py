"""Paths in a run's ``config.yaml`` and ``summary.json`` resolve from any folder (issue #30):
relative to the file's folder, ``demo`` for the shipped weights; ``recon run --config`` re-runs
a run from anywhere."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from recon.cli import main
from recon.checkpoints import DEMO_WEIGHTS


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    """A tiny synthetic sequence folder (frames + K, GT too) in a folder of its own."""
    from recon.synth import SynthConfig, generate

    folder = tmp_path_factory.mktemp("clips") / "tiny"
    generate(SynthConfig(frames=6, width=96, height=64, seed=5), folder, progress=False)
    return folder


@pytest.fixture()
def elsewhere(tmp_path, monkeypatch) -> Path:
    """Run from a folder that holds neither the input nor the output."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return cwd


OFF = ["--depth-source", "gt", "--pose-source", "gt", "--no-progress", "--no-recording", "--no-eval"]


def test_config_yaml_reruns_from_any_folder(clip, tmp_path, elsewhere, monkeypatch):
    out = tmp_path / "runs" / "first"
    assert main(["run", "--sequence", str(clip), "--out", str(out), *OFF]) == 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["out"] == "."
    assert not Path(cfg["sequence"]).is_absolute()
    assert (out / cfg["sequence"]).resolve() == clip.resolve()  # relative to the file's folder
    assert (out / "config.yaml").read_text().startswith("# ") and "relative to the folder" in \
        (out / "config.yaml").read_text().splitlines()[0]
    summary = json.loads((out / "summary.json").read_text())
    assert (out / summary["sequence"]).resolve() == clip.resolve()
    assert summary["settings"]["sequence"] == cfg["sequence"]

    first = (out / "trajectory.txt").read_text()
    (out / "trajectory.txt").unlink()
    other = tmp_path / "another"
    other.mkdir()
    monkeypatch.chdir(other)  # neither the clip's nor the run's folder, and not where it was started
    assert main(["run", "--config", str(out / "config.yaml")]) == 0
    assert (out / "trajectory.txt").read_text() == first  # the same input, into the same folder
    assert not any(other.iterdir())


def test_weights_are_recorded_so_that_weights_finds_them(clip, tmp_path, elsewhere, monkeypatch):
    import shutil

    mine = tmp_path / "models" / "mine.ckpt"
    mine.parent.mkdir()
    shutil.copy(DEMO_WEIGHTS, mine)
    out = tmp_path / "runs" / "mine"
    args = ["run", "--sequence", str(clip), "--out", str(out), "--no-progress", "--no-recording", "--frames", "3"]
    assert main([*args, "--weights", str(mine)]) == 0
    recorded = json.loads((out / "summary.json").read_text())
    assert (out / recorded["provenance"]["weights"]).resolve() == mine.resolve()
    assert (out / recorded["settings"]["weights"]).resolve() == mine.resolve()

    out2 = tmp_path / "runs" / "demo"
    assert main([*args[:4], str(out2), *args[5:]]) == 0  # default weights: the demo model
    assert json.loads((out2 / "summary.json").read_text())["provenance"]["weights"] == "demo"
    out3 = tmp_path / "runs" / "demo-named"
    assert main([*args[:4], str(out3), *args[5:], "--weights", "demo"]) == 0
    assert json.loads((out3 / "summary.json").read_text())["provenance"]["weights_sha256"] == \
        json.loads((out2 / "summary.json").read_text())["provenance"]["weights_sha256"]


def test_data_root_names_stay_names(tmp_path):
    from pipelines.run_config import RunConfig, resolve_config_paths

    cfg = resolve_config_paths(RunConfig(sequence="synthetic/demo", intrinsics="100,100,48,32", weights="demo",
                                         out="x"), tmp_path)
    assert (cfg.sequence, cfg.intrinsics, cfg.weights) == ("synthetic/demo", "100,100,48,32", "demo")
    assert Path(cfg.out) == tmp_path / "x"
    os.makedirs(tmp_path / "clip")
    assert Path(resolve_config_paths(RunConfig(sequence="clip"), tmp_path).sequence) == tmp_path / "clip"
    (tmp_path / "right").mkdir()
    (tmp_path / "calib.yaml").write_text("K1: []\n")
    from pipelines.view_options import StereoInputConfig

    st = resolve_config_paths(RunConfig(stereo=StereoInputConfig(right="right", calibration="calib.yaml,absent.yaml")),
                              tmp_path).stereo
    assert Path(st.right) == tmp_path / "right"
    assert st.calibration.split(",") == [os.path.normpath(tmp_path / "calib.yaml"), "absent.yaml"]
