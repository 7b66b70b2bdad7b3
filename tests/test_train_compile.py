"""``device.compile_networks`` / ``device.compile_losses``: the compiled training path gives the
eager path's losses and gradients (fp32 to float rounding, bf16 autocast + channels_last to bf16
rounding), its compile-only rewrites (reflection padding and 3x3 pooling as slices) are the
operations they replace, a compiler failure falls back to eager with one warning, and ``train``
routes the networks through the compiled forwards when asked.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from nets import decoders as D
from pipelines import train as T
from pipelines.objective import CompiledNetworks, TrainModel
from pipelines.train_config import load_train_config
from recon import losses as L

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRAINED = ("af", "depth", "pose")
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=6, seed=11)


def _setup(seq_dir: Path, *extra: str):
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", tiny_train_overrides(seq_dir, *extra, batch_size=2))
    nets = T._init_networks(cfg, T.Dist())
    T._set_trainable(nets, set(TRAINED))
    ds = T.build_train_dataset(cfg)
    return cfg, nets, T._collate([ds[(0, 1)], ds[(0, 3)]])


def _loss_and_grads(model: TrainModel, nets, batch) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    for p in nets.parameters():
        p.grad = None
    losses = model(batch, objective="full", trainable=TRAINED)["losses"]
    losses["total"].backward()
    grads = {f"{n}.{k}": p.grad.clone() for n in TRAINED for k, p in getattr(nets, n).named_parameters()}
    return {k: float(v.detach()) for k, v in losses.items()}, grads


# --------------------------------------------------------------------------- the compile-only rewrites
@pytest.mark.parametrize("shape", [(1, 1, 2, 2), (2, 3, 5, 7), (2, 4, 8, 6)])
def test_slice_padding_and_pooling_are_reflection_padding_and_avg_pool(shape):
    torch.manual_seed(0)
    x = torch.rand(*shape, dtype=torch.float64)
    want = F.pad(x, (1, 1, 1, 1), mode="reflect")
    assert torch.equal(D._reflect_pad1(x), want)
    assert torch.equal(L._reflect_pad1(x), want)
    torch.testing.assert_close(L._box3(want), F.avg_pool2d(want, 3, 1), rtol=0, atol=1e-14)
    y = torch.rand(*shape, dtype=torch.float64)
    torch.testing.assert_close(L._phi_fusable(x, y, 0.85), L._phi(x, y, 0.85), rtol=0, atol=1e-14)


def test_phi_fusable_matches_phi_by_hand_on_a_constant_image():
    """Identical constant images: SSIM loss 0 and L1 0; a constant offset c: mean 0.85 * ssim + 0.15 c
    where SSIM of two constants a, b is (2ab + C1) / (a^2 + b^2 + C1) (variances vanish)."""
    a, b = 0.3, 0.5
    x, y = torch.full((1, 3, 4, 5), a, dtype=torch.float64), torch.full((1, 3, 4, 5), b, dtype=torch.float64)
    ssim = (2 * a * b + L.SSIM_C1) / (a * a + b * b + L.SSIM_C1)
    want = 0.85 * (1 - ssim) / 2 + 0.15 * (b - a)
    torch.testing.assert_close(L._phi_fusable(x, y, 0.85), torch.full((1, 1, 4, 5), want, dtype=torch.float64))
    assert float(L._phi_fusable(x, x, 0.85).abs().max()) == 0.0


# --------------------------------------------------------------------------- compiled == eager
# A cold inductor cache makes this compile of 4 small networks forward + backward take ~4 min on
# 2 cores (256 s measured; 14 s warm), which alone would be half the suite's budget: it runs on request.
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("RECON_COMPILE_TESTS"),
                    reason="set RECON_COMPILE_TESTS=1 (cold compile ~4 min on 2 cores)")
def test_compiled_networks_and_phi_match_eager_losses_and_gradients(seq_dir):
    cfg, nets, batch = _setup(seq_dir)
    compiled = CompiledNetworks(nets)
    phi = L.CompiledPhi()
    eager_l, eager_g = _loss_and_grads(TrainModel(nets, cfg.method, cfg.losses), nets, batch)
    comp_l, comp_g = _loss_and_grads(TrainModel(nets, cfg.method, cfg.losses, phi=phi, compiled=compiled),
                                     nets, batch)
    assert compiled.compiled and phi.compiled, "compilation fell back to eager"
    assert set(comp_l) == set(eager_l) == {"data", "rs", "ax", "es", "total"}
    for k in eager_l:
        assert comp_l[k] == pytest.approx(eager_l[k], rel=1e-5, abs=1e-7), k
    for k in eager_g:
        torch.testing.assert_close(comp_g[k], eager_g[k], rtol=1e-3, atol=1e-6, msg=k)

    # bf16 autocast + channels_last (the fast path): bf16 rounding moves both paths off the fp32
    # result; the compiled one may be no further from it than eager bf16 is (inductor keeps fused
    # intermediates in fp32, so it is usually closer)
    fp32_l, fp32_g = eager_l, eager_g
    nets.to(memory_format=torch.channels_last)

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16)

    fast = dict(autocast=autocast, channels_last=True)
    eager_l, eager_g = _loss_and_grads(TrainModel(nets, cfg.method, cfg.losses, **fast), nets, batch)
    comp_l, comp_g = _loss_and_grads(TrainModel(nets, cfg.method, cfg.losses, phi=phi, compiled=compiled, **fast),
                                     nets, batch)
    assert compiled.compiled
    for k in eager_l:
        assert abs(comp_l[k] - fp32_l[k]) <= 2 * abs(eager_l[k] - fp32_l[k]) + 1e-3 * abs(fp32_l[k]), k

    def flat(grads, n):
        return torch.cat([g.flatten() for k, g in grads.items() if k.startswith(n + ".")])

    for n in TRAINED:
        ref = flat(fp32_g, n)
        err_eager = float((flat(eager_g, n) - ref).norm() / ref.norm())
        err_comp = float((flat(comp_g, n) - ref).norm() / ref.norm())
        print(f"{n}: bf16 gradient error vs fp32, eager {err_eager:.4f}, compiled {err_comp:.4f}")
        assert err_comp <= 1.5 * err_eager + 0.01, (n, err_comp, err_eager)


# --------------------------------------------------------------------------- fallback and wiring
def test_compiler_failure_falls_back_to_eager_with_one_warning(seq_dir):
    cfg, nets, batch = _setup(seq_dir)
    nets.eval()  # BatchNorm statistics frozen: two forwards see the same networks
    compiled = CompiledNetworks(nets)

    def broken(*_):
        raise RuntimeError("no C++ compiler\nsecond line")

    compiled._fns = {n: broken for n in compiled._fns}
    with torch.no_grad():
        eager = TrainModel(nets, cfg.method, cfg.losses)(batch, objective="full", trainable=TRAINED)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model = TrainModel(nets, cfg.method, cfg.losses, compiled=compiled)
            first = model(batch, objective="full", trainable=TRAINED)
            second = model(batch, objective="full", trainable=TRAINED)
    msgs = [str(w.message) for w in caught if "torch.compile of the networks failed" in str(w.message)]
    assert len(msgs) == 1 and "no C++ compiler" in msgs[0] and "second line" not in msgs[0]
    assert not compiled.compiled
    for out in (first, second):
        assert all(torch.equal(eager["losses"][k], v) for k, v in out["losses"].items())


def test_train_runs_the_networks_through_the_compiled_forwards(seq_dir, monkeypatch):
    """``device.compile_networks=true``: every sub-network call of a training step goes through the
    run's one ``CompiledNetworks`` (a recording stand-in here, so no compiler runs); off: none."""
    calls: list[str] = []
    built: list[object] = []

    class Recording(CompiledNetworks):
        def __init__(self, networks):
            built.append(networks)
            self._fns, self.compiled = {}, True

        def __call__(self, name, module, *inputs):
            calls.append(name)
            return module(*inputs)

    monkeypatch.setattr(T, "CompiledNetworks", Recording)
    over = tiny_train_overrides(seq_dir, "stages=[{name: s2, objective: full, train: [depth, pose, af], epochs: 1}]",
                                "checkpoint.every_steps=0", batch_size=2)
    for flag, want in (("false", set()), ("true", {"depth", "pose", "af", "of"})):
        calls.clear()
        cfg = load_train_config(CONFIGS / "af_stagewise.yaml", [*over, f"device.compile_networks={flag}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the untrained frozen OFNet's warning
            result = T.train(cfg, None, stop_after=1)
        assert set(calls) == want, flag
        if want:
            assert built[-1] is result.networks
    assert len(built) == 1
