"""Weight casts under autocast (``pipelines.objective``): one ``autocast_cache_scope`` per forward and
kept low-precision copies of frozen networks' weights give the values of the old path, a fresh
``torch.autocast`` per network call, while casting each weight once per forward (trainable) or
once per weight update (frozen). fp32 is unchanged bit for bit.

The reference here is ``PerCallAutocast``: the training model's network runner as it was before
the change, written out again in this file (fresh autocast region per call, no kept copies).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from pipelines import train as T
from pipelines.objective import TrainModel, autocast_cache_scope
from pipelines.train_config import load_train_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TRAINED = ("af", "depth", "pose")
torch.set_num_threads(1)


def bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


class PerCallAutocast(TrainModel):
    """The old runner: a fresh autocast region per network call, no scope, no kept copies."""

    def _cast_scope(self):
        return contextlib.nullcontext()

    def _net(self, name, grad, *inputs):
        module = getattr(self.networks, name)
        if self.channels_last:
            inputs = tuple(x.contiguous(memory_format=torch.channels_last) for x in inputs)
        ctx = self._autocast() if self._autocast is not None else contextlib.nullcontext()
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()), ctx:
            out = module(*inputs)
        return out.to(torch.float32)


class CountWeightCasts(TorchDispatchMode):
    """Counts ``_to_copy`` calls whose input is one of ``weights`` (a name -> tensor dict)."""

    def __init__(self, weights: dict[str, torch.Tensor]):
        super().__init__()
        self.by_ptr = {p.data_ptr(): n for n, p in weights.items()}
        self.counts = {n: 0 for n in weights}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._to_copy.default and isinstance(args[0], torch.Tensor):
            name = self.by_ptr.get(args[0].data_ptr())
            if name is not None and args[0].dtype == torch.float32:
                self.counts[name] += 1
        return func(*args, **(kwargs or {}))


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=6, seed=5)


def _setup(seq_dir: Path, channels_last: bool):
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", tiny_train_overrides(seq_dir, batch_size=2))
    nets = T._init_networks(cfg, T.Dist())
    T._set_trainable(nets, set(TRAINED))  # OFNet frozen, as in stage two
    if channels_last:
        nets.to(memory_format=torch.channels_last)
    ds = T.build_train_dataset(cfg)
    return cfg, nets, T._collate([ds[(0, 1)], ds[(0, 3)]])


def _loss_and_grads(model, nets, batch, trained=TRAINED, objective="full"):
    for p in nets.parameters():
        p.grad = None
    losses = model(batch, objective=objective, trainable=trained)["losses"]
    losses["total"].backward()
    grads = {f"{n}.{k}": p.grad.clone() for n in trained for k, p in getattr(nets, n).named_parameters()}
    return {k: float(v.detach()) for k, v in losses.items()}, grads


def _flat(grads, net):
    return torch.cat([g.flatten() for k, g in grads.items() if k.startswith(net + ".")])


def test_fp32_step_is_bit_identical_to_the_per_call_path(seq_dir):
    cfg, nets, batch = _setup(seq_dir, channels_last=False)
    old_l, old_g = _loss_and_grads(PerCallAutocast(nets, cfg.method, cfg.losses), nets, batch)
    # train.py hands a nullcontext factory for fp32; the benchmark passes None: both unchanged
    for autocast in (None, contextlib.nullcontext):
        new_l, new_g = _loss_and_grads(TrainModel(nets, cfg.method, cfg.losses, autocast=autocast), nets, batch)
        assert new_l == old_l
        for k in old_g:
            assert torch.equal(new_g[k], old_g[k]), k


def test_bf16_step_matches_the_per_call_path(seq_dir):
    cfg, nets, batch = _setup(seq_dir, channels_last=True)
    fast = dict(autocast=bf16, channels_last=True)
    fp32_l, fp32_g = _loss_and_grads(PerCallAutocast(nets, cfg.method, cfg.losses, channels_last=True), nets, batch)
    old_l, old_g = _loss_and_grads(PerCallAutocast(nets, cfg.method, cfg.losses, **fast), nets, batch)
    model = TrainModel(nets, cfg.method, cfg.losses, **fast)
    for _ in range(2):  # the second step runs on the kept OFNet copy
        new_l, new_g = _loss_and_grads(model, nets, batch)
        # the forward makes the same casts: losses are equal, not just close
        assert new_l == old_l
        assert old_l != fp32_l  # the comparison is in bf16 at all
        # DepthNet runs once: its gradients are the same; PoseNet and AFNet run once per source
        # and sum the two calls' bf16 weight gradients before the cast back (one bf16 rounding)
        for k in old_g:
            if k.startswith("depth."):
                assert torch.equal(new_g[k], old_g[k]), k
        for n in TRAINED:
            ref, old, new = _flat(fp32_g, n), _flat(old_g, n), _flat(new_g, n)
            assert float((new - old).norm() / old.norm()) <= 2**-7, n
            err_old, err_new = float((old - ref).norm() / ref.norm()), float((new - ref).norm() / ref.norm())
            assert err_new <= 1.2 * err_old + 2**-8, (n, err_new, err_old)


def test_frozen_ofnet_output_is_bit_identical_and_follows_weight_updates(seq_dir):
    cfg, nets, batch = _setup(seq_dir, channels_last=True)
    old = PerCallAutocast(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)
    new = TrainModel(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)
    a, b = batch.images_aug[-1], batch.images_aug[0]

    def same():
        with torch.no_grad():
            want, got = old._net("of", False, a, b).flow, new._net("of", False, a, b).flow
        return all(torch.equal(w, g) for w, g in zip(want, got))

    assert same()
    with torch.no_grad():  # an in-place update (an optimiser step of another stage, a load)
        for p in nets.of.parameters():
            p.mul_(1.5)
    assert same()
    nets.of.load_state_dict({k: v * 0.5 for k, v in nets.of.state_dict().items()})
    assert same()


def test_a_trainable_ofnet_gets_gradients_not_the_kept_copy(seq_dir):
    """Stage one trains OFNet: its weights go through autocast (cache), and the gradients match
    the per-call path to bf16 rounding; a copy kept while it was frozen is not used."""
    cfg, nets, batch = _setup(seq_dir, channels_last=True)
    new = TrainModel(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)
    with torch.no_grad():
        new(batch, objective="full", trainable=TRAINED)  # builds the frozen OFNet copy
    T._set_trainable(nets, {"of"})
    old = PerCallAutocast(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)
    old_l, old_g = _loss_and_grads(old, nets, batch, trained=("of",), objective="flow")
    new_l, new_g = _loss_and_grads(new, nets, batch, trained=("of",), objective="flow")
    assert new_l == old_l
    o, n = _flat(old_g, "of"), _flat(new_g, "of")
    assert float(o.norm()) > 0 and float((n - o).norm() / o.norm()) <= 2**-7


def test_each_weight_is_cast_once_per_step(seq_dir):
    cfg, nets, batch = _setup(seq_dir, channels_last=True)
    weights = {f"{n}.conv1": getattr(nets, n).encoder.conv1.weight for n in ("depth", "pose", "af", "of")}

    def casts(model):
        model(batch, objective="full", trainable=TRAINED)  # warm: the kept OFNet copy is built here
        with CountWeightCasts(weights) as mode:
            model(batch, objective="full", trainable=TRAINED)["losses"]["total"].backward()
        return {k.split(".")[0]: v for k, v in mode.counts.items()}

    # forward casts per step: depth 1 call, pose / af 2 (one per source), OFNet 4 (2 forward + 2 backward flows)
    assert casts(PerCallAutocast(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)) == \
        {"depth": 1, "pose": 2, "af": 2, "of": 4}
    assert casts(TrainModel(nets, cfg.method, cfg.losses, autocast=bf16, channels_last=True)) == \
        {"depth": 1, "pose": 1, "af": 1, "of": 0}


def test_cache_scope_keeps_casts_until_it_ends_and_leaves_autocast_off():
    conv = torch.nn.Conv2d(3, 4, 3)
    x = torch.rand(1, 3, 8, 8)
    with CountWeightCasts({"w": conv.weight}) as mode:
        with autocast_cache_scope():
            assert not torch.is_autocast_enabled("cpu")
            for _ in range(3):
                with bf16():
                    conv(x)
            assert torch.is_autocast_enabled("cpu") is False
        with bf16():  # the scope ended: the cache is gone
            conv(x)
    assert mode.counts["w"] == 2
