"""Table 7's schedules: per-step trainable sets and train/eval modes, the alternating schedule's
OF-step objective (the reference end-to-end trainer's ``compute_losses_0``), optimiser options.

Tiny sizes throughout (64x64 frames, width 0.25 networks, 1 thread).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from pipelines import train as T
from pipelines.objective import TrainModel
from pipelines.train_config import load_train_config, stage_plans
from recon.errors import ReconError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=6, seed=3)


def tiny(seq_dir: Path, *extra: str) -> list[str]:
    return tiny_train_overrides(seq_dir, *extra, batch_size=1)


# --------------------------------------------------------------------------- the new loss term
def test_edge_aware_flow_smoothness_hand_computed():
    from recon.losses import edge_aware_flow_smoothness

    flow = torch.zeros(1, 2, 2, 3)
    flow[:, 0] = torch.tensor([0.0, 1.0, 3.0])  # du; dv = 0
    image = torch.tensor([0.0, 0.0, 2.0]).view(1, 1, 1, 3).expand(1, 3, 2, 3)
    # |d_x flow| channel mean [.5, 1], image gradient [0, 2] -> weights [1, e^-2]; d_y = 0; scale 1 halves
    expected = (0.5 + math.exp(-2.0)) / 2 / 2
    assert edge_aware_flow_smoothness(flow, image, 1).item() == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError):
        edge_aware_flow_smoothness(flow[:, :1], image)


# --------------------------------------------------------------------------- OF-step objective
H = W = 16


def _warp(img, flow):
    """img sampled bilinearly at (u + du, v + dv), border padding, corners aligned."""
    h, w = flow.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    x = (u + flow[:, 0]) / (w - 1) * 2 - 1
    y = (v + flow[:, 1]) / (h - 1) * 2 - 1
    return F.grid_sample(img, torch.stack([x, y], -1), mode="bilinear", padding_mode="border", align_corners=True)


def _up(x):
    return x if x.shape[-1] == W else F.interpolate(x, size=(H, W), mode="bilinear", align_corners=True)


def _pool(x, s):
    return x if s == 0 else F.avg_pool2d(x, 2**s)


def _phi(x, y):
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sx = F.avg_pool2d(xp * xp, 3, 1) - mx**2
    sy = F.avg_pool2d(yp * yp, 3, 1) - my**2
    sxy = F.avg_pool2d(xp * yp, 3, 1) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ssim = ((1 - (2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sx + sy + c2))) / 2).clamp(0, 1)
    return 0.85 * ssim.mean(1, keepdim=True) + 0.15 * (x - y).abs().mean(1, keepdim=True)


def _smooth(f, img):
    gx = (img[..., :, :-1] - img[..., :, 1:]).abs().mean(1, keepdim=True)
    gy = (img[..., :-1, :] - img[..., 1:, :]).abs().mean(1, keepdim=True)
    return ((f[..., :, :-1] - f[..., :, 1:]).abs() * torch.exp(-gx)).mean() \
        + ((f[..., :-1, :] - f[..., 1:, :]).abs() * torch.exp(-gy)).mean()


def test_of_step_objective_is_the_reference_compute_losses_0():
    """The alternating schedule's OF step against the reference's OF objective restated with plain
    torch ops: per scale, mean over the two sources of Sum(V Phi(reg_s, refined_s.detach())) / Sum V
    + 1e-3 x mean over sources of the edge-aware smoothness of flow_s against the target at scale s
    / 2^s; mean over scales. V by hand: a backward flow of +1 px leaves the first column (row)
    unreached. Values and the gradients reaching the flows must agree; AFNet gets none."""
    from nets.outputs import FlowOutput
    from recon.training.batch import Batch
    from recon.losses import LossWeights

    g = torch.Generator().manual_seed(0)
    tgt = 0.1 + 0.8 * torch.rand(1, 3, H, W, generator=g)
    srcs = {-1: 0.1 + 0.8 * torch.rand(1, 3, H, W, generator=g), 1: 0.1 + 0.8 * torch.rand(1, 3, H, W, generator=g)}
    aug = {o: 0.9 * im + 0.05 for o, im in {0: tgt, **srcs}.items()}  # what the networks see
    fwd = {o: [(1.5 * torch.randn(1, 2, H >> s, W >> s, generator=g)).requires_grad_() for s in range(4)] for o in srcs}
    bwd = {o: torch.zeros(1, 2, H, W) for o in srcs}
    bwd[-1][:, 0] = 1.0  # du = +1: nothing lands on column 0
    bwd[1][:, 1] = 1.0  # dv = +1: nothing lands on row 0
    V = {o: torch.ones(1, 1, H, W) for o in srcs}
    V[-1][..., :, 0] = 0
    V[1][..., 0, :] = 0

    class FixedOF(nn.Module):
        def forward(self, a, b):
            for o in srcs:
                if torch.equal(a, aug[o]) and torch.equal(b, aug[0]):
                    return FlowOutput(fwd[o])
                if torch.equal(a, aug[0]) and torch.equal(b, aug[o]):
                    return FlowOutput([bwd[o]] + [torch.zeros(1, 2, H >> s, W >> s) for s in (1, 2, 3)])
            raise AssertionError("OFNet must get the augmented [source, target] or [target, source]")

    class FixedAF(nn.Module):  # C_s = gain tanh(pooled (input - target)): depends on its input
        def __init__(self):
            super().__init__()
            self.gain = nn.Parameter(torch.tensor(0.3))

        def forward(self, reg, t):
            assert torch.equal(t, tgt), "AFNet gets the raw target"
            return FlowOutput([self.gain * torch.tanh(_pool(reg - t, s)) for s in range(4)])

    af = FixedAF()
    batch = Batch(images={0: tgt, **srcs}, images_aug=aug, K=torch.eye(3).view(1, 1, 3, 3))
    method = SimpleNamespace(use_af=True, use_cm=True, use_visibility=True, brightness="none")
    model = TrainModel(SimpleNamespace(of=FixedOF(), af=af), method, LossWeights())
    got = model(batch, objective="flow_refined", trainable=("of",))["losses"]

    # the reference's compute_losses_0, restated
    total = 0.0
    for s in range(4):
        photo = smooth = 0.0
        for o, src in srcs.items():
            with torch.no_grad():
                C = 0.3 * torch.tanh(_pool(_warp(src, _up(fwd[o][0])) - tgt, s))
                refined = (tgt + _up(C) * V[o]).clamp(0, 1)
            photo = photo + (_phi(_warp(src, _up(fwd[o][s])), refined) * V[o]).sum() / V[o].sum()
            smooth = smooth + _smooth(fwd[o][s], _pool(tgt, s))
        total = total + photo / 2 + 1e-3 * (smooth / 2) / 2**s
    total = total / 4

    assert set(got) == {"of_data", "of_es", "total"}
    assert got["total"].item() == pytest.approx(total.item(), rel=1e-5)
    leaves = [f for o in srcs for f in fwd[o]]
    want = torch.autograd.grad(total, leaves)
    have = torch.autograd.grad(got["total"], leaves, retain_graph=True)
    for a, b in zip(have, want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-8)
    got["total"].backward()
    assert af.gain.grad is None  # the refined target is a fixed goal: no gradient to AFNet


# --------------------------------------------------------------------------- modes and gradients per step
# schedule -> per stage, per step: (networks updated, networks run), from Table 7 and the
# reference's trainers (written by hand, not read from the code)
ALL = {"depth", "pose", "af", "of"}
DPA = {"depth", "pose", "af"}
SCHEDULES = {
    "af_stagewise.yaml": [[({"of"}, {"of"})], [(DPA, ALL)]],
    "stagewise_of_dagger.yaml": [[({"of", "af"}, {"of", "af"})], [(DPA, ALL)]],
    "joint.yaml": [[(ALL, ALL)]],
    "alternating.yaml": [[({"of"}, {"of", "af"}), (DPA, ALL)]],
    "finetune_joint.yaml": [[({"of"}, {"of"})], [(DPA, ALL)], [(ALL, ALL)]],
    "finetune_alternating.yaml": [[({"of"}, {"of"})], [(DPA, ALL)], [({"of"}, {"of", "af"}), (DPA, ALL)]],
}


class StepRecorder:
    """Forward pre-hooks on every network (mode, autograd, requires_grad per call) and an
    optimiser step pre-hook closing each step with the networks that hold gradients."""

    def __init__(self, nets):
        self.nets, self.calls, self.steps = nets, [], []
        for name, module in nets.present().items():
            module.register_forward_pre_hook(lambda m, args, name=name: self.calls.append(
                (name, m.training, torch.is_grad_enabled(), any(p.requires_grad for p in m.parameters()))))

    def watch(self, optimizers: dict) -> None:
        for opt in optimizers.values():
            opt.register_step_pre_hook(lambda *_: self._close())

    def _close(self) -> None:
        grads = {n for n, m in self.nets.present().items() if any(p.grad is not None for p in m.parameters())}
        self.steps.append((self.calls, grads))
        self.calls = []


def _batch(cfg):
    ds = T.build_train_dataset(cfg)
    return T._collate([ds[(0, 1)]])


def test_every_step_of_every_schedule_trains_only_its_networks(seq_dir):
    """In each step, the networks it updates run in train mode and get gradients; every other
    network that runs is in eval mode, under no_grad, with requires_grad off, and gets none."""
    for name, stages in SCHEDULES.items():
        cfg = load_train_config(CONFIGS / name, tiny(seq_dir))
        batch = _batch(cfg)
        nets = T._init_networks(cfg, T.Dist())
        rec = StepRecorder(nets)
        assert len(cfg.stages) == len(stages), name
        for plan, expected in zip(stage_plans(cfg), stages):
            T._set_trainable(nets, set(plan.train))
            model = TrainModel(nets, plan.method, cfg.losses)
            optimizers, _ = T.make_optimizers(plan, nets)
            rec.watch(optimizers)
            rec.steps = []
            scaler = torch.amp.GradScaler("cpu", enabled=False)
            T.train_iteration(model, batch, plan, optimizers, scaler)
            assert len(rec.steps) == len(expected), (name, plan.name)
            for (calls, grads), (train, run) in zip(rec.steps, expected):
                where = (name, plan.name, sorted(train))
                assert {c[0] for c in calls} == run, where
                assert {c[0] for c in calls if c[1]} == train, where
                frozen = [c for c in calls if c[0] not in train]
                assert not any(c[1] or c[2] or c[3] for c in frozen), where  # eval, no_grad, requires_grad off
                assert grads == train, where


def test_alternating_run_logs_both_steps_and_updates_all_networks(seq_dir):
    cfg = load_train_config(CONFIGS / "alternating.yaml", tiny(seq_dir, "stages.0.max_steps=1"))
    init = T._init_networks(cfg, T.Dist())
    res = T.train(cfg, None)
    assert {"of_step/of_data", "of_step/of_es", "of_step/total", "data", "ax", "rs", "es", "total"} \
        <= set(res.last_losses)
    for name in sorted(ALL):
        before = dict(getattr(init, name).named_parameters())
        assert any(not torch.equal(before[k], v) for k, v in getattr(res.networks, name).named_parameters()), name


# --------------------------------------------------------------------------- optimiser options
def test_optimiser_betas_and_per_network_learning_rates(seq_dir):
    cfg = load_train_config(CONFIGS / "alternating.yaml", tiny(seq_dir, "optim.lr=5e-4"))
    nets = T._init_networks(cfg, T.Dist())
    opts, _ = T.make_optimizers(stage_plans(cfg)[0], nets)
    assert set(opts) == {"of", "dpa"}
    (of_group,) = opts["of"].param_groups  # the reference's fixed OFNet rate, whatever optim.lr says
    assert (of_group["lr"], of_group["betas"]) == (1e-4, (0.9, 0.999))
    assert {id(p) for p in of_group["params"]} == {id(p) for p in nets.of.parameters()}
    (dpa_group,) = opts["dpa"].param_groups
    assert dpa_group["lr"] == 5e-4
    assert {id(p) for p in dpa_group["params"]} == {id(p) for m in (nets.depth, nets.pose, nets.af)
                                                     for p in m.parameters()}

    joint = load_train_config(CONFIGS / "joint.yaml", tiny(seq_dir, "optim.network_lr={of: 2e-5}"))
    (main,) = T.make_optimizers(stage_plans(joint)[0], T._init_networks(joint, T.Dist()))[0].values()
    assert [g["lr"] for g in main.param_groups] == [1e-4, 2e-5] and main.param_groups[0]["betas"] == (0.9, 0.99)

    paper = load_train_config(CONFIGS / "af_stagewise.yaml")  # the paper's values stay the default
    assert (paper.optim.betas, paper.optim.network_lr) == ([0.9, 0.99], {})
    for bad, match in (("optim.network_lr={foo: 1e-4}", "unknown network 'foo'"),
                       ("optim.network_lr={of: -1}", "network_lr.of must be a positive"),
                       ("optim.betas=[0.9]", "optim.betas must be two numbers")):
        with pytest.raises(ReconError, match=match):
            load_train_config(CONFIGS / "alternating.yaml", [bad])
    with pytest.raises(ReconError, match="update=alternating alternates"):
        load_train_config(None, ["stages=[{name: a, objective: flow, train: [of, af], update: alternating}]"])


# --------------------------------------------------------------------------- the stage plans
def test_stage_plans_are_frozen_and_say_what_each_stage_does(seq_dir):
    """Hand-written from the presets' YAML and Table 7: networks, objectives, step keys, DDP's
    unused-parameter search, the frozen-OFNet warning, length (epochs x batches, capped)."""
    import dataclasses

    from pipelines.train_config import Step

    s1, s2 = stage_plans(load_train_config(CONFIGS / "af_stagewise.yaml", tiny(seq_dir, "stages.1.max_steps=7")))
    assert (s1.index, s1.objective, s1.train, s1.steps) == (0, "flow", ("of",), (Step("main", "flow", ("of",)),))
    assert (s2.index, s2.objective, set(s2.train)) == (1, "full", {"depth", "pose", "af"})
    assert not s1.find_unused_parameters and not s2.find_unused_parameters
    assert not s2.frozen_untrained_of  # stage 1 trained OFNet
    assert (s1.total_steps(3), s2.total_steps(3), s2.total_steps(100)) == (60, 7, 7)  # 20 epochs x 3
    (alt,) = stage_plans(load_train_config(CONFIGS / "alternating.yaml", tiny(seq_dir)))
    assert [(s.key, s.objective, set(s.train)) for s in alt.steps] == [
        ("of", "flow_refined", {"of"}), ("dpa", "full", {"depth", "pose", "af"})]
    assert alt.find_unused_parameters and alt.optim.network_lr == {"of": 1e-4}
    (joint,) = stage_plans(load_train_config(CONFIGS / "joint.yaml", tiny(seq_dir)))
    assert joint.find_unused_parameters and len(joint.steps) == 1  # OFNet's coarse heads get no gradient
    (frozen,) = stage_plans(load_train_config(CONFIGS / "stage2.yaml", tiny(seq_dir)))
    assert frozen.frozen_untrained_of
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", tiny(seq_dir))
    plan = stage_plans(cfg)[1]
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.method = cfg.method
    assert plan.method == cfg.method and plan.method is not cfg.method  # a copy: the run's config stays its own


def test_step_param_groups_follow_network_lr():
    from pipelines.train_config import OptimConfig, Step, step_param_groups

    step = Step("main", "full", ("depth", "of", "pose"))
    assert step_param_groups(OptimConfig(lr=1e-3), step) == [(1e-3, ("depth", "of", "pose"))]
    assert step_param_groups(OptimConfig(lr=1e-3, network_lr={"of": 2e-5}), step) == [
        (1e-3, ("depth", "pose")), (2e-5, ("of",))]


def test_a_non_finite_step_updates_nothing(seq_dir):
    """``train_step`` with a NaN total returns NaN and leaves every parameter as it was, with no
    gradient (the forward pass in train mode still moves BatchNorm statistics; the run stops)."""
    cfg = load_train_config(CONFIGS / "baseline.yaml", tiny(seq_dir))
    (plan,) = stage_plans(cfg)
    nets = T._init_networks(cfg, T.Dist())
    optimizers, _ = T.make_optimizers(plan, nets)

    class Poisoned(TrainModel):
        def forward(self, *a, **k):
            out = super().forward(*a, **k)
            out["losses"]["total"] = out["losses"]["total"] * float("nan")
            return out

    before = {k: v.detach().clone() for k, v in nets.named_parameters()}
    r = T.train_step(Poisoned(nets, plan.method, cfg.losses), _batch(cfg), plan.steps[0], optimizers["main"],
                     torch.amp.GradScaler("cpu", enabled=False))
    assert math.isnan(r.value)
    assert all(torch.equal(before[k], v) for k, v in nets.named_parameters())
    assert all(p.grad is None for p in nets.parameters())
