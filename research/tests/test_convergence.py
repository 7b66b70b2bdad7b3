"""research/scripts/convergence.py on the ablation's smoke budget: the curve has the requested points,
its numbers are the experiment's evaluation of the same checkpoints, nothing is retrained twice,
the run's lr schedule is the one asked for, and bad values fail with exit status 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from research.scripts import convergence as C  # noqa: E402
from research import experiment as E  # noqa: E402

ARGS = ["--smoke", "--lighting", "severe", "--seed", "0", "--steps", "40", "--every", "10", "--warmup-steps", "20",
        "--lr-step-steps", "4"]


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    out = tmp_path_factory.mktemp("conv")
    rc = C.main([*ARGS, "--out", str(out), "--json", str(out / "c.json")])
    assert rc == 0
    return out, json.loads((out / "c.json").read_text())


def test_grid():
    assert C.grid(3000, 1000, 250) == list(range(250, 3001, 250))
    assert C.grid(30, 7, 10) == [7, 10, 20, 30]
    assert C.grid(25, 0, 10) == [10, 20, 25]


def test_curve_has_the_requested_points(curve):
    _, rec = curve
    assert [p["step"] for p in rec["points"]] == [10, 20, 30, 40]
    assert [p["phase"] for p in rec["points"]] == ["warmup", "warmup", "run", "run"]
    assert rec["setting"]["steps"] == 20 and rec["setting"]["warmup_steps"] == 20
    for p in rec["points"]:
        assert 0 < p["held_out"]["abs_rel"] < 1 and 0 < p["train_frames"]["abs_rel"] < 1
        assert p["loss"] is not None and p["loss"] > 0
    assert rec["constant_depth_abs_rel"] > 0
    assert sorted(rec["constant_depth_per_sequence"]) == sorted(rec["test_sequences"] + rec["train_eval_sequences"])
    ref = rec["constant_depth_per_sequence"]  # equal-length held-out sequences: the overall mean is their mean
    assert np.mean([ref[s] for s in rec["test_sequences"]]) == pytest.approx(rec["constant_depth_abs_rel"], rel=1e-9)
    for p in rec["points"]:
        per = p["held_out"]["abs_rel_per_sequence"]
        assert sorted(per) == sorted(rec["test_sequences"])
        assert np.mean(list(per.values())) == pytest.approx(p["held_out"]["abs_rel"], rel=1e-9)
    assert rec["train_eval_sequences"] == ["synthetic/severe-abdomen-s0", "synthetic/severe-colon-s0"]


def test_points_equal_the_experiments_evaluation(curve):
    out, rec = curve
    setting = E.load_settings(out)
    specs = E.specs_of(setting, "severe")
    checks = {20: E.warmup_dir(out, "severe", 0) / "train" / "final.ckpt",
              40: out / "convergence" / "severe" / "seed0-lrstep4" / "train" / "final.ckpt"}
    for step, weights in checks.items():
        point = next(p for p in rec["points"] if p["step"] == step)
        ev = E.evaluate_run(weights, specs.test, out / "data", setting, "cpu")
        assert point["held_out"]["abs_rel"] == pytest.approx(ev["depth"]["abs_rel"]["mean"], rel=1e-9, abs=0)
        assert point["held_out"]["n_frames"] == ev["n_frames"]
        seen = E.evaluate_run(weights, C.train_eval_specs(specs, setting), out / "data", setting, "cpu")
        assert point["train_frames"]["abs_rel"] == pytest.approx(seen["depth"]["abs_rel"]["mean"], rel=1e-9, abs=0)
    # the points are different checkpoints: training moved the weights between them
    assert len({p["held_out"]["abs_rel"] for p in rec["points"]}) == 4


def test_run_lr_decays_warmup_does_not(curve):
    _, rec = curve
    warm = [p for p in rec["points"] if p["phase"] == "warmup"]
    run = [p for p in rec["points"] if p["phase"] == "run"]
    assert all(p["lr"] == pytest.approx(rec["setting"]["lr"]) for p in warm)
    assert rec["run_lr_step_epochs"] == 1  # 8 snippets / batch 2 = 4 steps an epoch
    assert all(p["lr"] < rec["setting"]["lr"] * 0.1 for p in run)


def test_rerun_is_cached(curve):
    out, rec = curve
    final = out / "convergence" / "severe" / "seed0-lrstep4" / "train" / "final.ckpt"
    mtime = final.stat().st_mtime_ns
    assert C.main([*ARGS, "--out", str(out), "--json", str(out / "again.json")]) == 0
    again = json.loads((out / "again.json").read_text())
    assert final.stat().st_mtime_ns == mtime
    assert again["points"] == rec["points"]


def test_second_curve_shares_the_warmup(curve):
    out, rec = curve
    warm = E.warmup_dir(out, "severe", 0) / "train" / "final.ckpt"
    mtime = warm.stat().st_mtime_ns
    args = [a for a in ARGS if a not in ("--lr-step-steps", "4")]
    assert C.main([*args, "--out", str(out), "--json", str(out / "constant.json")]) == 0
    other = json.loads((out / "constant.json").read_text())
    assert warm.stat().st_mtime_ns == mtime
    assert [p["step"] for p in other["points"]] == [10, 20, 30, 40]  # 10: the warm-up had finished
    assert other["points"][0]["copied_from"] == "seed0-lrstep4"
    assert other["points"][0]["held_out"] == rec["points"][0]["held_out"]
    assert all(p["lr"] == pytest.approx(rec["setting"]["lr"]) for p in other["points"])


@pytest.mark.parametrize("bad", [["--every", "0"], ["--steps", "5"], ["--lr", "-1"], ["--train-seeds", "100"],
                                 ["--lr-step-steps", "0"]])
def test_bad_values_exit_2(tmp_path, capsys, bad):  # a repeated flag: argparse keeps the last value
    assert C.main([*ARGS, "--out", str(tmp_path), *bad]) == 2
    assert capsys.readouterr().err.startswith("error: ")
