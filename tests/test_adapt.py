"""Use-time adaptation (pipelines.adapt, `recon run --adapt`, `recon adapt`) on tiny synthetic clips.

Each test fixes the seed and one thread; clips are 64x64 so a step takes well under a second."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines import adapt as A
from pipelines.adapt_config import AdaptConfig
from pipelines.run_plan import DEMO_WEIGHTS
from recon import losses as L

SIZE = (64, 64)


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("adapt")
    folder = root / "colon"
    generate(SynthConfig(scene="colon", lighting="severe", frames=24, width=SIZE[0], height=SIZE[1], seed=301),
             folder, progress=False)
    return folder


@pytest.fixture()
def weights():
    from recon.checkpoints import load_weights

    return load_weights(DEMO_WEIGHTS)


@pytest.fixture(autouse=True)
def one_thread(monkeypatch, tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.setenv(A.CACHE_ENV, str(tmp_path / "cache"))
    yield
    torch.set_num_threads(threads)


def _open(folder):
    from recon.data import open_sequence

    return open_sequence(str(folder))


def _states(networks) -> dict:
    return {f"{n}.{k}": v.clone() for n, m in networks.present().items() for k, v in m.state_dict().items()}


def _strip_gt(src: Path, dst: Path) -> Path:
    """A copy of a synthetic SCARED tree without any GT: depth TIFFs, poses, the GT mesh."""
    shutil.copytree(src, dst)
    data = dst / "image_02" / "data"
    shutil.rmtree(data / "groundtruth")
    shutil.rmtree(data / "frame_data")
    (dst / "gt_mesh.ply").unlink()
    return dst


def test_adaptation_never_reads_gt(clip, tmp_path, weights):
    bare = _strip_gt(clip, tmp_path / "bare")
    seq_gt, seq_bare = _open(clip), _open(bare)
    assert seq_gt.has_depth and not seq_bare.has_depth and not seq_bare.has_poses
    cfg = AdaptConfig(steps=3, lr=3e-4, cache=False)
    a = A.adapt_sequence(seq_gt, weights, cfg, size=SIZE)
    b = A.adapt_sequence(seq_bare, weights, cfg, size=SIZE)
    sa, sb = _states(a.networks), _states(b.networks)
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # bit-identical
    assert a.before.mean == b.before.mean and a.after.mean == b.after.mean


def test_adaptation_asks_for_no_gt(clip, weights, monkeypatch):
    """A spy on the sequence: every frame read asks for no depth, and the poses are never read."""
    seq = _open(clip)
    frame = seq.frame
    asked = []

    def spy(i, *args, **kwargs):
        asked.append(kwargs.get("with_depth", False))
        return frame(i, *args, **kwargs)

    def no_poses(*a, **k):
        raise AssertionError("the adaptation read the GT poses")

    monkeypatch.setattr(seq, "frame", spy)
    monkeypatch.setattr(seq, "poses", no_poses)
    A.adapt_sequence(seq, weights, AdaptConfig(steps=2, cache=False), size=SIZE)
    assert asked and not any(asked)


def test_adaptation_lowers_heldout_error(clip, weights):
    # 20 steps: on this 64x64 clip the shipped model's adaptation passes the gate there (at 40 its held-out
    # consistency falls: the gate's refusal is tested below)
    out = A.adapt_sequence(_open(clip), weights, AdaptConfig(steps=20, lr=5e-4, cache=False), size=SIZE)
    assert out.steps == 20 and not out.cached
    assert out.after.mean < 0.95 * out.before.mean, (out.before.mean, out.after.mean)
    assert out.accepted, out.reason
    assert out.before.frames == A.heldout_positions(24, 10) == [5, 15]
    # the source weights are untouched
    assert all(torch.equal(v, _states(weights.networks)[k]) for k, v in _states(weights.networks).items())


def test_gate_rejects_worse_adaptation(clip, weights):
    before = _states(weights.networks)
    out = A.adapt_sequence(_open(clip), weights, AdaptConfig(steps=4, lr=1.0, cache=False), size=SIZE)
    assert not out.accepted and "not used" in out.reason
    assert out.networks is weights.networks
    assert all(torch.equal(v, before[k]) for k, v in _states(out.networks).items())


def test_gate_rules():
    from recon.quality import Consistency, HeldOutError

    h = lambda m: HeldOutError(mean=m)  # noqa: E731
    c = lambda s: Consistency(median=0.03, share=s)  # noqa: E731
    assert A.gate(h(0.05), h(0.04), c(0.8), c(0.79))[0]  # within the slack
    assert not A.gate(h(0.05), h(0.05), c(0.8), c(0.9))[0]  # error not lower
    assert not A.gate(h(0.05), h(float("nan")), c(0.8), c(0.9))[0]
    ok, why = A.gate(h(0.05), h(0.04), c(0.8), c(0.7))
    assert not ok and "consistency" in why


def test_cache_reuse(clip, weights, monkeypatch):
    cfg = AdaptConfig(steps=3, lr=3e-4)
    first = A.adapt_sequence(_open(clip), weights, cfg, size=SIZE)
    assert not first.cached and (A.cache_dir() / f"{first.key}.ckpt").is_file()

    def no_training(*a, **k):
        raise AssertionError("the cached adaptation was trained again")

    monkeypatch.setattr(A, "_train", no_training)
    said = []
    second = A.adapt_sequence(_open(clip), weights, cfg, size=SIZE, say=said.append)
    assert second.cached and second.key == first.key and "reusing" in said[-1]
    s1, s2 = _states(first.networks), _states(second.networks)
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert second.after.mean == first.after.mean and second.accepted == first.accepted
    # another setting is another key
    assert A.cache_key("f", np.eye(3), None, AdaptConfig(steps=4), "w") != A.cache_key("f", np.eye(3), None,
                                                                                        AdaptConfig(steps=3), "w")


def _mask() -> np.ndarray:
    """An endoscope-like field of view: a disc, the corners masked."""
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    return (u - 31.5) ** 2 + (v - 31.5) ** 2 <= 30.0 ** 2


def _batch(clip, positions):
    from recon.training.batch import collate
    from recon.training.dataset import SnippetDataset

    ds = SnippetDataset([(_open(clip), t) for t in positions], size=SIZE, augment=False)
    return collate([ds[i] for i in range(len(ds))])


def test_masked_pixels_do_not_affect_the_loss(clip, weights):
    from pipelines.objective import TrainModel
    from pipelines.train_config import MethodConfig

    networks = weights.networks.eval()
    model = TrainModel(networks, MethodConfig(), L.LossWeights())
    mask = _mask()
    m = torch.from_numpy(mask.astype(np.float32))[None, None]
    batch = _batch(clip, [3, 8])
    noisy = {o: torch.where(m > 0, x, torch.rand(x.shape, generator=torch.Generator().manual_seed(o + 5)))
             for o, x in batch.images.items()}
    changed = type(batch)(images=noisy, images_aug=dict(noisy), K=batch.K, index=batch.index)

    def loss(b, mk):
        with torch.no_grad():
            return model(A.masked_batch(b, mk), trainable=("depth", "pose"))["losses"]

    a, b = loss(batch, m), loss(changed, m)
    assert set(a) >= {"data", "ax", "rs", "es", "total"}
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(loss(batch, None)["total"], loss(changed, None)["total"])  # the mask is what does it
    # the held-out error ignores them too
    from recon.training.dataset import SnippetDataset

    ds = SnippetDataset([(_open(clip), t) for t in (5, 15)], size=SIZE, augment=False)
    assert A.heldout_error(networks, ds, mask=mask).mean != A.heldout_error(networks, ds).mean
    e1 = A.heldout_error(networks, ds, mask=mask)
    assert e1.per_frame == A.heldout_error(networks, ds, mask=mask).per_frame


def test_edge_aware_smoothness_mask():
    g = torch.Generator().manual_seed(0)
    disp, img = torch.rand(2, 1, 16, 16, generator=g), torch.rand(2, 3, 16, 16, generator=g)
    ones = torch.ones(2, 1, 16, 16)
    assert torch.allclose(L.edge_aware_smoothness(disp, img, 1, mask=ones), L.edge_aware_smoothness(disp, img, 1))
    mask = ones.clone()
    mask[..., :5, :] = 0
    other = disp.clone()
    other[..., :5, :] = torch.rand(2, 1, 5, 16, generator=g)
    img2 = img.clone()
    img2[..., :5, :] = 0.3
    assert torch.equal(L.edge_aware_smoothness(disp, img, 0, mask), L.edge_aware_smoothness(other, img2, 0, mask))
    assert L.downsample_mask(mask, 1).shape == (2, 1, 8, 8) and L.downsample_mask(mask, 1)[0, 0, 2, 0] == 0


def test_mask_of_wrong_size_is_one_line_error(clip, weights):
    from recon.errors import ReconError

    with pytest.raises(ReconError, match="working size"):
        A.adapt_sequence(_open(clip), weights, AdaptConfig(steps=1, cache=False), size=SIZE,
                         mask=np.ones((10, 10), bool))


def _run(clip, out, *flags):
    from recon.cli import main

    return main(["run", "--sequence", str(clip), "--size", "64x64", "--out", str(out), "--no-progress",
                 "--no-recording", *flags])


def test_run_adapt_writes_checkpoint_and_quality(clip, tmp_path, capsys):
    from recon.checkpoints import load_weights
    from recon.provenance import sha256_weights

    assert _run(clip, tmp_path / "out", "--adapt", "--adapt-steps", "20", "--adapt-lr", "5e-4") == 0
    text = capsys.readouterr().out
    assert "adapted weights used" in text and "quality:" in text
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["adaptation"]["accepted"] and s["adaptation"]["steps"] == 20
    q = s["quality"]
    assert q["heldout_photometric"]["mean"] == pytest.approx(s["adaptation"]["heldout_after"]["mean"])
    assert 0 < q["consistency"]["share"] <= 1 and len(q["consistency"]["per_frame_median"]) == 24
    assert q["masked_share"] == 0.0 and 0 <= q["tracked_share"] <= 1
    ckpt = tmp_path / "out" / "adapted.ckpt"
    assert s["provenance"]["weights"] == "adapted.ckpt"
    assert s["provenance"]["weights_sha256"] == sha256_weights(ckpt)
    prov = load_weights(ckpt).extra["adaptation"]
    assert prov["source_sha256"] == sha256_weights(DEMO_WEIGHTS) and prov["steps"] == 20
    assert prov["heldout_after"]["mean"] < prov["heldout_before"]["mean"]
    # reusable through --weights, and a second --adapt run reuses the cache
    assert _run(clip, tmp_path / "again", "--weights", str(ckpt)) == 0
    assert _run(clip, tmp_path / "out", "--adapt", "--adapt-steps", "20", "--adapt-lr", "5e-4") == 0
    assert "reusing" in capsys.readouterr().out
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["adaptation"]["cached"]


def test_run_rejected_adaptation_keeps_original_weights(clip, tmp_path, capsys):
    from recon.provenance import sha256_weights

    assert _run(clip, tmp_path / "out", "--adapt", "--adapt-steps", "4", "--adapt-lr", "1.0") == 0
    assert "keeping the original weights" in capsys.readouterr().out
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert not s["adaptation"]["accepted"]
    assert s["provenance"]["weights_sha256"] == sha256_weights(DEMO_WEIGHTS)
    assert not (tmp_path / "out" / "adapted.ckpt").exists()
    assert s["quality"]["heldout_photometric"]["mean"] == pytest.approx(s["adaptation"]["heldout_before"]["mean"])


def test_adapt_command(clip, tmp_path, capsys):
    from recon.cli import main

    out = tmp_path / "w.ckpt"
    code = main(["adapt", "--sequence", str(clip), "--size", "64x64", "--out", str(out), "--adapt-steps", "20",
                 "--adapt-lr", "5e-4", "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0 and out.is_file() and '"accepted": true' in text
    assert main(["adapt", "--sequence", str(clip), "--size", "64x64"]) == 2  # no --out: one-line error


def test_suggests_adaptation_only_for_the_demo_model_on_another_video():
    from types import SimpleNamespace

    from pipelines.run_config import DEMO_SEQUENCE

    def plan(weights, sequence, loaded=True):
        return SimpleNamespace(weights=object() if loaded else None,
                               cfg=SimpleNamespace(weights=weights, sequence=sequence))

    assert A.suggests_adaptation(plan(None, "clip.mp4"))
    assert not A.suggests_adaptation(plan(None, DEMO_SEQUENCE))
    assert not A.suggests_adaptation(plan("mine.ckpt", "clip.mp4"))
    assert not A.suggests_adaptation(plan(None, "clip.mp4", loaded=False))  # oracle mode


def test_frames_limit_bounds_the_snippets(clip):
    train, test = A._datasets(_open(clip), 12, SIZE, 10, 0)
    used = {p for positions in train._positions + test._positions for p in positions}
    assert max(used) == 11 and 5 not in {t for _, t in train.items} and [t for _, t in test.items] == [5]


def test_minutes_budget_stops_training(clip, weights):
    out = A.adapt_sequence(_open(clip), weights, AdaptConfig(minutes=1e-6, cache=False), size=SIZE)
    assert out.steps == 0 and not out.accepted  # nothing trained: the error cannot be lower


def test_adapt_command_refused_writes_nothing(clip, tmp_path, capsys):
    from recon.cli import main

    out = tmp_path / "w.ckpt"
    code = main(["adapt", "--sequence", str(clip), "--size", "64x64", "--out", str(out), "--adapt-steps", "4",
                 "--adapt-lr", "1.0", "--no-progress"])
    assert code == 1 and not out.exists() and "keeping the original weights" in capsys.readouterr().out


# --------------------------------------------------------------------------- interrupted adaptations
def _entry_files() -> list[str]:
    folder = A.cache_dir()
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def test_interrupted_adaptation_is_never_reused(clip, weights, monkeypatch):
    """Kills mid-training, mid-write (a truncated checkpoint) and before the completion marker: the
    next adaptation does not take the leftovers as finished, says so and trains afresh; a
    completed one is reused."""
    cfg = AdaptConfig(steps=2, lr=3e-4)
    real_train, real_json = A._train, A.write_json_atomic
    seq = _open(clip)

    def killed_training(*a, **k):
        raise KeyboardInterrupt  # Ctrl-C mid-training

    monkeypatch.setattr(A, "_train", killed_training)
    with pytest.raises(KeyboardInterrupt):
        A.adapt_sequence(seq, weights, cfg, size=SIZE)
    files = _entry_files()
    assert len(files) == 1 and files[0].endswith(".started")  # nothing that looks finished
    entry = A.CacheEntry(A.cache_dir(), files[0][: -len(".started")])

    trained = []

    def counting_train(*a, **k):
        trained.append(1)
        return real_train(*a, **k)

    def killed_before_marker(path, obj):
        raise SystemExit(1)  # killed after the checkpoint, before its completion marker

    monkeypatch.setattr(A, "_train", counting_train)
    monkeypatch.setattr(A, "write_json_atomic", killed_before_marker)
    said = []
    with pytest.raises(SystemExit):
        A.adapt_sequence(seq, weights, cfg, size=SIZE, say=said.append)
    assert trained == [1] and any("interrupted" in m and m.startswith("NOTICE") and "starting over" in m
                                  for m in said)
    assert entry.ckpt.is_file() and not entry.done.exists()

    monkeypatch.setattr(A, "write_json_atomic", real_json)
    said.clear()
    out = A.adapt_sequence(seq, weights, cfg, size=SIZE, say=said.append)  # checkpoint without marker
    assert not out.cached and trained == [1, 1] and any("interrupted" in m for m in said)
    assert entry.done.is_file() and not entry.started.exists()

    data = entry.ckpt.read_bytes()  # damaged after it was finished: cut short
    entry.ckpt.write_bytes(data[: len(data) // 2])
    (A.cache_dir() / f".{entry.key}.ckpt.k1ll3d_x.ckpt").write_bytes(data[:100])  # a killed write's temporary
    said.clear()
    out = A.adapt_sequence(seq, weights, cfg, size=SIZE, say=said.append)
    assert not out.cached and trained == [1, 1, 1] and any("damaged" in m for m in said)
    assert not (A.cache_dir() / f".{entry.key}.ckpt.k1ll3d_x.ckpt").exists()

    said.clear()
    again = A.adapt_sequence(seq, weights, cfg, size=SIZE, say=said.append)  # completed: reused
    assert again.cached and trained == [1, 1, 1] and "reusing" in said[-1]
    assert _entry_files() == [f"{entry.key}.ckpt", f"{entry.key}.done.json"]
