"""research.experiment's statistics on hand-built runs (pairing by seed and frame, the CI over
seeds) and its data check (a sequence without GT intermediates is regenerated)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from research import experiment as E
from recon.stats import paired_by_key


def _run(values: list[float], seq: str = "synthetic/t") -> dict:
    """A minimal eval.json: per-frame Abs Rel of frames 0, 1, 2 and the run's mean."""
    return {"per_frame": [{"sequence": seq, "frame": i, "abs_rel": v} for i, v in enumerate(values)],
            "depth": {k: {"mean": float(np.mean(values))} for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")},
            "pose": {"ate_snippet": {"mean": 1.0}}}


# two seeds x three frames; the variant is better than the baseline within each seed, but seed 1's
# baseline is much worse than seed 0's: pairing across seeds would compare unlike runs
BASE = {0: [0.10, 0.20, 0.30], 1: [0.40, 0.50, 0.60]}
VAR = {0: [0.09, 0.21, 0.27], 1: [0.38, 0.47, 0.59]}


def test_compare_pairs_by_seed_and_frame():
    runs = {"baseline": {s: _run(v) for s, v in BASE.items()}, "full": {s: _run(v) for s, v in VAR.items()}}
    cmp = E.compare_to_baseline(runs)["full"]
    a = np.array(VAR[0] + VAR[1])  # (seed, frame) order, by hand
    b = np.array(BASE[0] + BASE[1])
    assert cmp["n_pairs"] == 6 and cmp["seeds"] == [0, 1]
    assert cmp["t_test_p"] == pytest.approx(stats.ttest_rel(a, b).pvalue, rel=1e-12)
    assert cmp["wilcoxon_p"] == pytest.approx(stats.wilcoxon(a, b, zero_method="zsplit").pvalue, rel=1e-12)
    assert cmp["mean_diff"] == pytest.approx(np.mean(a - b), rel=1e-12)
    assert cmp["rel_change"] == pytest.approx((a.mean() - b.mean()) / b.mean(), rel=1e-12)
    seed_means = [np.mean(VAR[0]), np.mean(VAR[1])], [np.mean(BASE[0]), np.mean(BASE[1])]
    assert cmp["seed_t_test_p"] == pytest.approx(stats.ttest_rel(*seed_means).pvalue, rel=1e-12)
    # the test can tell: pairing seed 0 of the variant with seed 1 of the baseline (and vice versa)
    crossed = np.array(BASE[1] + BASE[0])
    assert abs(stats.ttest_rel(a, crossed).pvalue - cmp["t_test_p"]) > 1e-3
    # pairing by frame alone (the seed dropped from the key) keeps one seed per frame: 3 pairs, not 6
    by_frame = paired_by_key({i: v for s in VAR for i, v in enumerate(VAR[s])},
                             {i: v for s in BASE for i, v in enumerate(BASE[s])})
    assert by_frame["n_pairs"] == 3


def test_compare_uses_only_shared_seeds_and_frames():
    """A seed the baseline lacks is not paired; nor is a frame one run excluded."""
    var = {0: _run(VAR[0]), 1: _run(VAR[1]), 2: _run([0.5, 0.5, 0.5])}
    base = {0: _run(BASE[0]), 1: _run(BASE[1])}
    base[1]["per_frame"] = base[1]["per_frame"][:2]  # frame 2 of seed 1 excluded from the baseline
    cmp = E.compare_to_baseline({"baseline": base, "full": var})["full"]
    a, b = np.array(VAR[0] + VAR[1][:2]), np.array(BASE[0] + BASE[1][:2])
    assert cmp["n_pairs"] == 5 and cmp["seeds"] == [0, 1]
    assert cmp["t_test_p"] == pytest.approx(stats.ttest_rel(a, b).pvalue, rel=1e-12)


def test_seed_summary_is_a_t_interval_over_seed_means():
    by_seed = {s: _run(v) for s, v in {0: [0.1, 0.2], 3: [0.4, 0.4], 7: [0.2, 0.3]}.items()}
    m = E.seed_summary(by_seed)["abs_rel"]
    means = np.array([0.15, 0.4, 0.25])
    lo, hi = stats.t.interval(0.95, 2, loc=means.mean(), scale=stats.sem(means))
    assert m["mean"] == pytest.approx(means.mean(), rel=1e-12)
    assert m["ci95"] == pytest.approx([lo, hi], rel=1e-9)
    assert list(m["per_seed"]) == [0, 3, 7] and m["per_seed"][3] == pytest.approx(0.4)


def test_verdict_has_the_oracle_and_the_limit():
    """Oracle 20% better than the baseline (p < 0.05), full model no better: AFNet is the limit."""
    frames = np.linspace(0.1, 0.3, 12)
    rng = np.random.default_rng(0)
    base = {0: _run(list(frames))}
    oracle = {0: _run(list(frames * 0.8 + rng.normal(0, 1e-3, 12)))}
    full = {0: _run(list(frames + rng.normal(0, 1e-3, 12)))}
    compare = E.compare_to_baseline({"baseline": base, "full": full, "oracle_af": oracle})
    tables = {"severe": {"compare": compare, "ofnet": {"reached_target": True}}}
    v = E.claim_verdict(tables)
    assert v["oracle"]["severe"]["beats_baseline"] and v["oracle"]["severe"]["rel_change"] == pytest.approx(-0.2, abs=0.01)
    assert not v["severe"]["holds"]
    assert E.gap_limit(tables["severe"], v, "severe") == "afnet"
    tables["severe"]["ofnet"] = {"reached_target": False}
    assert E.gap_limit(tables["severe"], v, "severe") == "ofnet"
    # once the held-out EPE exists it decides (the stopping rule saw only the flow-check pairs)
    tables["severe"]["ofnet"] = {"reached_target": False, "target_ratio": 0.5, "held_out": {"ratio": 0.45}}
    assert E.gap_limit(tables["severe"], v, "severe") == "afnet"
    tables["severe"]["ofnet"] = {"reached_target": True, "target_ratio": 0.5, "held_out": {"ratio": 0.55}}
    assert E.gap_limit(tables["severe"], v, "severe") == "ofnet"


def test_sequences_without_intermediates_are_not_current(tmp_path):
    from recon.synth import SynthConfig, generate

    cfg = SynthConfig(frames=2, width=64, height=64, seed=3)
    generate(cfg, tmp_path / "plain", progress=False)
    generate(cfg, tmp_path / "with", progress=False, intermediates=True)
    assert not E._is_current(tmp_path / "plain", 2)
    assert E._is_current(tmp_path / "with", 2) and not E._is_current(tmp_path / "with", 3)
    assert "intermediates" in json.loads((tmp_path / "with" / "sequence.json").read_text())
    assert not E._is_current(tmp_path / "missing", 2)


def test_export_keeps_each_sittings_wall_time(tmp_path):
    """Copies carry no useful mtimes: ``export_results`` records each exported folder's wall time
    (settings.json write -> last eval.json) in ``wall.json``, and ``_span_seconds`` of the export
    is their sum."""
    import os

    from research import experiment as E

    def folder(name: str, lighting: str, seconds: float):
        out = tmp_path / name
        run = out / "runs" / lighting / "baseline" / "seed0"
        run.mkdir(parents=True)
        (out / "settings.json").write_text("{}")
        (run / "eval.json").write_text("{}")
        (run / "state.json").write_text("{}")
        t0 = 1_000_000.0
        os.utime(out / "settings.json", (t0, t0))
        os.utime(run / "eval.json", (t0 + seconds, t0 + seconds))
        return out

    dst = tmp_path / "export"
    E.export_results(folder("a", "severe", 600.0), dst)
    E.export_results(folder("b", "wet", 90.0), dst)
    assert json.loads((dst / "wall.json").read_text()) == {"severe": 600.0, "wet": 90.0}
    assert E._span_seconds(dst) == 690.0
    assert (dst / "runs" / "wet" / "baseline" / "seed0" / "eval.json").is_file()


def test_scene_breakdown_compares_within_each_scene():
    """Hand-built per-frame rows: two seeds, two scenes. The variant is 10 % better than the baseline
    on every abdomen frame and equal on the colon; the per-scene means are the means of the seeds'
    means over that scene's frames, computed here by hand."""
    from research.experiment import scene_breakdown, scene_of

    assert scene_of("synthetic/severe-abdomen-s100") == "abdomen"

    def rec(values: dict[str, list[float]]) -> dict:
        return {"per_frame": [{"sequence": f"synthetic/severe-{sc}-s100", "frame": i, "abs_rel": v}
                              for sc, vals in values.items() for i, v in enumerate(vals)]}

    base = {0: rec({"abdomen": [0.10, 0.20, 0.30], "colon": [0.5, 0.7]}),
            1: rec({"abdomen": [0.20, 0.20, 0.20], "colon": [0.6, 0.6]})}
    var = {s: rec({"abdomen": [0.9 * r["abs_rel"] for r in b["per_frame"] if "abdomen" in r["sequence"]],
                   "colon": [r["abs_rel"] for r in b["per_frame"] if "colon" in r["sequence"]]})
           for s, b in base.items()}
    out = scene_breakdown({"baseline": base, "full": var}, {"per_scene": {"abdomen": 0.25}})
    assert set(out) == {"abdomen", "colon"}
    ab, co = out["abdomen"], out["colon"]
    assert ab["variants"]["baseline"]["mean"] == pytest.approx((0.2 + 0.2) / 2)
    assert ab["variants"]["full"]["per_seed"] == pytest.approx({0: 0.18, 1: 0.18})
    assert ab["variants"]["full"]["rel_change"] == pytest.approx(-0.10)
    assert ab["variants"]["full"]["t_test_p"] < 0.05 and ab["variants"]["full"]["n_frames"] == 6
    assert co["variants"]["full"]["rel_change"] == pytest.approx(0.0)
    assert co["variants"]["baseline"]["mean"] == pytest.approx(0.6)
    assert "rel_change" not in ab["variants"]["baseline"]
    assert ab["constant"] == 0.25 and co["constant"] is None


def test_gt_motion_rows_are_compared_with_the_gt_motion_baseline():
    gt_base = {0: [0.2, 0.2, 0.2], 1: [0.3, 0.3, 0.3]}
    seq = "synthetic/severe-abdomen-s100"
    runs = {"baseline": {s: _run(v, seq) for s, v in BASE.items()},
            "baseline_gt_motion": {s: _run(v, seq) for s, v in gt_base.items()},
            "full_gt_motion": {s: _run(v, seq) for s, v in VAR.items()}}
    cmp = E.compare_to_baseline(runs)
    assert cmp["full_gt_motion"]["against"] == "baseline_gt_motion"
    assert cmp["baseline_gt_motion"]["against"] == "baseline"  # GT motion vs PoseNet, same objective
    a, b = np.array(VAR[0] + VAR[1]), np.array(gt_base[0] + gt_base[1])
    assert cmp["full_gt_motion"]["rel_change"] == pytest.approx((a.mean() - b.mean()) / b.mean(), rel=1e-12)
    scenes = E.scene_breakdown(runs, None)["abdomen"]["variants"]
    assert scenes["full_gt_motion"]["rel_change"] == pytest.approx(cmp["full_gt_motion"]["rel_change"], rel=1e-12)


def test_pool_workers_end_with_a_killed_parent(tmp_path):
    """A worker of run_all's pool (initializer ``exit_with_parent``) exits by itself when its parent
    is killed (SIGKILL: no cleanup runs), instead of training on unseen."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "worker.pid"
    parent = f"""
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
sys.path.insert(0, {str(E.REPO)!r})
from research.experiment import exit_with_parent

def work(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(60)

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(), 0.1)) as pool:
        pool.submit(work, {str(pid_file)!r}).result()
"""
    script = tmp_path / "parent.py"  # a file: spawn re-imports the main module to find ``work``
    script.write_text(parent)
    proc = subprocess.Popen([sys.executable, str(script)])
    deadline = time.time() + 60
    while not (pid_file.is_file() and pid_file.read_text()) and time.time() < deadline:
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        try:  # a zombie (exited, not yet reaped) counts as gone
            return open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.time() + 20
    while alive(worker) and time.time() < deadline:
        time.sleep(0.1)
    gone = not alive(worker)
    if not gone:
        os.kill(worker, signal.SIGKILL)
    assert gone, "the worker outlived its killed parent"


def test_pose_rotation_scale_reaches_every_run_and_the_command(tmp_path):
    """--pose-rotation-scale is a setting: warm-up and variants get it as nets.pose_rotation_scale
    (the translation keeps pose_scale), and the printed rerun command carries the flag."""
    import dataclasses
    import importlib.util

    spec = importlib.util.spec_from_file_location("ablation_script", E.REPO / "research" / "scripts" / "ablation.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    setting = dataclasses.replace(script.SETTINGS["cpu"], pose_rotation_scale=0.1)
    for preset in ("baseline", "full"):
        cfg = E.variant_config(E.load_preset(preset), setting, ["synthetic/x"], tmp_path, "cpu", 1, 0)
        assert cfg.nets.pose_scale == 0.01 and cfg.nets.pose_rotation_scale == 0.1
    plain = E.variant_config(E.load_preset("baseline"), script.SETTINGS["cpu"], ["synthetic/x"], tmp_path, "cpu", 1, 0)
    assert plain.nets.pose_rotation_scale is None
    assert "--pose-rotation-scale 0.1" in script.setting_flags(setting)
    assert "rotation 0.1" in setting.budget()


def test_posenet_is_the_limit_when_the_gt_motion_outgains_the_claim():
    """The GT motion lowers the baseline's Abs Rel by 40 % (more than the claimed 15 %), the full
    model gains 2 %: PoseNet limits; the GT-motion oracle's gain is reported against its own baseline."""
    from research.report import verdict_lines

    frames = np.linspace(0.1, 0.3, 12)
    rng = np.random.default_rng(0)
    noise = lambda: rng.normal(0, 1e-3, 12)  # noqa: E731
    runs = {"baseline": {0: _run(list(frames))}, "full": {0: _run(list(frames * 0.98 + noise()))},
            "baseline_gt_motion": {0: _run(list(frames * 0.6 + noise()))},
            "oracle_af_no_v_gt_motion": {0: _run(list(frames * 0.6 * 0.9 + noise()))}}
    tables = {"severe": {"compare": E.compare_to_baseline(runs), "ofnet": {"reached_target": True}}}
    v = E.claim_verdict(tables)
    assert E.gap_limit(tables["severe"], v, "severe") == "posenet"
    assert v["oracle_gt_motion"]["severe"]["rel_change"] == pytest.approx(-0.1, abs=0.01)
    v["limits"] = {"severe": "posenet"}
    text = "\n".join(verdict_lines({"verdict": v, "tables": tables}))
    assert re.search(r"oracle calibration \(V = 1\) changes Abs Rel by -(9\.9|10\.0|10\.1)% against the GT-motion "
                     r"baseline", text) and "limits the full model under `severe`: PoseNet" in text
    # a GT motion that buys less than the claim leaves the decision to the oracle next to PoseNet
    runs["baseline_gt_motion"] = {0: _run(list(frames * 0.95 + noise()))}
    tables["severe"]["compare"] = E.compare_to_baseline(runs)
    assert E.gap_limit(tables["severe"], E.claim_verdict(tables), "severe") is None  # no oracle_af run
