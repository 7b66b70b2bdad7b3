"""The oracle-AF variant (``method.appearance: oracle``, ``research/configs/oracle_af.yaml``): the GT
brightness change of ``recon synth --intermediates`` in place of AFNet's output.

The expected arrays are read straight from the pair files with numpy (not through the loader),
the flip is detected from the images themselves, and the GT geometry is fed to the training model
through stub networks, so the checks do not follow the code under test. One 64x64 `severe`
sequence with intermediates serves every test (about 2 s to generate).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from data_fixtures import tiny_train_overrides
from nets.outputs import DepthOutput, PoseOutput
from pipelines import train as T
from pipelines.objective import TrainModel
from pipelines.train_config import MethodConfig, load_train_config
from recon import geometry
from recon import losses as L
from recon.data import open_sequence
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset
from recon.errors import ReconError
from recon.losses import LossWeights
from research import oracles

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SIZE = 64
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory) -> dict[str, Path]:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("oracle")
    cfg = SynthConfig(frames=5, width=SIZE, height=SIZE, seed=5, lighting="severe")
    return {"gt": generate(cfg, root / "gt", progress=False, intermediates=True),
            "plain": generate(SynthConfig(frames=3, width=SIZE, height=SIZE, seed=5, lighting="severe"),
                              root / "plain", progress=False)}


def expected_C(seq: Path, target: int, source: int) -> np.ndarray:
    """-(exposure + specular + shading) of the pair file (0-based frames), (3, H, W) float32."""
    with np.load(seq / "intermediates" / f"pair_{target:06d}_{source:06d}.npz") as z:
        return -(z["exposure"].astype(np.float32) + z["specular"].astype(np.float32) + z["shading"].astype(np.float32))


def dataset(seq: Path, **kw) -> SnippetDataset:
    s = open_sequence(str(seq))
    return SnippetDataset.from_sequences([s], size=kw.pop("size", (SIZE, SIZE)), extras=[oracles.APPEARANCE_EXTRA], **kw)


# --------------------------------------------------------------------------- (a) the data layer
def test_dataset_reads_minus_lighting(seqs):
    ds = dataset(seqs["gt"])
    for i, (_, pos) in enumerate(ds.items):  # position p holds file frame p + 1 = pair frame p
        sample = ds[i]
        assert set(sample.extras["appearance_gt"]) == {-1, 1}
        for o in (-1, 1):
            np.testing.assert_array_equal(sample.extras["appearance_gt"][o].numpy(), expected_C(seqs["gt"], pos, pos + o))
    assert float(sample.extras["appearance_gt"][1].abs().mean()) > 5e-3  # severe lighting: a real change
    batch = collate([ds[0], ds[1]])
    assert batch.extras["appearance_gt"][-1].shape == (2, 3, SIZE, SIZE)
    assert torch.equal(batch.to("cpu").extras["appearance_gt"][1][1], ds[1].extras["appearance_gt"][1])


def test_dataset_flips_it_with_the_images(seqs):
    plain, aug = dataset(seqs["gt"]), dataset(seqs["gt"], augment=True, seed=7)
    seen = set()
    for epoch in range(4):
        aug.set_epoch(epoch)
        for i, (_, pos) in enumerate(aug.items):
            sample, unflipped = aug[i], plain[i].images[0].numpy()
            flipped = np.array_equal(sample.images[0].numpy(), unflipped[..., ::-1])
            assert flipped or np.array_equal(sample.images[0].numpy(), unflipped)
            seen.add(flipped)
            want = expected_C(seqs["gt"], pos, pos + 1)
            np.testing.assert_array_equal(sample.extras["appearance_gt"][1].numpy(), want[..., ::-1] if flipped else want)
    assert seen == {True, False}


def test_dataset_resizes_with_the_frames_filter(seqs):
    ds = dataset(seqs["gt"], size=(32, 32))
    pos = ds.items[0][1]
    want = cv2.resize(expected_C(seqs["gt"], pos, pos - 1).transpose(1, 2, 0), (32, 32),
                      interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    np.testing.assert_allclose(ds[0].extras["appearance_gt"][-1].numpy(), want, atol=1e-6)


# --------------------------------------------------------------------------- (d) no intermediates
def test_missing_intermediates_names_the_sequence(seqs):
    with pytest.raises(ReconError, match=r"sequence plain: no GT intermediates.*recon synth --intermediates"):
        dataset(seqs["plain"])
    cfg = load_train_config(CONFIGS / "oracle_af.yaml", tiny_train_overrides(seqs["plain"]))
    with pytest.raises(ReconError, match="sequence plain"):
        T.build_train_dataset(cfg)
    with pytest.raises(ReconError, match="adjacent frames only"):
        dataset(seqs["gt"], frame_offsets=(0, -2, 2))


def test_config_switches():
    cfg = load_train_config(CONFIGS / "oracle_af.yaml")
    assert cfg.method.appearance == "oracle" and not cfg.method.use_rs and cfg.method.use_ax
    assert [st.train for st in cfg.stages] == [["of"], ["depth", "pose"]]
    assert not cfg.nets.use_af  # AFNet is not built
    for bad, match in ((["stages.1.train=[depth,pose,af]"], "drop 'af'"), (["method.use_rs=true"], "use_rs=false"),
                       (["method.use_af=false", "method.use_ax=false"], "needs method.use_af")):
        with pytest.raises(ReconError, match=match):
            load_train_config(CONFIGS / "oracle_af.yaml", bad)


# --------------------------------------------------------------------------- (b) the objective at GT geometry
class _GTDepth(nn.Module):
    """DepthNet stand-in: the sigmoid disparity whose depth (disp_to_depth) is the GT depth."""

    def __init__(self, depth_mm: torch.Tensor):
        super().__init__()
        lo, hi = 1 / geometry.MAX_DEPTH, 1 / geometry.MIN_DEPTH
        self.disp = (1 / depth_mm.clamp(geometry.MIN_DEPTH, geometry.MAX_DEPTH) - lo) / (hi - lo)

    def forward(self, image):
        return DepthOutput([self.disp] * 4)


class _GTPose(nn.Module):
    """PoseNet stand-in: T_src_tgt of the GT pair whose source image it is given (M = [R | t])."""

    def __init__(self, by_source: list[tuple[torch.Tensor, np.ndarray]]):
        super().__init__()
        self.by_source = by_source

    def forward(self, source, target):
        T_src_tgt = next(T for img, T in self.by_source if torch.equal(img, source))
        aa = cv2.Rodrigues(T_src_tgt[:3, :3])[0].ravel()
        as_row = lambda x: torch.tensor(x, dtype=torch.float32)[None]  # noqa: E731
        return PoseOutput(as_row(aa), as_row(T_src_tgt[:3, 3]))


def _gt_model_losses(seq_dir: Path, pos: int, method: MethodConfig) -> dict[str, float]:
    """The training model's losses for target position ``pos`` with the GT depth and poses."""
    ds = dataset(seq_dir)
    k = next(i for i, (_, p) in enumerate(ds.items) if p == pos)
    seq = ds.items[k][0]
    batch = collate([ds[k]])
    depth = torch.from_numpy(seq.frame(pos, size=(SIZE, SIZE)).depth)[None, None]
    pairs = []
    for o in (-1, 1):
        with np.load(seq_dir / "intermediates" / f"pair_{pos:06d}_{pos + o:06d}.npz") as z:
            pairs.append((batch.images_aug[o], z["T_src_tgt"]))
    nets = nn.Module()
    nets.depth, nets.pose = _GTDepth(depth), _GTPose(pairs)
    model = TrainModel(nets, method, LossWeights())
    return {k: float(v) for k, v in model(batch, "full", ("depth", "pose"))["losses"].items()}


def _read(seq: Path, i: int) -> np.ndarray:
    """Frame i (0-based) as (H, W, 3) float32 RGB in [0, 1], read with OpenCV."""
    return cv2.imread(str(seq / "image_02" / "data" / f"{i + 1:010d}.png"))[..., ::-1].astype(np.float32) / 255


def _bilinear(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """image (H, W, 3) sampled at (u + du, v + dv), border clamped (scipy, independent of recon)."""
    from scipy.ndimage import map_coordinates

    H, W = flow.shape[1:]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    coords = [v + flow[1], u + flow[0]]
    return np.stack([map_coordinates(image[..., c], coords, order=1, mode="nearest") for c in range(3)], axis=-1)


def _data(warped: np.ndarray, target: np.ndarray, C: np.ndarray, mask: np.ndarray) -> float:
    """The data term of warped vs clamp(target + C), masked (numpy (H, W, 3) / (3, H, W) / (H, W) in)."""
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))[None]  # noqa: E731
    refined = np.clip(target + C.transpose(1, 2, 0), 0, 1)
    return float(L.data_term(as_t(warped.transpose(2, 0, 1)), as_t(refined.transpose(2, 0, 1)),
                             as_t(mask[None]), LossWeights().ssim_alpha))


def test_oracle_calibration_explains_the_lighting_at_gt_geometry(seqs):
    seq, t = seqs["gt"], 2
    per_source = {"l1_none": [], "l1_oracle": [], "none": [], "oracle": [], "model_none": [], "model_oracle": []}
    for s in (t - 1, t + 1):
        with np.load(seq / "intermediates" / f"pair_{t:06d}_{s:06d}.npz") as z:
            flow, visible = z["flow"].astype(np.float64), z["visible"]
        target, warped, C = _read(seq, t), _bilinear(_read(seq, s), flow), expected_C(seq, t, s)
        for name, c in (("none", 0 * C), ("oracle", C)):
            residual = np.abs(np.clip(target + c.transpose(1, 2, 0), 0, 1) - warped).mean(-1)
            per_source[f"l1_{name}"].append(float(residual[visible].mean()))  # GT-visible pixels
            per_source[name].append(_data(warped, target, c, visible))
            # what the training model masks with use_in_view_mask: pixels landing inside the source image
            H, W = visible.shape
            u, v = np.arange(W)[None] + flow[0], np.arange(H)[:, None] + flow[1]
            inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
            per_source[f"model_{name}"].append(_data(warped, target, c, inside))
    mean = {k: float(np.mean(v)) for k, v in per_source.items()}
    # the L1 residual falls to the sensor-noise level (~1.2 grey levels std: mean |n| ~ 0.004) ...
    assert max(per_source["l1_oracle"]) < 0.006 and mean["l1_oracle"] < 0.3 * mean["l1_none"]
    # ... the data term (0.85 SSIM + 0.15 L1) to about half (64x64, seed 5: 0.0051 vs 0.0102): the
    # noise the oracle leaves dominates its SSIM part
    assert all(o < n for o, n in zip(per_source["oracle"], per_source["none"]))
    assert mean["oracle"] < 0.6 * mean["none"]
    # the training model at GT depth and pose gives the same numbers (mean over the two sources; its
    # 4 scales are equal here): the oracle C reaches the data term of the right pair with the right sign
    plain = dict(use_cm=False, use_visibility=False, use_ax=False, use_rs=False, use_es=False, use_in_view_mask=True)
    baseline = _gt_model_losses(seq, t, MethodConfig(use_af=False, **plain))["data"]
    oracle = _gt_model_losses(seq, t, MethodConfig(use_af=True, appearance="oracle", **plain))["data"]
    np.testing.assert_allclose([baseline, oracle], [mean["model_none"], mean["model_oracle"]], rtol=2e-3)
    assert oracle < 0.6 * baseline


def test_oracle_does_not_run_or_train_afnet(seqs):
    from nets import NetConfig, Networks

    ds = dataset(seqs["gt"])
    batch = collate([ds[0], ds[1]])
    nets = Networks(NetConfig(width=0.25, use_af=True, use_of=True))

    def refuse(*args):
        raise AssertionError("AFNet ran")

    nets.af.forward = refuse
    for name in ("af", "of"):
        for p in getattr(nets, name).parameters():
            p.requires_grad_(False)
    model = TrainModel(nets, MethodConfig(appearance="oracle", use_rs=False), LossWeights())
    out = model(batch, "full", ("depth", "pose"), with_images=True)
    assert "rs" not in out["losses"] and {"data", "ax", "es"} <= set(out["losses"])
    torch.testing.assert_close(out["images"]["af"], batch.extras["appearance_gt"][-1])  # the first source's C
    out["losses"]["total"].backward()
    assert all(p.grad is None for p in nets.af.parameters())
    assert any(p.grad is not None for p in nets.depth.parameters())


# --------------------------------------------------------------------------- (c) training smoke run
def test_oracle_af_preset_trains(seqs, tmp_path):
    cfg = load_train_config(CONFIGS / "oracle_af.yaml",
                            tiny_train_overrides(seqs["gt"], "stages.0.max_steps=1", "stages.1.max_steps=2",
                                                 "log.samples_every_steps=3"))
    init = T._init_networks(cfg, T.Dist())
    before = {k: v.clone() for k, v in init.state_dict().items()}
    res = T.train(cfg, tmp_path / "run")
    assert Path(res.final_checkpoint).is_file() and res.global_step == 3
    states = T.load_network_states(res.final_checkpoint)  # weights_only load
    assert not any(k.startswith("af.") for k in states), "AFNet is neither built nor saved"
    assert any(not torch.equal(before[k], v) for k, v in states.items() if k.startswith("depth."))
    assert "rs" not in res.last_losses and "ax" in res.last_losses
    assert (tmp_path / "run" / "samples" / "step00000003_af.png").is_file()  # the oracle C, shown as "af"
