"""Training: stage freezing, ablation switches, resume, NaN stop, DDP, CLI errors.

Tiny sizes throughout (64x64 frames, width 0.25 networks, 1 thread) so the file stays fast on a
shared 2-core machine.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from data_fixtures import tiny_train_overrides, tiny_train_sequence
from pipelines import train as T
from pipelines.objective import TrainModel, match_mean_std
from pipelines.train_config import load_train_config, stage_plans
from recon.errors import ReconError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    return tiny_train_sequence(tmp_path_factory, frames=10, seed=3)


def tiny(seq_dir: Path, *extra: str) -> list[str]:
    return tiny_train_overrides(seq_dir, *extra, batch_size=2)


def params(module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.named_parameters()}


def changed(before: dict, module) -> bool:
    return any(not torch.equal(before[k], v.detach()) for k, v in module.named_parameters())


# --------------------------------------------------------------------------- stages freeze what they should
def test_stage2_keeps_ofnet_fixed_and_gradient_free(seq_dir):
    cfg = load_train_config(CONFIGS / "stage2.yaml", tiny(seq_dir, "stages.0.max_steps=2"))
    init = T._init_networks(cfg, T.Dist())  # the same seeded initialisation train() starts from
    before = {n: params(m) for n, m in init.present().items()}
    with pytest.warns(UserWarning, match="frozen OFNet that no earlier stage trained"):
        res = T.train(cfg, None)
    nets = res.networks
    assert not changed(before["of"], nets.of)
    assert all(p.grad is None for p in nets.of.parameters())
    for name in ("depth", "pose", "af"):
        assert changed(before[name], getattr(nets, name)), name
    # frozen BatchNorm statistics too (eval mode during the stage)
    assert all(torch.equal(a, b) for a, b in zip(init.of.buffers(), nets.of.buffers()))


def test_stage1_changes_only_ofnet(seq_dir):
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", tiny(seq_dir, "stages=[{name: s1, objective: flow, train: [of], epochs: 1, max_steps: 2}]"))
    init = T._init_networks(cfg, T.Dist())
    before = {n: params(m) for n, m in init.present().items()}
    nets = T.train(cfg, None).networks
    assert changed(before["of"], nets.of)
    for name in ("depth", "pose"):
        assert not changed(before[name], getattr(nets, name)), name
        assert all(p.grad is None for p in getattr(nets, name).parameters())


BASELINE_SWITCHES = "{use_af: false, use_cm: false, use_visibility: false, use_rs: false, use_ax: false}"


def test_stage_method_override_runs_a_baseline_warm_up(seq_dir):
    """A stage with its own method switches (the demo's warm-up): only the data term and L_es are
    computed, AFNet and OFNet are neither run nor changed; the next stage is back to the full method."""
    stages = ("stages=[{name: warmup, objective: full, train: [depth, pose], epochs: 1, max_steps: 2, method: "
              + BASELINE_SWITCHES + "}, {name: s2, objective: full, train: [depth, pose, af], epochs: 1, max_steps: 1}]")
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", tiny(seq_dir, stages, "init.weights=null"))
    warmup, s2 = stage_plans(cfg)
    assert cfg.method.use_af and not warmup.method.use_af
    assert s2.method == cfg.method
    init = T._init_networks(cfg, T.Dist())
    before = {n: params(m) for n, m in init.present().items()}
    res = T.train(cfg, None, stop_after=2)  # the end of the warm-up
    assert set(res.last_losses) == {"data", "es", "total"}
    assert not changed(before["af"], res.networks.af) and not changed(before["of"], res.networks.of)
    assert all(p.grad is None for p in res.networks.af.parameters())
    assert changed(before["depth"], res.networks.depth) and changed(before["pose"], res.networks.pose)
    with pytest.raises(ReconError, match="unknown config key 'stages\\[w\\].method.use_foo'"):
        load_train_config(CONFIGS / "af_stagewise.yaml",
                          ["stages=[{name: w, objective: full, train: [depth, pose], method: {use_foo: true}}]"])
    with pytest.raises(ReconError, match="in stage 'w'"):
        load_train_config(CONFIGS / "af_stagewise.yaml",
                          ["stages=[{name: w, objective: full, train: [depth, pose], method: {use_cm: false}}]"])


# --------------------------------------------------------------------------- ablation switches
def _tiny_batch(seq_dir):
    cfg = load_train_config(None, tiny(seq_dir))
    ds = T.build_train_dataset(cfg)
    return T._collate([ds[(0, 0)], ds[(0, 3)]])


# config -> (loss terms, networks whose parameters get gradients) in its last stage, from the
# paper's Table 5 / 6 / 7 rows (written by hand, not read from the code).
EXPECTED = {
    "baseline.yaml": ({"data", "es"}, {"depth", "pose"}),
    "am_only.yaml": ({"data", "es"}, {"depth", "pose", "af"}),
    "am_cm.yaml": ({"data", "es"}, {"depth", "pose", "af"}),
    "am_cm_rs.yaml": ({"data", "es", "rs"}, {"depth", "pose", "af"}),
    "am_cm_ax.yaml": ({"data", "es", "ax"}, {"depth", "pose", "af"}),
    "full.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af"}),
    "af_stagewise.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af"}),
    "no_es.yaml": ({"data", "rs", "ax"}, {"depth", "pose", "af"}),
    "no_visibility.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af"}),
    "d3vo_affine.yaml": ({"data", "es"}, {"depth", "pose", "affine"}),
    "endosfm_affine.yaml": ({"data", "es"}, {"depth", "pose"}),
    "d3vo_cm_ax.yaml": ({"data", "es", "ax"}, {"depth", "pose", "affine"}),
    "endosfm_cm.yaml": ({"data", "es"}, {"depth", "pose"}),
    "d3vo_af_cascade.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af", "affine"}),
    "endosfm_af_cascade.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af"}),
    "joint.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af", "of"}),
    "alternating.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af", "of"}),
    "stage1.yaml": ({"registration", "of_smooth"}, {"of"}),
    "stagewise_of_dagger.yaml": ({"data", "es", "rs", "ax"}, {"depth", "pose", "af"}),
}
# networks each config builds at all (what the checkpoint holds)
BUILT = {"baseline.yaml": {"depth", "pose"}, "am_only.yaml": {"depth", "pose", "af"},
         "d3vo_affine.yaml": {"depth", "pose", "affine"}, "endosfm_affine.yaml": {"depth", "pose"},
         "d3vo_cm_ax.yaml": {"depth", "pose", "of", "affine"}, "endosfm_cm.yaml": {"depth", "pose", "of"},
         "d3vo_af_cascade.yaml": {"depth", "pose", "af", "of", "affine"}, "stage1.yaml": {"depth", "pose", "of"}}


def test_every_preset_switches_terms_and_trained_networks(seq_dir):
    batch = _tiny_batch(seq_dir)
    for name, (terms, trained) in EXPECTED.items():
        cfg = load_train_config(CONFIGS / name, tiny(seq_dir))
        nets = T._init_networks(cfg, T.Dist())
        assert set(nets.present()) == BUILT.get(name, {"depth", "pose", "af", "of"}), name
        stage = cfg.stages[-1]
        T._set_trainable(nets, set(stage.train))
        model = TrainModel(nets, cfg.method, cfg.losses)
        out = model(batch, objective=stage.objective, trainable=tuple(stage.train))
        assert set(out["losses"]) == terms | {"total"}, name
        out["losses"]["total"].backward()
        with_grad = {n for n, m in nets.present().items() if any(p.grad is not None for p in m.parameters())}
        assert with_grad == trained, name


def test_of_dagger_stage_one_trains_of_and_af_against_calibrated_targets(seq_dir):
    """Table 7 ID 4's stage one: OFNet and AFNet get gradients (nothing else), L_rs joins the
    terms, and with an AFNet whose output is exactly 0 (zeroed heads: tanh(0) = 0) the calibrated
    targets are the raw target, so the registration term equals the plain stage one's."""
    batch = _tiny_batch(seq_dir)
    cfg = load_train_config(CONFIGS / "stagewise_of_dagger.yaml", tiny(seq_dir))
    stage = cfg.stages[0]
    assert (stage.objective, set(stage.train)) == ("flow", {"of", "af"})
    nets = T._init_networks(cfg, T.Dist())
    T._set_trainable(nets, set(stage.train))
    model = TrainModel(nets, cfg.method, cfg.losses)
    out = model(batch, objective="flow", trainable=("af", "of"))
    assert set(out["losses"]) == {"registration", "of_smooth", "rs", "total"}
    out["losses"]["total"].backward()
    assert {n for n, m in nets.present().items() if any(p.grad is not None for p in m.parameters())} == {"of", "af"}
    with torch.no_grad():
        for head in nets.af.decoder.heads:
            head.weight.zero_()
            head.bias.zero_()
        dagger = model(batch, objective="flow", trainable=("af", "of"))["losses"]
        plain = model(batch, objective="flow", trainable=("of",))["losses"]
    torch.testing.assert_close(dagger["registration"], plain["registration"])
    assert float(dagger["rs"]) == 0.0


def test_flow_objective_is_the_reference_stage_one_hand_computed():
    """Stage one = mean over scales of [min over sources of Phi(registered, target)] + lambda_of x
    plain flow smoothness averaged over sources (AF-SfMLearner's trainer_stage_one.py)."""
    import dataclasses
    from types import SimpleNamespace

    from nets.outputs import FlowOutput
    from recon.training.batch import Batch
    from recon.losses import LossWeights

    def img(cols):  # (1, 3, 2, 3): every channel and both rows equal to ``cols``
        return torch.tensor(cols).view(1, 1, 1, 3).expand(1, 3, 2, 3).contiguous()

    tgt, src_a, src_b = img([0.0, 0.0, 0.0]), img([0.2, 0.4, 0.6]), img([0.5, 0.1, 0.3])
    flow_a = torch.zeros(1, 2, 2, 3)
    flow_a[:, 0] = 1.0  # du = 1: registered a = a sampled one column right (border) = [.4, .6, .6]
    flow_b = torch.zeros(1, 2, 2, 3)
    flow_b[0, 1, 0, 1] = 1.0  # dv step: rows are equal, so registered b = b, but not smooth

    class FixedOF(torch.nn.Module):  # the same flow at every scale, chosen by the source image
        def forward(self, src, tgt):
            f = flow_a if torch.equal(src, src_a) else flow_b
            return FlowOutput([f] * 4)

    batch = Batch(images={0: tgt, -1: src_a, 1: src_b}, images_aug={0: tgt, -1: src_a, 1: src_b},
                  K=torch.eye(3).view(1, 1, 3, 3))
    weights = dataclasses.replace(LossWeights(), ssim_alpha=0.0, lambda_of=1.0)  # Phi = L1
    method = SimpleNamespace(use_visibility=True)  # stage one ignores V whatever the switch says
    out = TrainModel(SimpleNamespace(of=FixedOF()), method, weights)(batch, objective="flow", trainable=("of",))
    # L1 per pixel: a [.4, .6, .6], b [.5, .1, .3] -> min [.4, .1, .3]
    assert out["losses"]["registration"].item() == pytest.approx(0.8 / 3, rel=1e-6)
    # flow b: |dx| (channel mean) [.5, .5 | 0, 0] -> 1/4; |dy| [0, .5, 0] -> 1/6; flow a: 0.
    # mean over sources / 2^s, then over the 4 scales
    smooth = (1 / 4 + 1 / 6) / 2 * (1 + 1 / 2 + 1 / 4 + 1 / 8) / 4
    assert out["losses"]["of_smooth"].item() == pytest.approx(smooth, rel=1e-6)
    assert out["losses"]["total"].item() == pytest.approx(0.8 / 3 + smooth, rel=1e-6)


def test_stage_one_weight_is_the_reference_default_and_old_key_is_rejected(tmp_path):
    assert load_train_config(CONFIGS / "af_stagewise.yaml").losses.lambda_of == 1e-3  # position_smoothness
    (tmp_path / "old.yaml").write_text("flow_smoothness: 0.01\n")
    with pytest.raises(ReconError, match="flow_smoothness.*losses.lambda_of"):
        load_train_config(tmp_path / "old.yaml")


def test_switches_change_the_data_term_as_defined(seq_dir):
    """Brightness switches act on the data term: endosfm's data term equals Phi of mean/std
    matched warps, and V masks: with V off the data term is the plain mean."""
    batch = _tiny_batch(seq_dir)
    base = load_train_config(CONFIGS / "baseline.yaml", tiny(seq_dir))
    endo = load_train_config(CONFIGS / "endosfm_affine.yaml", tiny(seq_dir))
    nets = T._init_networks(base, T.Dist()).eval()
    with torch.no_grad():
        a = TrainModel(nets, base.method, base.losses)(batch, trainable=("depth", "pose"), with_images=True)
        b = TrainModel(nets, endo.method, endo.losses)(batch, trainable=("depth", "pose"), with_images=True)
    assert not torch.allclose(a["losses"]["data"], b["losses"]["data"])
    # the endosfm warp is the baseline warp, matched to the target's statistics
    expect = match_mean_std(a["images"]["warped"], batch.target)
    assert torch.allclose(b["images"]["warped"], expect, atol=1e-5)
    mu, sd = expect.mean(dim=(2, 3)), expect.std(dim=(2, 3))
    assert torch.allclose(mu, batch.target.mean(dim=(2, 3)), atol=1e-4)
    assert torch.allclose(sd, batch.target.std(dim=(2, 3)), atol=1e-3)


def test_inconsistent_switches_are_rejected():
    with pytest.raises(ReconError, match="use_visibility needs method.use_cm"):
        load_train_config(CONFIGS / "af_stagewise.yaml", ["method.use_cm=false"])
    with pytest.raises(ReconError, match="never uses it"):
        load_train_config(CONFIGS / "baseline.yaml", ["stages.0.train=[depth,pose,af]"])
    with pytest.raises(ReconError, match="unknown config key 'method.use_foo'"):
        load_train_config(CONFIGS / "af_stagewise.yaml", ["method.use_foo=true"])
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", ["stages.1.epochs=3", "data.batch_size=5"])
    assert (cfg.stages[1].epochs, cfg.stages[0].epochs, cfg.data.batch_size) == (3, 20, 5)


# --------------------------------------------------------------------------- learning
def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a.ravel(), b.ravel()).statistic)


def test_short_run_lowers_photometric_loss(seq_dir, tmp_path):
    cfg = load_train_config(CONFIGS / "baseline.yaml", tiny(
        seq_dir, "stages.0.max_steps=40", "optim.lr=1e-3", "data.augment=false"))
    T.train(cfg, tmp_path / "run")
    recs = [json.loads(x) for x in (tmp_path / "run" / T.METRICS).read_text().splitlines()]
    data = [r["terms"]["data"] for r in recs if "terms" in r]
    assert len(data) == 40
    assert np.mean(data[-10:]) < 0.9 * np.mean(data[:10])
    import recon

    prov = json.loads((tmp_path / "run" / T.PROVENANCE).read_text())
    assert prov["recon_version"] == recon.__version__ and prov["resumed_from_step"] is None
    assert "date" in prov and "weights" not in prov  # no init weights in this run


DEMO = Path(__file__).resolve().parents[1] / "recon" / "assets" / "demo.ckpt"


@pytest.mark.skipif(not DEMO.is_file(), reason="no shipped demo model")
def test_trained_demo_depth_follows_gt_on_held_out_sequence(tmp_path):
    """The depth half of the learning check, on the model `recon train` produced on CPU
    (configs/demo.yaml): a tiny from-scratch run of a few dozen steps has not left the
    small-depth start yet, so the correlation is checked on the shipped run instead."""
    from recon import geometry
    from recon.checkpoints import load_networks
    from recon.synth import SynthConfig, generate

    nets, info = load_networks(DEMO)
    w, h = info["config"]["data"]["width"], info["config"]["data"]["height"]
    seq_dir = generate(SynthConfig(frames=4, width=w, height=h, seed=202, lighting="endoscope"), tmp_path / "s",
                       progress=False)
    from recon.data import open_sequence

    seq = open_sequence(str(seq_dir))
    rhos = []
    for i in range(len(seq)):
        fr = seq.frame(i, size=(w, h), with_depth=True)
        img = torch.from_numpy(np.ascontiguousarray(fr.image)).permute(2, 0, 1)[None]
        with torch.no_grad():
            depth = geometry.disp_to_depth(nets.depth(img).disp[0])[1][0, 0].numpy()
        valid = fr.depth > 0
        rhos.append(_spearman(depth[valid], fr.depth[valid]))  # rank correlation: median scaling changes nothing
    assert np.mean(rhos) > 0.5, rhos


# --------------------------------------------------------------------------- resume / robustness
def _losses(run: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in map(json.loads, (run / T.METRICS).read_text().splitlines()) if "loss" in r}


def test_kill_and_resume_matches_uninterrupted_run(seq_dir, tmp_path):
    ov = tiny(seq_dir, "stages.0.max_steps=2", "stages.1.max_steps=2", "checkpoint.every_steps=1")
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", ov)
    T.train(cfg, tmp_path / "full")
    stopped = T.train(cfg, tmp_path / "cut", stop_after=3)  # killed after step 3 (stage 2, step 1)
    assert stopped.stopped_early and stopped.global_step == 3
    cfg2, run, resuming = T.prepare_run(None, [], None, tmp_path / "cut")
    assert resuming
    T.train(cfg2, run, resume=True)
    full, cut = _losses(tmp_path / "full"), _losses(tmp_path / "cut")
    assert sorted(cut) == [1, 2, 3, 4]
    assert cut[4] == pytest.approx(full[4], rel=1e-6, abs=1e-7)
    assert cut[3] == pytest.approx(full[3], rel=1e-6, abs=1e-7)
    a = T.load_network_states(tmp_path / "full" / T.FINAL)
    b = T.load_network_states(tmp_path / "cut" / T.FINAL)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k


def test_interrupted_checkpoint_write_keeps_latest_valid(seq_dir, tmp_path, monkeypatch):
    import recon.checkpoints as C

    cfg = load_train_config(CONFIGS / "stage1.yaml", tiny(seq_dir, "stages.0.max_steps=3", "checkpoint.every_steps=1"))
    real_save = torch.save
    calls = {"n": 0}

    def flaky_save(obj, f, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint dies half-way through writing (into the temp file's handle)
            f.write(b"PK\x03\x04 truncated")
            raise KeyboardInterrupt("killed while saving")
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(C.torch, "save", flaky_save)
    with pytest.raises(KeyboardInterrupt):
        T.train(cfg, tmp_path / "run")
    monkeypatch.setattr(C.torch, "save", real_save)
    ckpt = C.safe_load(tmp_path / "run" / T.LATEST)
    assert ckpt["train_state"]["global_step"] == 1
    assert [p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".")] == [".recon-output"]  # no temps
    cfg2, run, _ = T.prepare_run(None, [], None, tmp_path / "run")
    res = T.train(cfg2, run, resume=True)
    assert res.global_step == 3


def test_nan_loss_stops_with_step_and_checkpoint(seq_dir, tmp_path, monkeypatch):
    cfg = load_train_config(CONFIGS / "stage1.yaml", tiny(seq_dir, "stages.0.max_steps=4", "checkpoint.every_steps=1"))
    real = TrainModel.forward
    count = {"n": 0}

    def poisoned(self, *a, **k):
        out = real(self, *a, **k)
        count["n"] += 1
        if count["n"] == 3:
            out["losses"]["total"] = out["losses"]["total"] * float("nan")
        return out

    monkeypatch.setattr(TrainModel, "forward", poisoned)
    with pytest.raises(ReconError, match=r"step 3 .*loss is nan; last good checkpoint: .*latest\.ckpt"):
        T.train(cfg, tmp_path / "run")
    from recon.checkpoints import safe_load

    assert safe_load(tmp_path / "run" / T.LATEST)["train_state"]["global_step"] == 2


def test_select_precision_follows_the_inference_rule(monkeypatch):
    import recon.inference as inf

    cpu = torch.device("cpu")
    assert T.select_precision("fp32", cpu) is None and T.select_precision("bf16", cpu) == torch.bfloat16
    for native, expect in ((True, torch.bfloat16), (False, None)):
        monkeypatch.setattr(inf, "cpu_has_bf16", lambda native=native: native)
        assert T.select_precision("auto", cpu) == expect
    with pytest.raises(ReconError, match="device.precision fp16: half precision is for CUDA"):
        T.select_precision("fp16", cpu)
    mps = torch.device("mps")  # only .type is read: no MPS hardware needed
    assert T.select_precision("auto", mps) is None and T.select_precision("fp16", mps) == torch.float16


# --------------------------------------------------------------------------- data order and DDP
def test_epoch_batches_are_seeded_and_split_across_ranks():
    one = T.EpochBatches(10, 2, seed=5, d=T.Dist())
    one.set_position(1, 3, 0)
    again = T.EpochBatches(10, 2, seed=5, d=T.Dist())
    again.set_position(1, 3, 0)
    assert list(one) == list(again)
    other = T.EpochBatches(10, 2, seed=5, d=T.Dist())
    other.set_position(1, 4, 0)
    assert [i for b in one for _, i in b] != [i for b in other for _, i in b]
    r0 = T.EpochBatches(10, 2, seed=5, d=T.Dist(0, 2))
    r1 = T.EpochBatches(10, 2, seed=5, d=T.Dist(1, 2))
    for s in (r0, r1):
        s.set_position(1, 3, 0)
    i0, i1 = r0.indices(), r1.indices()
    assert set(i0).isdisjoint(i1) and sorted(i0 + i1) == list(range(10))
    started = T.EpochBatches(10, 2, seed=5, d=T.Dist())
    started.set_position(1, 3, 2)
    assert list(started) == list(one)[2:]


def _ddp_worker(rank: int, world: int, port: int, overrides: list[str], out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from pipelines import train as TT
    from pipelines.train_config import load_train_config as load

    cfg = load(CONFIGS / "af_stagewise.yaml", overrides)
    res = TT.train(cfg, Path(out_dir) / "run" if rank == 0 else None)
    h = hashlib.sha256()
    for k, v in sorted(res.networks.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    (Path(out_dir) / f"rank{rank}.sha").write_text(h.hexdigest())
    import torch.distributed as dist

    dist.destroy_process_group()


def test_ddp_two_gloo_processes_end_with_identical_weights(seq_dir, tmp_path):
    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ov = tiny(seq_dir, "stages.0.max_steps=1", "stages.1.max_steps=2", "data.batch_size=1")
    mp.spawn(_ddp_worker, args=(2, port, ov, str(tmp_path)), nprocs=2, join=True)
    h0, h1 = (tmp_path / "rank0.sha").read_text(), (tmp_path / "rank1.sha").read_text()
    assert h0 == h1
    assert (tmp_path / "run" / T.FINAL).is_file()
    # the ranks trained (weights differ from the initialisation)
    cfg = load_train_config(CONFIGS / "af_stagewise.yaml", ov)
    init = T._init_networks(cfg, T.Dist())
    final = T.load_network_states(tmp_path / "run" / T.FINAL)
    assert not torch.equal(final["depth.decoder.heads.0.weight"], init.depth.decoder.heads[0].weight)


# --------------------------------------------------------------------------- CLI
def test_cli_errors_exit_2(tmp_path, capsys):
    from recon.cli import main

    assert main(["train"]) == 2
    assert "give --config" in capsys.readouterr().err
    assert main(["train", "--config", str(CONFIGS / "af_stagewise.yaml"), "optim.nope=1"]) == 2
    assert "unknown config key 'optim.nope'" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path)]) == 2
    assert "not a resumable run" in capsys.readouterr().err
    assert main(["train", "--config", str(CONFIGS / "af_stagewise.yaml"), "init.imagenet=none",
                 "--out", str(tmp_path / "r")]) == 2
    assert "data.train is empty" in capsys.readouterr().err


# --------------------------------------------------------------------------- pose convention
def test_pose_convention_source_target_gives_T_src_tgt(tmp_path):
    """With GT depth and a PoseNet that answers GT motion in the documented convention
    (input [source, target] -> T_src_tgt, as AF-SfMLearner and ``Predictor`` use), the data
    term under constant lighting is far lower than when it answers the inverse motion."""
    from nets.outputs import DepthOutput, PoseOutput
    from recon import geometry
    from recon.data import open_sequence
    from recon.training.batch import Sample, collate
    from recon.synth import SynthConfig, generate

    seq = open_sequence(str(generate(SynthConfig(frames=3, width=64, height=64, seed=5, lighting="constant"),
                                     tmp_path / "c", progress=False)))
    frames = [seq.frame(i) for i in range(3)]
    img = {o: torch.from_numpy(frames[1 + o].image).permute(2, 0, 1) for o in (0, -1, 1)}
    K = torch.stack(geometry.intrinsics_pyramid(torch.from_numpy(frames[1].intrinsics.K).float(), 4))
    batch = collate([Sample(images=img, images_aug=img, K=K)])
    T_w = {o: torch.from_numpy(frames[1 + o].T_world_cam) for o in (0, -1, 1)}
    T_src_tgt = {o: torch.linalg.inv(T_w[o]) @ T_w[0] for o in (-1, 1)}  # target points -> source camera
    gt_disp = geometry.depth_to_disp(torch.from_numpy(frames[1].depth)[None, None].float())

    class GTDepth(torch.nn.Module):
        def forward(self, image):
            return DepthOutput([geometry.resize(gt_disp, (64 // 2**s, 64 // 2**s), "nearest") for s in range(4)])

    class GTPose(torch.nn.Module):
        def __init__(self, inverse: bool):
            super().__init__()
            self.inverse = inverse

        def forward(self, first, second):
            assert torch.equal(second, batch.images[0]), "PoseNet must see the target second"
            o = next(o for o in (-1, 1) if torch.equal(first, batch.images[o]))
            T = torch.linalg.inv(T_src_tgt[o]) if self.inverse else T_src_tgt[o]
            aa = geometry.matrix_to_axis_angle(T[None, :3, :3])
            return PoseOutput(aa.float(), T[None, :3, 3].float())

    cfg = load_train_config(CONFIGS / "baseline.yaml", ["nets.width=0.25", "init.imagenet=none"])
    terms = {}
    for inverse in (False, True):
        nets = T._init_networks(cfg, T.Dist())
        nets.depth, nets.pose = GTDepth(), GTPose(inverse)
        with torch.no_grad():
            terms[inverse] = TrainModel(nets, cfg.method, cfg.losses)(batch, trainable=("depth", "pose"))["losses"]["data"].item()
    # GT warps leave resampling blur + sensor noise (SSIM is sensitive to it at 64x64: ~0.13);
    # the inverse motion warps every pixel the wrong way (~0.30, as bad as no warp at all).
    assert terms[False] < 0.5 * terms[True], terms


def test_in_view_mask_drops_pixels_warped_out_of_the_source():
    """Closed form: a fronto-parallel plane at depth 100 seen by a source camera 10 units to the
    right (x_src = x_tgt - 10) moves every pixel left by fx * 10 / 100 = 5 px, so the 5 leftmost
    columns land outside the source; identity motion keeps every pixel; behind the camera is out."""
    from pipelines.objective import in_view_mask
    from recon import geometry

    K = torch.tensor([[[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]]])
    depth = torch.full((1, 1, 24, 32), 100.0)
    pts = geometry.backproject(depth, K)
    T = torch.eye(4)[None].clone()
    assert in_view_mask(*geometry.project(geometry.transform_points(T, pts), K)).all()
    T[0, 0, 3] = -10.0
    mask = in_view_mask(*geometry.project(geometry.transform_points(T, pts), K))[0, 0]
    assert mask[:, :5].sum() == 0 and mask[:, 5:].all()
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -200.0  # the plane ends up behind the source camera
    assert in_view_mask(*geometry.project(geometry.transform_points(T, pts), K)).sum() == 0


# --------------------------------------------------------------------------- plan + step + loop
def test_train_equals_a_hand_written_loop(seq_dir):
    """``train`` is its parts composed and nothing else: two epochs of the baseline match, bit for
    bit, a plain loop written here (seeded init, the documented data order, Adam with the
    paper's betas, the LR halved after epoch 1, as ``optim.lr_step_epochs=1 lr_gamma=0.5`` says)."""
    cfg = load_train_config(CONFIGS / "baseline.yaml", tiny(
        seq_dir, "stages.0.epochs=2", "optim.lr=1e-3", "optim.lr_step_epochs=1", "optim.lr_gamma=0.5",
        "checkpoint.every_steps=0"))
    trained = T.train(cfg, None).networks

    nets = T._init_networks(cfg, T.Dist())
    T._set_trainable(nets, {"depth", "pose"})
    model = TrainModel(nets, cfg.method, cfg.losses)
    opt = torch.optim.Adam([*nets.depth.parameters(), *nets.pose.parameters()], lr=1e-3, betas=(0.9, 0.99))
    ds = T.build_train_dataset(cfg)
    order = T.EpochBatches(len(ds), 2, cfg.seed, T.Dist())
    steps = 0
    for epoch in range(2):
        order.set_position(0, epoch, 0)
        for keys in order:
            opt.zero_grad()
            model(T._collate([ds[k] for k in keys]), objective="full", trainable=("depth", "pose"))["losses"]["total"].backward()
            opt.step()
            steps += 1
        for group in opt.param_groups:
            group["lr"] *= 0.5
    assert steps == 8  # 8 snippets (2 of 10 targets lack a neighbour) / batch 2, two epochs
    for k, v in nets.state_dict().items():
        assert torch.equal(v, trained.state_dict()[k]), k


def test_model_uses_the_photometric_error_it_is_given(seq_dir):
    """Every Phi of every objective goes through ``TrainModel(phi=...)`` (no process-wide switch):
    2 sources x 4 scales calls each, and the same values as the default eager Phi."""
    from recon import losses as L

    calls = []

    def counting(pred, target, alpha):
        calls.append(alpha)
        return L._phi(pred, target, alpha)

    batch = _tiny_batch(seq_dir)
    for preset, objective, trainable in (("af_stagewise.yaml", "full", ("depth", "pose", "af")),
                                         ("stage1.yaml", "flow", ("of",)),
                                         ("alternating.yaml", "flow_refined", ("of",))):
        cfg = load_train_config(CONFIGS / preset, tiny(seq_dir))
        nets = T._init_networks(cfg, T.Dist()).eval()
        with torch.no_grad():
            plain = TrainModel(nets, cfg.method, cfg.losses)(batch, objective=objective, trainable=trainable)
            calls.clear()
            given = TrainModel(nets, cfg.method, cfg.losses, phi=counting)(batch, objective=objective,
                                                                           trainable=trainable)
        assert calls == [0.85] * 8, (preset, len(calls))
        assert all(torch.equal(plain["losses"][k], v) for k, v in given["losses"].items()), preset
