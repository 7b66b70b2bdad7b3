"""Predictor's paths: fp32 runs the inference copy (BatchNorm folded, channels_last, scale-0 head
only) with the networks' own outputs up to rounding; compile=... gives the eager path's outputs,
and a compiler failure falls back to eager with one warning."""

import warnings

import numpy as np
import pytest
import torch

import recon.inference as inference
from nets import NetConfig, Networks
from recon.errors import ReconError
from recon.inference import Predictor


def _nets(seed: int) -> Networks:
    torch.manual_seed(seed)
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False)).eval()
    with torch.no_grad():  # non-trivial BatchNorm statistics, so folding/freezing has work to do
        for m in nets.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    return nets


def test_fp32_predictor_gives_the_networks_outputs():
    from recon.geometry import disp_to_depth, pose_vec_to_matrix

    nets = _nets(0)
    x, y = torch.rand(3, 3, 64, 96), torch.rand(3, 3, 64, 96)
    p = Predictor(nets, "cpu", "fp32", batch_size=2)
    with torch.no_grad():
        disp = nets.depth(x).disp[0]
        pose = nets.pose(x, y)
    torch.testing.assert_close(p.disparity(x), disp, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(p.depth(x), disp_to_depth(disp)[1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(p.relative_poses(x, y), pose_vec_to_matrix(pose.axis_angle.double(), pose.translation.double()),
                               rtol=1e-5, atol=1e-6)
    # a copy: the networks themselves stay as they are (training them later is not affected)
    assert p._nets["depth"] is not nets.depth and any(isinstance(m, torch.nn.BatchNorm2d) for m in nets.depth.modules())


@pytest.mark.slow  # the first torch.compile in a process takes ~30-50 s on 2 cores
def test_compiled_matches_eager_and_keeps_each_networks_weights():
    torch.manual_seed(0)
    x, y = torch.rand(3, 3, 64, 96), torch.rand(3, 3, 64, 96)
    depths = []
    for seed in (1, 2):  # two networks of one architecture in one process: no graph may leak weights
        nets = _nets(seed)
        eager = Predictor(nets, "cpu", "fp32", batch_size=2)
        comp = Predictor(nets, "cpu", "fp32", batch_size=2, compile=True)
        d_comp, d_eager = comp.disparity(x), eager.disparity(x)  # 3 images: one full batch + a partial one
        assert comp.compile_error is None and "depth" in comp._compiled
        torch.testing.assert_close(d_comp, d_eager, atol=2e-5, rtol=1e-4)
        p_comp, p_eager = comp.relative_poses(x, y), eager.relative_poses(x, y)
        assert "pose" in comp._compiled
        torch.testing.assert_close(p_comp, p_eager, atol=1e-6, rtol=1e-4)
        depths.append(d_comp)
    assert (depths[0] - depths[1]).abs().max() > 1e-3  # the two networks really differ

    # the reduced-precision fast copy compiled: same as its eager run up to bf16 rounding
    nets = _nets(1)
    with torch.no_grad():
        nets.depth.decoder.heads[0].bias.fill_(-6.9)  # small disparity, as trained models give
    eager = Predictor(nets, "cpu", "bf16", batch_size=3)
    comp = Predictor(nets, "cpu", "bf16", batch_size=3, compile=True)
    d_comp, d_eager = comp.depth(x), eager.depth(x)
    assert comp.compile_error is None and "depth" in comp._compiled
    assert float(((d_comp - d_eager).abs() / d_eager).mean()) < 2e-3


def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch):
    def broken(outputs):
        def run(*x):
            raise RuntimeError("no C++ compiler here\nsecond line")
        return run

    monkeypatch.setattr(inference, "compile_outputs", broken)
    nets = _nets(3)
    x = torch.rand(2, 3, 64, 96)
    eager = Predictor(nets, "cpu", "fp32", batch_size=2)
    comp = Predictor(nets, "cpu", "fp32", batch_size=2, compile=True)
    with pytest.warns(RuntimeWarning, match="torch.compile failed.*no C\\+\\+ compiler"):
        d = comp.disparity(x)
    assert comp.compile_error == "RuntimeError: no C++ compiler here"
    torch.testing.assert_close(d, eager.disparity(x), atol=0, rtol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        torch.testing.assert_close(comp.relative_poses(x, x.flip(0)), eager.relative_poses(x, x.flip(0)), atol=0, rtol=0)


def test_compile_option_values():
    nets = _nets(4)
    assert Predictor(nets, "cpu", "fp32").compile is False  # the default stays eager
    assert Predictor(nets, "cpu", "fp32", compile="auto").compile is False  # auto: only the CPU bf16 path
    assert Predictor(nets, "cpu", "bf16", compile="auto").compile is True
    assert Predictor(nets, "cpu", "fp32", compile=True).compile is True
    with pytest.raises(ReconError, match="compile 'yes'"):
        Predictor(nets, "cpu", "fp32", compile="yes")


def test_run_compile_flag_reaches_the_predictor_and_the_summary(monkeypatch, tmp_path):
    """``recon run --compile``: full batches go through ``compile_outputs`` (here an identity
    "compiler" that takes a known time), the summary reports the compiling time, and the outputs
    agree with the eager run's."""
    import json
    import time

    from recon.checkpoints import save_checkpoint
    from recon.cli import main
    from recon.synth import SynthConfig, generate

    calls = []

    def identity(outputs):
        def run(*x):
            calls.append(tuple(x[0].shape))
            if len(calls) == 1:
                time.sleep(0.3)
            return outputs(*x)
        return run

    monkeypatch.setattr(inference, "compile_outputs", identity)
    generate(SynthConfig(frames=6, width=96, height=64, seed=3), tmp_path / "synthetic" / "c", progress=False)
    ckpt = save_checkpoint(tmp_path / "tiny.ckpt", _nets(5), {"data": {"width": 96, "height": 64}})
    outs = {}
    for name, extra in (("eager", []), ("compiled", ["--compile"])):
        outs[name] = tmp_path / name
        assert main(["run", "--sequence", "synthetic/c", "--data-root", str(tmp_path), "--weights", str(ckpt),
                     "--out", str(outs[name]), "--precision", "fp32", "--batch-size", "3", "--no-progress",
                     "--no-recording", "--tracking", "none", *extra]) == 0
    s = json.loads((outs["compiled"] / "summary.json").read_text())
    assert calls and all(shape[0] == 3 for shape in calls)  # only full batches
    assert s["compile"]["error"] is None and 0.3 <= s["compile"]["seconds"] < 30
    assert json.loads((outs["eager"] / "summary.json").read_text())["compile"] == {}
    a = np.load(outs["eager"] / "depth.npz")["depth"]
    b = np.load(outs["compiled"] / "depth.npz")["depth"]
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
