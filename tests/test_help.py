"""Every command's --help reads right: no "(default: None)", no option that states its default
twice, and ``recon --version`` names the commit in a git checkout."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from recon.cli import COMMANDS, build_parser

REPO = Path(__file__).resolve().parents[1]
DEFAULT = r"\(default[: ]"  # "(default: X)" (argparse's) or "(default X)" (a help's own words)


def _help(name: str) -> str:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return " ".join(sub.choices[name].format_help().split())  # one line: wrapping aside


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_states_each_default_once(name):
    text = _help(name)
    assert "(default: None)" not in text
    # one option's help ends at the next option: split on the flags' start
    for entry in re.split(r"\s(?=--?[a-z])", text):
        assert len(re.findall(DEFAULT, entry)) <= 1, entry


def test_the_check_sees_a_doubled_default():
    assert len(re.findall(DEFAULT, "--fps FPS frame rate (default 30) (default: 30.0)")) == 2


def test_version_names_the_commit():
    out = subprocess.run([sys.executable, "-m", "recon", "--version"], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("recon ")
    if (REPO / ".git").exists():
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
        assert f"commit {head.strip()[:12]}" in out.stdout


def test_no_progress_bar_off_a_terminal(tmp_path, capfd):
    """A bar is drawn only on a terminal: a log (here pytest's captured stderr) gets none, even
    without --no-progress."""
    from recon.cli import main

    assert main(["synth", "--out", str(tmp_path / "s"), "--frames", "3", "--size", "64x64"]) == 0
    err = capfd.readouterr().err
    assert "frame/s" not in err and "%|" not in err, err
