"""Smoke test of benchmarks/ablation.py: the documented command at --smoke size, end to end,
its cache (a second invocation retrains nothing) and its statistics against scipy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "ablation.py"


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
    run_dirs = {v: out / "work" / "runs" / "severe" / v for v in ("baseline", "full")}
    stamps = {v: ((d / "eval.json").stat().st_mtime_ns, (d / "train" / "final.ckpt").stat().st_mtime_ns)
              for v, d in run_dirs.items()}
    second = _run(*args)
    return {"out": out, "args": args, "first": first, "second": second, "runs": run_dirs, "stamps": stamps}


def test_end_to_end_writes_cache_and_report(smoke):
    out = smoke["out"]
    for v, d in smoke["runs"].items():
        rec = json.loads((d / "eval.json").read_text())
        assert rec["variant"] == v and rec["lighting"] == "severe"
        assert rec["n_frames"] == len(rec["per_frame"]) > 0
        assert (d / "sample.png").is_file()
    report = (out / "RESULTS.md").read_text()
    assert "| T5 ID 1 | Baseline" in report and "| T5 ID 6 | AM + CM + L_rs + L_ax (full)" in report
    assert "## Verdict" in report and "Abs Rel" in report and "ATE (mm)" in report
    # the sample images are copied next to the report and linked relatively
    for link in ("img/ablation_severe_baseline.png", "img/ablation_severe_full.png"):
        assert f"({link})" in report and (out / link).is_file()


def test_variants_start_from_the_shared_warm_up(smoke):
    """Every variant's DepthNet + PoseNet start from the lighting set's one warm-up run."""
    import yaml

    warm = smoke["out"] / "work" / "runs" / "severe" / "_warmup" / "train" / "final.ckpt"
    assert warm.is_file()
    for v, d in smoke["runs"].items():
        cfg = yaml.safe_load((d / "train" / "config.yaml").read_text())
        assert Path(cfg["init"]["weights"]) == warm and cfg["init"]["networks"] == ["depth", "pose"], v


def test_rerun_reuses_cache(smoke):
    assert smoke["second"].returncode == 0, smoke["second"].stderr[-3000:]
    for v, d in smoke["runs"].items():
        eval_mtime, ckpt_mtime = smoke["stamps"][v]
        assert (d / "eval.json").stat().st_mtime_ns == eval_mtime, f"{v} was re-evaluated"
        assert (d / "train" / "final.ckpt").stat().st_mtime_ns == ckpt_mtime, f"{v} was retrained"
        assert json.loads((d / "state.json").read_text())["train_invocations"] == 1


def test_statistics_match_scipy(smoke):
    """The summary's CI95 and paired p-values, recomputed from the per-frame values with scipy."""
    runs = {v: json.loads((d / "eval.json").read_text()) for v, d in smoke["runs"].items()}
    base = {(r["sequence"], r["frame"]): r["abs_rel"] for r in runs["baseline"]["per_frame"]}
    full = {(r["sequence"], r["frame"]): r["abs_rel"] for r in runs["full"]["per_frame"]}
    keys = sorted(base)
    assert keys == sorted(full)
    a = np.array([full[k] for k in keys])
    b = np.array([base[k] for k in keys])
    summary = json.loads((smoke["out"] / "ablation.json").read_text())
    cmp = summary["tables"]["severe"]["compare"]["full"]
    d = a - b
    if np.all(d == 0):
        assert cmp["t_test_p"] == 1.0
    else:
        assert cmp["t_test_p"] == pytest.approx(stats.ttest_rel(a, b).pvalue, rel=1e-9)
        assert cmp["wilcoxon_p"] == pytest.approx(stats.wilcoxon(a, b, zero_method="zsplit").pvalue, rel=1e-9)
    assert cmp["rel_change"] == pytest.approx((a.mean() - b.mean()) / b.mean(), rel=1e-9)
    depth = summary["tables"]["severe"]["runs"]["full"]["depth"]["abs_rel"]
    lo, hi = stats.t.interval(0.95, len(a) - 1, loc=a.mean(), scale=stats.sem(a))
    assert depth["mean"] == pytest.approx(a.mean(), rel=1e-12)
    assert depth["ci95"] == pytest.approx([lo, hi], rel=1e-9)


def test_other_settings_in_same_folder_refused(smoke):
    res = _run("--smoke", "--out", str(smoke["out"] / "work"), "--variants", "baseline", "--lighting", "severe",
               "--steps", "3", "--no-progress")
    assert res.returncode == 2
    assert "settings.json" in res.stderr and "steps" in res.stderr and "Traceback" not in res.stderr


def test_cached_only_without_runs_is_an_error(tmp_path):
    res = _run("--out", str(tmp_path / "empty"), "--cached-only", "--no-progress", timeout=60)
    assert res.returncode == 2
    assert "settings.json missing" in res.stderr and "Traceback" not in res.stderr
