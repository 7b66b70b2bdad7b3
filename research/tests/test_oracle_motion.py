"""The GT-motion variant (``method.motion: oracle``, ``configs/*_gt_motion.yaml``): the GT camera
motion in place of PoseNet's, to ask whether depth learning is limited by PoseNet.

Expected motions are read from the pair files the generator writes (``T_src_tgt``, computed there
from its own trajectory), the mirrored case is checked geometrically (the flipped sample's warp is
the mirror of the unflipped one), and the model's loss is compared with the same GT geometry fed
through stub networks in mm, so the checks do not follow the code under test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from data_fixtures import tiny_train_overrides
from nets.outputs import DepthOutput
from pipelines import train as T
from pipelines.objective import TrainModel
from pipelines.train_config import MethodConfig, load_train_config
from recon import geometry
from recon.data import open_sequence
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset
from recon.errors import ReconError
from recon.losses import LossWeights
from research import oracles

from test_oracle_af import _GTDepth, _GTPose  # the GT-geometry stub networks

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SIZE = 64
UNIT = 400.0  # mm per DepthNet unit in the ablation's warm-ups
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("gt_motion")
    return generate(SynthConfig(frames=5, width=SIZE, height=SIZE, seed=3, lighting="severe"), root / "s",
                    progress=False, intermediates=True)


def dataset(seq_dir: Path, **kw) -> SnippetDataset:
    return SnippetDataset.from_sequences([open_sequence(str(seq_dir))], size=(SIZE, SIZE), extras=[oracles.MOTION_EXTRA], **kw)


def pair_motion(seq_dir: Path, target: int, source: int) -> np.ndarray:
    with np.load(seq_dir / "intermediates" / f"pair_{target:06d}_{source:06d}.npz") as z:
        return z["T_src_tgt"].astype(np.float64)


def test_dataset_gives_the_generators_motion(seq_dir):
    ds = dataset(seq_dir)
    for i, (_, pos) in enumerate(ds.items):
        sample = ds[i]
        assert set(sample.extras["motion_gt"]) == {-1, 1}
        for o in (-1, 1):
            np.testing.assert_allclose(sample.extras["motion_gt"][o].numpy(), pair_motion(seq_dir, pos, pos + o), atol=1e-9)
    assert np.linalg.norm(sample.extras["motion_gt"][1][:3, 3].numpy()) > 0.5  # mm: a real motion
    batch = collate([ds[0], ds[1]])
    assert batch.extras["motion_gt"][-1].shape == (2, 4, 4) and batch.extras["motion_gt"][-1].dtype == torch.float64
    assert torch.equal(batch.to("cpu").extras["motion_gt"][1][1], ds[1].extras["motion_gt"][1])


def test_mirrored_sample_warps_as_the_mirror_of_the_unflipped_one(seq_dir):
    plain, aug = dataset(seq_dir), dataset(seq_dir, augment=True, seed=7)
    seq = plain.items[0][0]
    seen = set()
    for epoch in range(4):
        aug.set_epoch(epoch)
        for i, (_, pos) in enumerate(aug.items):
            sample, ref = aug[i], plain[i]
            flipped = torch.equal(sample.images[0], ref.images[0].flip(-1))
            seen.add(flipped)
            depth = torch.from_numpy(seq.frame(pos, size=(SIZE, SIZE)).depth)[None, None].double()
            pix, _ = geometry.rigid_flow_pixels(depth, ref.extras["motion_gt"][1][None], ref.K[0][None].double())
            want = pix
            if flipped:  # mirror the map: pixel u of the flipped target is pixel W-1-u of the plain one
                depth = depth.flip(-1)
                want = pix.flip(2).clone()
                want[..., 0] = (SIZE - 1) - want[..., 0]
            got, _ = geometry.rigid_flow_pixels(depth, sample.extras["motion_gt"][1][None], sample.K[0][None].double())
            np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-6)
    assert seen == {True, False}


def test_model_warps_with_the_gt_motion_up_to_scale_and_never_runs_posenet(seq_dir):
    ds = dataset(seq_dir, with_depth=True)
    k, pos = 1, ds.items[1][1]
    batch = collate([ds[k]])
    seq = ds.items[k][0]
    depth_mm = torch.from_numpy(seq.frame(pos, size=(SIZE, SIZE)).depth)[None, None]
    plain = dict(use_af=False, use_cm=False, use_visibility=False, use_ax=False, use_rs=False, use_es=False)
    # reference: GT depth and motion in mm through stub networks (PoseNet path)
    nets = nn.Module()
    nets.depth = _GTDepth(depth_mm)
    nets.pose = _GTPose([(batch.images_aug[o], pair_motion(seq_dir, pos, pos + o)) for o in (-1, 1)])
    want = TrainModel(nets, MethodConfig(**plain), LossWeights())(batch, "full", ("depth", "pose"))["losses"]
    assert float(want["data"]) > 1e-3  # severe lighting: not trivially zero

    def refuse(*args):
        raise AssertionError("PoseNet ran")

    # oracle motion: the GT depth in any unit gives the same warp (the translation follows its
    # median); units kept inside DepthNet's (0.1, 150) range so the stub's sigmoid does not clamp
    nets.pose.forward = refuse
    model = TrainModel(nets, MethodConfig(motion="oracle", **plain), LossWeights())
    for unit_mm in (1.0, UNIT, 250.0):
        nets.depth = _GTDepth(depth_mm / unit_mm)
        got = model(batch, "full", ("depth",))["losses"]
        np.testing.assert_allclose(float(got["data"]), float(want["data"]), rtol=2e-4)
    # a depth of the wrong shape (relief exaggerated: depth^3, median kept) is worse: the scale is
    # taken from the GT, the shape is not
    m = depth_mm[depth_mm > 0].median()
    nets.depth = _GTDepth((depth_mm / m) ** 3 * m / UNIT)
    assert float(model(batch, "full", ("depth",))["losses"]["data"]) > 1.2 * float(want["data"])


def test_median_depth_ratio_on_gt_pixels():
    from recon.geometry import median_depth_ratio

    gt = torch.tensor([[[[0.0, 10.0], [20.0, 30.0]]], [[[0.0, 0.0], [0.0, 0.0]]]])
    depth = torch.tensor([[[[99.0, 1.0], [2.0, 4.0]]], [[[1.0, 1.0], [1.0, 1.0]]]])
    # sample 0: median of (1, 2, 4) = 2 over median of (10, 20, 30) = 20 (the unknown pixel ignored)
    np.testing.assert_allclose(median_depth_ratio(depth, gt).numpy(), [0.1, 1.0])


def test_batches_without_motion_or_depth_are_refused(seq_dir):
    nets = nn.Module()
    nets.depth = _GTDepth(torch.full((1, 1, SIZE, SIZE), 0.2))
    model = TrainModel(nets, MethodConfig(use_af=False, use_cm=False, use_visibility=False, use_ax=False,
                                          use_rs=False, motion="oracle"), LossWeights())
    plain = SnippetDataset.from_sequences([open_sequence(str(seq_dir))], size=(SIZE, SIZE))
    no_depth = dataset(seq_dir)
    for ds in (plain, no_depth):
        with pytest.raises(ValueError, match="motion_gt of every source and depth_gt"):
            model(collate([ds[0]]), "full", ("depth",))


def test_config_switches():
    cfg = load_train_config(CONFIGS / "full_gt_motion.yaml")
    assert cfg.method.motion == "oracle" and [st.train for st in cfg.stages] == [["of"], ["depth", "af"]]
    for bad, match in ((["stages.1.train=[depth,pose,af]"], "drop 'pose'"),
                       (["method.motion=gt"], "choose posenet or oracle")):
        with pytest.raises(ReconError, match=match):
            load_train_config(CONFIGS / "full_gt_motion.yaml", bad)


def test_gt_motion_preset_trains_depth_only(seq_dir, tmp_path):
    cfg = load_train_config(CONFIGS / "baseline_gt_motion.yaml",
                            tiny_train_overrides(seq_dir, "stages.0.max_steps=2"))
    init = T._init_networks(cfg, T.Dist())
    before = {k: v.clone() for k, v in init.state_dict().items()}
    res = T.train(cfg, tmp_path / "run")
    assert res.global_step == 2
    states = T.load_network_states(res.final_checkpoint)
    assert any(not torch.equal(before[k], v) for k, v in states.items() if k.startswith("depth."))
    assert all(torch.equal(before[k], v) for k, v in states.items() if k.startswith("pose."))


class _ParamDepth(nn.Module):
    """DepthNet stand-in with two parameters: depth = c * m * (gt / m) ** (1 + k) / UNIT (c: scale, k: shape)."""

    def __init__(self, depth_mm: torch.Tensor):
        super().__init__()
        self.gt, self.m = depth_mm.clamp_min(1.0), depth_mm[depth_mm > 0].median()
        self.c, self.k = nn.Parameter(torch.tensor(1.0)), nn.Parameter(torch.tensor(0.0))

    def forward(self, image):
        depth = self.c * self.m * (self.gt / self.m) ** (1 + self.k) / UNIT
        lo, hi = 1 / geometry.MAX_DEPTH, 1 / geometry.MIN_DEPTH
        return DepthOutput([(1 / depth - lo) / (hi - lo)] * 4)


def test_the_data_term_cannot_move_depthnets_scale(seq_dir):
    """The oracle translation follows DepthNet's median with its gradient, so the data term is flat
    along the depth's scale (no drift) and still pulls on its shape."""
    ds = dataset(seq_dir, with_depth=True)
    batch = collate([ds[1]])
    seq, pos = ds.items[1]
    nets = nn.Module()
    nets.depth = _ParamDepth(torch.from_numpy(seq.frame(pos, size=(SIZE, SIZE)).depth)[None, None])
    model = TrainModel(nets, MethodConfig(use_af=False, use_cm=False, use_visibility=False, use_ax=False,
                                          use_rs=False, use_es=False, motion="oracle"), LossWeights())
    with torch.no_grad():
        nets.depth.k.fill_(0.3)  # a wrong shape, so the data term has something to pull on
    model(batch, "full", ("depth",))["losses"]["data"].backward()
    g_scale, g_shape = float(nets.depth.c.grad), float(nets.depth.k.grad)
    assert abs(g_shape) > 1e-3
    assert abs(g_scale) < 1e-3 * abs(g_shape)


def test_frames_without_gt_are_refused_naming_the_sequence(seq_dir, tmp_path):
    """A user's own frames (a folder + intrinsics, no poses, no depth) cannot feed the GT motion: a
    ReconError names the sequence and the fix at construction, not mid-training."""
    import shutil

    folder = tmp_path / "own_frames"
    folder.mkdir()
    for png in sorted((seq_dir / "image_02" / "data").glob("*.png")):
        shutil.copy(png, folder / png.name)
    np.savetxt(folder / "K.txt", np.array([[0.82 * SIZE, 0, SIZE / 2], [0, 1.02 * SIZE, SIZE / 2], [0, 0, 1]]))
    seq = open_sequence(str(folder))
    SnippetDataset.from_sequences([seq], size=(SIZE, SIZE))  # fine without the oracle
    with pytest.raises(ReconError, match=r"own_frames: no GT poses for method.motion=oracle.*method.motion=posenet"):
        SnippetDataset.from_sequences([seq], size=(SIZE, SIZE), extras=[oracles.MOTION_EXTRA])
