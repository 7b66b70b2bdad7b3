"""The diagnostics script (``research/scripts/diagnostics.py``) on tiny generated sequences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recon.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    cfg = SynthConfig(lighting="severe", frames=3, width=96, height=80, seed=4)
    return {"severe": generate(cfg, tmp_path_factory.mktemp("inter") / "severe", progress=False, intermediates=True)}


def _diagnostics():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "diagnostics.py"
    spec = importlib.util.spec_from_file_location("recon_diagnostics", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_diagnostics_parabolic_minimum():
    diag = _diagnostics()
    x = np.round(np.arange(-10, 11) * 0.1, 3)
    best, edge = diag._argmin_refined(x, 3.0 * (x - 0.237) ** 2 + 1.0)
    assert abs(best - 0.237) < 1e-9 and not edge
    assert diag._argmin_refined(x, x) == (-1.0, True)


def test_diagnostics_pose_sweep_finds_the_gt_pose(seqs):
    """With the whole GT brightness change removed, the data term over perturbed poses is
    lowest at the GT pose (offset 0) on every axis, and the stored GT pair reads consistently."""
    import torch

    diag = _diagnostics()
    diag.T_OFFSETS_MM = diag.R_OFFSETS_DEG = np.round(np.arange(-4, 5) * 0.1, 3)  # a shorter sweep: test time
    gt = diag.read_pairs(seqs["severe"])
    one = {k: (v[:1] if isinstance(v, torch.Tensor) else v[:1]) for k, v in gt.items()}
    refined = diag.refined_targets({"gt_full": (-one["brightness"], one["visible"]),
                                    "none": (torch.zeros_like(one["target"]), one["visible"])}, one)
    sweep = diag.pose_sweep(one, refined, ("gt_full", "none"))
    assert np.abs(sweep["gt_full"]["translation_mm"]).max() < 0.05
    assert np.abs(sweep["gt_full"]["rotation_deg"]).max() < 0.05
    assert (sweep["gt_full"]["rise"] > 0).all() and not sweep["none"]["at_edge"].any()
