"""Smoke test of research/scripts/ablation.py: the documented command at --smoke size, end to end (shared
OFNet and warm-up, per-seed run folders), its cache (a second invocation retrains nothing), the
export of the committed results, and its statistics against scipy."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "research" / "scripts" / "ablation.py"


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    args = ("--smoke", "--out", str(out / "work"), "--variants", "baseline", "full", "--lighting", "severe",
            "--report", str(out / "RESULTS.md"), "--json", str(out / "ablation.json"), "--no-progress")
    first = _run(*args)
    assert first.returncode == 0, first.stderr[-3000:]
    run_dirs = {v: out / "work" / "runs" / "severe" / v / "seed0" for v in ("baseline", "full")}
    stamps = {v: ((d / "eval.json").stat().st_mtime_ns, (d / "train" / "final.ckpt").stat().st_mtime_ns)
              for v, d in run_dirs.items()}
    ofnet_stamp = (out / "work" / "runs" / "severe" / "_ofnet" / "ofnet.ckpt").stat().st_mtime_ns
    second = _run(*args, "--export", str(out / "export"))
    return {"out": out, "args": args, "first": first, "second": second, "runs": run_dirs, "stamps": stamps,
            "ofnet_stamp": ofnet_stamp}


def _networks(path: Path) -> dict:
    from recon.checkpoints import safe_load

    return safe_load(path)["networks"]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_end_to_end_writes_cache_and_report(smoke):
    out = smoke["out"]
    for v, d in smoke["runs"].items():
        rec = json.loads((d / "eval.json").read_text())
        assert rec["variant"] == v and rec["lighting"] == "severe" and rec["seed"] == 0
        assert rec["n_frames"] == len(rec["per_frame"]) > 0
        assert (d / "sample.png").is_file()
        assert rec["trained_on"] and "cores" in rec["trained_on"][0]  # where it trained, for later reports
    full = json.loads((smoke["runs"]["full"] / "eval.json").read_text())
    assert {"of_epe_px", "V_iou_visible", "afnet_corr_with_perfect_C"} <= set(full["diagnostics"])
    base = json.loads((smoke["runs"]["baseline"] / "eval.json").read_text())["diagnostics"]
    assert {"pose_rotation_deg", "gt_rotation_deg", "pose_rotation_along_gt"} <= set(base)  # PoseNet in every run
    report = (out / "RESULTS.md").read_text()
    assert "| T5 ID 1 | Baseline" in report and "| T5 ID 6 | AM + CM + L_rs + L_ax (full)" in report
    assert "## Verdict" in report and "Abs Rel" in report and "ATE (mm)" in report
    assert f"runs trained on {rec['trained_on'][0]}" in report and "| PoseNet rotation (deg) |" in report
    assert "### Diagnostics `severe`" in report and "Shared stage-one OFNet" in report
    # images under img/<report stem>/: reports of other settings next to it keep theirs
    for link in ("img/RESULTS/ablation_severe_baseline.png", "img/RESULTS/ablation_severe_full.png"):
        assert f"({link})" in report and (out / link).is_file()


def test_shared_ofnet_stops_at_the_cap_and_records_it(smoke):
    """2-step cap, checked every step: the zero-initialised OFNet cannot halve zero flow's EPE in two
    steps, so it stops at the cap and says so (state.json and the report)."""
    state = json.loads((smoke["out"] / "work" / "runs" / "severe" / "_ofnet" / "state.json").read_text())
    assert [p["step"] for p in state["curve"]] == [1, 2] and state["steps"] == 2
    assert state["reached_target"] is False and state["curve"][-1]["ratio"] > 0.5
    assert state["held_out"]["n_pairs"] > 0 and state["train_seconds"] > 0
    assert "**NOT reached**" in (smoke["out"] / "RESULTS.md").read_text()


def test_variants_start_from_the_shared_stages(smoke):
    """The baseline starts DepthNet + PoseNet from the seed's warm-up; the full model skips its flow
    stage and starts from a composed checkpoint: DepthNet + PoseNet of the warm-up, OFNet of the
    shared one (tensors compared). OFNet stays frozen in stage two, so the full run's OFNet equals
    the shared one at step 0 and still at the end."""
    import yaml

    runs = smoke["out"] / "work" / "runs" / "severe"
    warm = runs / "_warmup" / "seed0" / "train" / "final.ckpt"
    init = runs / "_warmup" / "seed0" / "init_with_shared_ofnet.ckpt"
    base_cfg = yaml.safe_load((smoke["runs"]["baseline"] / "train" / "config.yaml").read_text())
    assert Path(base_cfg["init"]["weights"]) == warm and base_cfg["init"]["networks"] == ["depth", "pose"]
    full_cfg = yaml.safe_load((smoke["runs"]["full"] / "train" / "config.yaml").read_text())
    assert Path(full_cfg["init"]["weights"]) == init and full_cfg["init"]["networks"] == ["depth", "pose", "of"]
    assert [st["objective"] for st in full_cfg["stages"]] == ["full"]
    shared, composed, warm_nets = _networks(runs / "_ofnet" / "ofnet.ckpt"), _networks(init), _networks(warm)
    assert _same(composed["of"], shared["of"])
    assert _same(composed["depth"], warm_nets["depth"]) and _same(composed["pose"], warm_nets["pose"])
    assert _same(_networks(smoke["runs"]["full"] / "train" / "final.ckpt")["of"], shared["of"])
    assert not _same(composed["depth"], _networks(runs / "_ofnet" / "ofnet.ckpt")["depth"])  # the check can fail


def test_shared_ofnet_stops_at_the_target(smoke, tmp_path):
    """With a target the first check meets (ratio <= 1.0), training stops there, before the cap."""
    from research import experiment as E
    from research.settings import SETTINGS

    out = tmp_path / "t"
    out.mkdir()
    (out / "data").symlink_to(smoke["out"] / "work" / "data")
    setting = dataclasses.replace(SETTINGS["smoke"], flow_target_ratio=1.0)
    ckpt = E.ensure_ofnet(out, "severe", setting, E.specs_of(setting, "severe"), "cpu", 1, False)
    state = json.loads((out / "runs" / "severe" / "_ofnet" / "state.json").read_text())
    assert ckpt.is_file() and state["reached_target"] is True and state["steps"] == 1
    assert [p["step"] for p in state["curve"]] == [1] and state["curve"][0]["ratio"] <= 1.0


def test_rerun_reuses_cache(smoke):
    assert smoke["second"].returncode == 0, smoke["second"].stderr[-3000:]
    for v, d in smoke["runs"].items():
        eval_mtime, ckpt_mtime = smoke["stamps"][v]
        assert (d / "eval.json").stat().st_mtime_ns == eval_mtime, f"{v} was re-evaluated"
        assert (d / "train" / "final.ckpt").stat().st_mtime_ns == ckpt_mtime, f"{v} was retrained"
        assert json.loads((d / "state.json").read_text())["train_invocations"] == 1
    ofnet = smoke["out"] / "work" / "runs" / "severe" / "_ofnet"
    assert (ofnet / "ofnet.ckpt").stat().st_mtime_ns == smoke["ofnet_stamp"]
    assert json.loads((ofnet / "state.json").read_text())["train_invocations"] == 1


def test_export_rebuilds_the_same_table(smoke):
    """--export copies only small files; --cached-only on the export gives the same verdict."""
    exp = smoke["out"] / "export"
    files = [p for p in exp.rglob("*") if p.is_file()]
    assert files and all(p.suffix == ".json" for p in files) and max(p.stat().st_size for p in files) < 200_000
    res = _run("--out", str(exp), "--cached-only", "--variants", "baseline", "full", "--lighting", "severe",
               "--json", str(smoke["out"] / "again.json"), "--no-progress", timeout=60)
    assert res.returncode == 0, res.stderr[-3000:]
    again = json.loads((smoke["out"] / "again.json").read_text())
    assert again["verdict"] == json.loads((smoke["out"] / "ablation.json").read_text())["verdict"]
    assert again["missing"] == []


def test_statistics_match_scipy(smoke):
    """The summary's paired p-values and the run's CI95 over frames, recomputed with scipy."""
    runs = {v: json.loads((d / "eval.json").read_text()) for v, d in smoke["runs"].items()}
    base = {(r["sequence"], r["frame"]): r["abs_rel"] for r in runs["baseline"]["per_frame"]}
    full = {(r["sequence"], r["frame"]): r["abs_rel"] for r in runs["full"]["per_frame"]}
    keys = sorted(base)
    assert keys == sorted(full)
    a = np.array([full[k] for k in keys])
    b = np.array([base[k] for k in keys])
    summary = json.loads((smoke["out"] / "ablation.json").read_text())
    cmp = summary["tables"]["severe"]["compare"]["full"]
    assert cmp["n_pairs"] == len(keys)
    if np.all(a == b):
        assert cmp["t_test_p"] == 1.0
    else:
        assert cmp["t_test_p"] == pytest.approx(stats.ttest_rel(a, b).pvalue, rel=1e-9)
        assert cmp["wilcoxon_p"] == pytest.approx(stats.wilcoxon(a, b, zero_method="zsplit").pvalue, rel=1e-9)
    assert cmp["rel_change"] == pytest.approx((a.mean() - b.mean()) / b.mean(), rel=1e-9)
    depth = runs["full"]["depth"]["abs_rel"]
    lo, hi = stats.t.interval(0.95, len(a) - 1, loc=a.mean(), scale=stats.sem(a))
    assert depth["mean"] == pytest.approx(a.mean(), rel=1e-12)
    assert depth["ci95"] == pytest.approx([lo, hi], rel=1e-9)
    over_seeds = summary["tables"]["severe"]["summary"]["full"]["abs_rel"]
    assert over_seeds["mean"] == pytest.approx(a.mean(), rel=1e-12)
    assert over_seeds["ci95"] == pytest.approx([a.mean()] * 2, rel=1e-12)  # one seed: no spread over seeds


def test_other_settings_in_same_folder_refused(smoke):
    res = _run("--smoke", "--out", str(smoke["out"] / "work"), "--variants", "baseline", "--lighting", "severe",
               "--steps", "3", "--no-progress")
    assert res.returncode == 2
    assert "settings.json" in res.stderr and "steps" in res.stderr and "Traceback" not in res.stderr


def test_cached_only_without_runs_is_an_error(tmp_path):
    res = _run("--out", str(tmp_path / "empty"), "--cached-only", "--no-progress", timeout=60)
    assert res.returncode == 2
    assert "settings.json missing" in res.stderr and "Traceback" not in res.stderr


def test_objective_gap_runs_on_the_smoke_folder(smoke, tmp_path):
    """research/scripts/objective_gap.py on the smoke runs: every selected run scored on both splits, the
    JSON names the command without the machine's paths, and a folder that is not an ablation's is
    refused with exit status 2."""
    script = REPO / "research" / "scripts" / "objective_gap.py"
    out_json = tmp_path / "gap.json"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    res = subprocess.run([sys.executable, str(script), "--out", str(smoke["out"] / "work"), "--lighting", "severe",
                          "--variants", "baseline", "full", "--seeds", "0", "--json", str(out_json)],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out_json.read_text())
    assert str(smoke["out"]) not in doc["command"] and doc["command"].startswith("python research/scripts/objective_gap.py --out OUT")
    for v in ("baseline", "full"):
        run = doc["results"]["severe"][v]["0"]
        for split in ("train", "held_out"):
            assert run[split]["n_pairs"] > 0
            gt, trained = run[split]["gt_full"]["gt"], run[split]["gt_full"]["trained"]
            assert gt < trained  # only sensor noise is left at the true geometry; a 2-step model is far off
            assert 0 <= run[split]["motion_median"]["rotation_error_deg"] < 180
    bad = subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "not an ablation folder" in bad.stderr and "Traceback" not in bad.stderr


def test_motion_fit_runs_on_the_smoke_folder(smoke, tmp_path):
    """research/scripts/motion_fit.py on the smoke folder: each held-out scene fitted at the GT depth and
    the trained baseline's, D at the truth no larger than at the no-rotation fit, exit 2 elsewhere."""
    script = REPO / "research" / "scripts" / "motion_fit.py"
    out_json = tmp_path / "fit.json"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    res = subprocess.run([sys.executable, str(script), "--out", str(smoke["out"] / "work"), "--lighting", "severe",
                          "--variants", "baseline", "--seeds", "0", "--steps", "3", "--json", str(out_json)],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out_json.read_text())
    assert doc["command"].startswith("python research/scripts/motion_fit.py --out OUT") and str(tmp_path) not in doc["command"]
    scenes = doc["results"]["severe"]
    assert scenes and all(set(depths) == {"GT", "baseline seed 0"} for depths in scenes.values())
    for depths in scenes.values():
        r = depths["GT"]
        assert r["n_pairs"] > 0 and r["gt_rotation_deg"] > 0 and r["D_truth"] <= r["no_rotation_D"]
    bad = subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no ablation runs here" in bad.stderr and "Traceback" not in bad.stderr


def test_recorded_commands_hold_no_machine_paths(tmp_path, monkeypatch):
    """Paths inside the repository print relative to it, others by name only; --out is OUT."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("ablation_script", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.chdir(tmp_path)
    outside = tmp_path.parent / "elsewhere" / "R.md"
    argv = ["--out", str(tmp_path / "w"), "--report", str(REPO / "research" / "results" / "RESULTS.md"), "--json", str(outside),
            "--export", str(tmp_path / "exp"), "--cached-only"]
    shown = script._out_as_placeholder(argv)
    assert shown == ["--out", "OUT", "--report", "research/results/RESULTS.md", "--json", "R.md", "--export", "exp", "--cached-only"]
