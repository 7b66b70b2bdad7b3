"""CLI flags generated from config dataclasses (recon.cliargs) and `recon run`'s use of them."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Literal

import pytest

from recon.cliargs import add_config_arguments, config_from_args, option


@dataclass
class _Inner:
    voxel_size: float | None = option(None, "voxel edge", default_text="median / 80")
    stride: int = option(1, "every N-th frame")


@dataclass
class _Cfg:
    name: str = option("demo", "the name")
    mode: Literal["a", "b"] = option("a", "the mode")
    recording: bool = option(True, "write the recording")
    hidden: int = option(3, "not a flag", cli=False)
    inner: _Inner = field(default_factory=_Inner)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t")
    add_config_arguments(p, _Cfg)
    return p


def test_only_typed_flags_change_the_config():
    p = _parser()
    assert config_from_args(_Cfg, p.parse_args([])) == _Cfg()
    cfg = config_from_args(_Cfg, p.parse_args(["--stride", "4", "--no-recording", "--mode", "b"]))
    assert cfg.inner.stride == 4 and cfg.recording is False and cfg.mode == "b"
    assert cfg.inner.voxel_size is None and cfg.name == "demo" and cfg.hidden == 3
    base = _Cfg(name="from-yaml", inner=_Inner(voxel_size=2.0))
    cfg = config_from_args(_Cfg, p.parse_args(["--voxel-size", "0.5"]), base)
    assert cfg.inner.voxel_size == 0.5 and cfg.name == "from-yaml"  # the base's other values stay


def test_bad_values_are_argparse_errors():
    p = _parser()
    for argv in (["--mode", "c"], ["--stride", "x"]):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2


def test_help_states_each_default_once():
    text = _parser().format_help()
    assert "--recording, --no-recording" in text
    assert "(default: on)" in text and "(default: True)" not in text
    assert "(default: median / 80)" in text and "(default: None)" not in text
    assert "--hidden" not in text


def test_duplicate_flags_are_refused():
    @dataclass
    class Clash:
        a: int = option(1, "a", flag="x")
        b: int = option(2, "b", flag="x")

    with pytest.raises(ValueError, match="--x"):
        add_config_arguments(argparse.ArgumentParser(), Clash)


def test_run_help_has_no_default_defects():
    from recon.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices["run"]
    text = " ".join(sub.format_help().split())
    assert "(default: True)" not in text and "(default: False)" not in text
    assert "(default: None)" not in text
    assert text.count("(default: synthetic/demo)") == 1
    for flag in ("--scale-mode", "--intrinsics", "--voxel-size", "--no-recording", "--no-eval", "--stride", "--scale"):
        assert flag in text


def test_run_config_file_then_flags(tmp_path):
    from recon.cli import build_parser
    from recon.commands.run import build_config

    (tmp_path / "run.yaml").write_text("sequence: clip.mp4\nfusion:\n  stride: 3\n  voxel_size: 0.7\n")
    args = build_parser().parse_args(["run", "--config", str(tmp_path / "run.yaml"), "--stride", "2"])
    cfg = build_config(args)
    assert cfg.sequence == "clip.mp4" and cfg.fusion.stride == 2 and cfg.fusion.voxel_size == 0.7


@dataclass
class _Required:
    pred: str = option(help="the prediction")
    tau: float = option(1.0, "a threshold")


def test_a_field_without_default_is_a_required_flag(capsys):
    p = argparse.ArgumentParser(prog="t")
    add_config_arguments(p, _Required)
    cfg = config_from_args(_Required, p.parse_args(["--pred", "x.npy", "--tau", "2"]))
    assert (cfg.pred, cfg.tau) == ("x.npy", 2.0)
    assert config_from_args(_Required, p.parse_args(["--pred", "y"])).tau == 1.0
    with pytest.raises(SystemExit):
        p.parse_args(["--tau", "2"])
    assert "--pred" in capsys.readouterr().err
    assert "(default" not in p.format_help().split("--pred PRED")[1].split("--tau")[0]
