"""One overwrite policy for every command that writes a folder (``recon.lock.claim_output``):
an earlier output of the same command is replaced; a folder holding anything else (files recon
did not write, another command's output) is refused with exit status 2 and one line naming the
folder and --overwrite, and left untouched; --overwrite replaces it and says so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from recon.checkpoints import DEMO_WEIGHTS
from recon.cli import main
from recon.errors import ReconError
from recon.lock import MARKER, OVERWRITE_HELP, claim_output
from recon.synth import SynthConfig, generate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    return generate(SynthConfig(frames=3, width=64, height=64, seed=4), tmp_path_factory.mktemp("ow") / "s",
                    progress=False)


@pytest.fixture(scope="module")
def train_seq(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=4, seed=9)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _foreign(tmp_path: Path) -> Path:
    folder = tmp_path / "mine"
    (folder / "notes").mkdir(parents=True)
    (folder / "thesis.txt").write_text("three years of work")
    (folder / "notes" / "a.md").write_text("a")
    return folder


def _command(name: str, seq: Path, train_seq: Path, out: Path) -> list[str]:
    if name == "run":
        return ["run", "--sequence", str(seq), "--no-progress", "--no-recording", "--depth-source", "gt",
                "--pose-source", "gt", "--out", str(out)]
    if name == "predict":
        return ["predict", "--weights", str(DEMO_WEIGHTS), "--input", str(seq), "--size", "64x64",
                "--no-progress", "--out", str(out)]
    if name == "synth":
        return ["synth", "--frames", "2", "--size", "64x48", "--no-progress", "--out", str(out)]
    return ["train", "--config", str(CONFIGS / "stage1.yaml"),
            *tiny_train_overrides(train_seq, "stages.0.max_steps=1"), "--out", str(out)]


OUTPUT_OF = {"run": "summary.json", "predict": "predict.json", "synth": "sequence.json", "train": "final.ckpt"}
COMMANDS = list(OUTPUT_OF)


def _one_line_error(capfd) -> str:
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize("name", COMMANDS)
def test_same_command_replaces_its_earlier_output(name, seq, train_seq, tmp_path, capfd):
    out = tmp_path / "out"
    args = _command(name, seq, train_seq, out)
    if name == "train":  # a resumable run is continued with --resume, replaced only with --overwrite
        args += ["--overwrite"]
    assert main(args) == 0
    first = (out / OUTPUT_OF[name]).stat().st_mtime_ns
    assert json.loads((out / MARKER).read_text())["command"] == f"recon {name}"
    capfd.readouterr()
    assert main(args) == 0, capfd.readouterr().err
    assert (out / OUTPUT_OF[name]).stat().st_mtime_ns > first
    err = capfd.readouterr().err
    if name == "train":
        assert f"{out}: --overwrite replaced an earlier recon train output (config.yaml" in err
    else:
        assert "--overwrite replaced" not in err  # nothing but its own output was there


@pytest.mark.parametrize("name", COMMANDS)
def test_a_foreign_folder_is_refused_untouched_and_replaced_with_overwrite(name, seq, train_seq, tmp_path, capfd):
    out = _foreign(tmp_path)
    before = _snapshot(out)
    args = _command(name, seq, train_seq, out)
    assert main(args) == 2
    line = _one_line_error(capfd)
    assert f"--out {out}: holds files recon did not write" in line and "--overwrite" in line
    assert _snapshot(out) == before and sorted(p.name for p in out.iterdir()) == ["notes", "thesis.txt"]
    assert main(args + ["--overwrite"]) == 0
    err = capfd.readouterr().err
    assert f"{out}: --overwrite replaced files recon did not write (notes, thesis.txt)" in err
    assert not (out / "thesis.txt").exists() and not (out / "notes").exists()
    assert (out / OUTPUT_OF[name]).is_file()


@pytest.mark.parametrize("first, second", [("run", "synth"), ("synth", "predict"), ("predict", "run"),
                                           ("synth", "train")])
def test_another_commands_output_is_refused(first, second, seq, train_seq, tmp_path, capfd):
    out = tmp_path / "out"
    assert main(_command(first, seq, train_seq, out)) == 0
    capfd.readouterr()
    before = _snapshot(out)
    args = _command(second, seq, train_seq, out)
    assert main(args) == 2
    line = _one_line_error(capfd)
    assert f"--out {out}: holds the output of recon {first}; pass --overwrite" in line
    assert _snapshot(out) == before
    assert main(args + ["--overwrite"]) == 0
    assert f"--overwrite replaced the output of recon {first}" in capfd.readouterr().err
    assert json.loads((out / MARKER).read_text())["command"] == f"recon {second}"
    assert not (out / OUTPUT_OF[first]).exists() and (out / OUTPUT_OF[second]).is_file()


def test_a_resumable_training_run_needs_resume_or_overwrite(train_seq, tmp_path, capfd):
    out = tmp_path / "run"
    args = _command("train", Path(), train_seq, out)
    assert main(args) == 0
    capfd.readouterr()
    before = _snapshot(out)
    assert main(args) == 2
    line = _one_line_error(capfd)
    assert f"--out {out}: holds an earlier recon train output" in line
    assert f"--resume {out}" in line and "--overwrite" in line
    assert _snapshot(out) == before


def test_same_command_with_added_files_is_refused(seq, train_seq, tmp_path, capfd):
    out = tmp_path / "out"
    args = _command("synth", seq, train_seq, out)
    assert main(args) == 0
    (out / "my-notes.txt").write_text("x")  # the synth folder is replaced as a whole: this would be lost
    capfd.readouterr()
    assert main(args) == 2
    assert "holds files recon synth did not write (my-notes.txt); pass --overwrite" in _one_line_error(capfd)
    assert (out / "my-notes.txt").read_text() == "x"


def test_policy_cases_by_hand(tmp_path):
    folder = tmp_path / "f"
    assert claim_output(folder, "recon run").replaced == ()  # missing
    folder.mkdir()
    (folder / ".lock").write_text("")  # recon's transient files do not count
    assert claim_output(folder, "recon run").replaced == ()
    (folder / "a.txt").write_text("x")
    with pytest.raises(ReconError, match=r"--out .*f: holds files recon did not write \(a.txt\)"):
        claim_output(folder, "recon run")
    (folder / MARKER).write_text(json.dumps({"command": "recon run", "entries": ["a.txt"]}))
    assert claim_output(folder, "recon run").replaced == ()  # its own earlier output
    with pytest.raises(ReconError, match="holds the output of recon run"):
        claim_output(folder, "recon synth", flag="--gt-dir")
    assert claim_output(folder, "recon synth", overwrite=True).replaced == ("a.txt",)
    (folder / MARKER).write_text("not json")  # a broken marker is no marker
    with pytest.raises(ReconError, match="did not write"):
        claim_output(folder, "recon run")
    (folder / "summary.json").write_text("{}")  # an output from before markers
    assert claim_output(folder, "recon run", legacy=("summary.json",)).replaced == ()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ReconError, match="exists and is not a folder"):
        claim_output(tmp_path / "file", "recon run")


@pytest.mark.parametrize("name", COMMANDS)
def test_help_states_the_policy(name, capsys):
    with pytest.raises(SystemExit):
        main([name, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--overwrite" in text and " ".join(OVERWRITE_HELP.split()[:12]) in text
