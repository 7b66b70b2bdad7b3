"""SnippetDataset, augmentation, split files, and loading `recon synth` trees."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from recon.data import open_sequence
from recon.training.augment import (ColorJitter, adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation,
                                hsv_to_rgb, rgb_to_hsv)
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset
from recon.data.splits import SplitEntry, read_split, write_split
from recon.errors import ReconError
from data_fixtures import H, W, expected_depth, frame_bgr, write_scared

NET = (64, 48)


def rgb_of(i: int) -> np.ndarray:
    return frame_bgr(i)[0, 0, ::-1] / 255.0


@pytest.fixture
def seq(tmp_path):
    return open_sequence(str(write_scared(tmp_path / "kf", n=5)))


def test_triplets_skip_boundaries_and_hold_neighbours(seq):
    ds = SnippetDataset.from_sequences([seq], size=NET, with_depth=True)
    assert len(ds) == 3 and ds.skipped == 2  # frames 0 and 4 lack a neighbour
    s = ds[0]  # target frame 1
    assert set(s.images) == {0, -1, 1}
    for o, frame in ((0, 1), (-1, 0), (1, 2)):
        assert s.images[o].shape == (3, NET[1], NET[0])
        np.testing.assert_allclose(s.images[o].mean(dim=(1, 2)).numpy(), rgb_of(frame), atol=1e-6)
        assert s.images_aug[o] is s.images[o]
    # depth nearest-resized from 32x24 to 64x48: every 2x2 block is one source pixel
    np.testing.assert_allclose(s.depth_gt[0, ::2, ::2].numpy(), expected_depth(1), atol=1e-5)
    b = collate([ds[0], ds[1]])
    assert b.K.shape == (2, 4, 3, 3) and b.images[-1].shape == (2, 3, 48, 64) and b.depth_gt.shape == (2, 1, 48, 64)


def test_K_pyramid_at_320x256_is_normalised(tmp_path):
    kf = write_scared(tmp_path / "kf", n=3)
    ds = SnippetDataset.from_sequences([open_sequence(str(kf), None)], size=(320, 256))
    # the fixture's frame_data KL is for 1280x1024 views: K at 320x256 is KL / 4
    np.testing.assert_allclose(ds[0].K[0].numpy(), [[250, 0, 160], [0, 275, 128], [0, 0, 1]], atol=1e-4)
    from recon.data.scared import ScaredSequence

    ds = SnippetDataset.from_sequences([ScaredSequence(kf, intrinsics="normalised")], size=(320, 256))
    K = ds[0].K.numpy()
    for s in range(4):
        f = 2.0 ** -s
        np.testing.assert_allclose(K[s], [[262.4 * f, 0, 160 * f], [0, 261.12 * f, 128 * f], [0, 0, 1]], atol=1e-4)


def test_augmentation_is_deterministic_and_flips_K(tmp_path):
    kf = write_scared(tmp_path / "kf", n=4)
    s = open_sequence(str(kf))
    plain = SnippetDataset.from_sequences([s], size=NET, with_depth=True)
    aug = SnippetDataset.from_sequences([s], size=NET, with_depth=True, augment=True, seed=7)
    a1, a2 = aug[1], aug[1]
    for o in a1.images:
        assert torch.equal(a1.images_aug[o], a2.images_aug[o])
    seen = {"flip": 0, "keep": 0, "color": 0}
    K0 = plain[1].K[0].numpy()
    for epoch in range(16):
        aug.set_epoch(epoch)
        a, p = aug[1], plain[1]
        flipped = not np.allclose(a.K[0].numpy(), K0)
        if flipped:
            seen["flip"] += 1
            np.testing.assert_allclose(a.K[0, 0, 2].item(), NET[0] - 1 - K0[0, 2], atol=1e-5)
            for o in p.images:
                assert torch.equal(a.images[o], torch.flip(p.images[o], dims=[-1]))
            assert torch.equal(a.depth_gt, torch.flip(p.depth_gt, dims=[-1]))
        else:
            seen["keep"] += 1
            for o in p.images:
                assert torch.equal(a.images[o], p.images[o])
        if not torch.equal(a.images_aug[0], a.images[0]):
            seen["color"] += 1
    assert min(seen.values()) >= 2, seen  # with p = 0.5 each, 16 epochs show both outcomes
    aug.set_epoch(0)
    assert torch.equal(aug[1].images_aug[0], a1.images_aug[0])  # resume reproduces epoch 0


def test_same_jitter_for_all_frames_of_a_sample(tmp_path):
    kf = tmp_path / "kf"
    write_scared(kf, n=3)
    for i in range(3):  # identical frames: the augmented frames must stay identical
        cv2.imwrite(str(kf / "image_02" / "data" / f"{i + 1:010d}.png"), np.random.default_rng(0).integers(
            0, 255, (H, W, 3), dtype=np.uint8))
    ds = SnippetDataset.from_sequences([open_sequence(str(kf))], size=NET, augment=True)
    colored = 0
    for epoch in range(8):
        ds.set_epoch(epoch)
        s = ds[0]
        assert torch.equal(s.images_aug[-1], s.images_aug[0]) and torch.equal(s.images_aug[1], s.images_aug[0])
        colored += not torch.equal(s.images_aug[0], s.images[0])
    assert colored > 0


def test_colour_ops_match_closed_forms_and_opencv_hsv():
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, (3, 6, 7)).astype(np.float32)
    t = torch.from_numpy(img)
    np.testing.assert_allclose(adjust_brightness(t, 1.15).numpy(), np.clip(img * 1.15, 0, 1), atol=1e-6)
    gray = 0.2989 * img[0] + 0.587 * img[1] + 0.114 * img[2]
    np.testing.assert_allclose(adjust_contrast(t, 0.85).numpy(), np.clip(0.85 * img + 0.15 * gray.mean(), 0, 1),
                               atol=1e-6)
    np.testing.assert_allclose(adjust_saturation(t, 1.2).numpy(), np.clip(1.2 * img - 0.2 * gray, 0, 1), atol=1e-6)
    hsv_cv = cv2.cvtColor(np.ascontiguousarray(img.transpose(1, 2, 0)), cv2.COLOR_RGB2HSV)  # H in degrees
    hsv = rgb_to_hsv(t).numpy().transpose(1, 2, 0)
    np.testing.assert_allclose(hsv[..., 0] * 360, hsv_cv[..., 0], atol=1e-3)
    np.testing.assert_allclose(hsv[..., 1:], hsv_cv[..., 1:], atol=1e-5)
    np.testing.assert_allclose(hsv_to_rgb(rgb_to_hsv(t)).numpy(), img, atol=1e-5)
    shifted = hsv_cv.copy()
    shifted[..., 0] = (shifted[..., 0] + 0.07 * 360) % 360
    expected = cv2.cvtColor(shifted, cv2.COLOR_HSV2RGB).transpose(2, 0, 1)
    np.testing.assert_allclose(adjust_hue(t, 0.07).numpy(), expected, atol=1e-4)
    j = ColorJitter.sample(torch.Generator().manual_seed(3))
    assert 0.8 <= j.brightness <= 1.2 and 0.8 <= j.contrast <= 1.2 and 0.8 <= j.saturation <= 1.2
    assert -0.1 <= j.hue <= 0.1 and sorted(j.order) == [0, 1, 2, 3]


def test_split_file_reference_format(tmp_path):
    write_scared(tmp_path / "scared" / "dataset3" / "keyframe4", n=5)
    write_scared(tmp_path / "scared" / "dataset_1" / "keyframe_2", n=4)  # download-style names
    split = tmp_path / "train_files.txt"
    split.write_text("dataset3/keyframe4 3 l\ndataset3/keyframe4 1 l\n\ndataset1/keyframe2 2 l\n")
    assert read_split(split)[0] == SplitEntry("dataset3/keyframe4", 3, "l")
    ds = SnippetDataset.from_split(split, data_root=tmp_path, size=NET)
    assert len(ds) == 2 and ds.skipped == 1  # PNG 1 has no predecessor
    s = ds[0]  # PNG 3 of dataset3/keyframe4: sequence position 2, neighbours PNG 2 and 4
    for o, png in ((0, 3), (-1, 2), (1, 4)):
        np.testing.assert_allclose(s.images[o].mean(dim=(1, 2)).numpy(), rgb_of(png - 1), atol=1e-6)
    out = write_split(tmp_path / "copy.txt", read_split(split))
    assert out.read_text().splitlines()[0] == "dataset3/keyframe4 3 l"

    split.write_text("dataset3/keyframe4 3 r\n")
    with pytest.raises(ReconError, match="image_03"):
        SnippetDataset.from_split(split, data_root=tmp_path)
    split.write_text("dataset3/keyframe4 30 l\n")
    with pytest.raises(ReconError, match="frame 30 of dataset3/keyframe4"):
        SnippetDataset.from_split(split, data_root=tmp_path)
    split.write_text("dataset3/keyframe4 x l\n")
    with pytest.raises(ReconError, match=r"train_files.txt:1: malformed split line"):
        read_split(split)


# --------------------------------------------------------------------------- recon synth trees
synth = pytest.importorskip("recon.synth", reason="recon.synth (helper A) not in the tree yet")


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthroot")
    kf = root / "scared" / "dataset1" / "keyframe1"
    synth.generate(synth.SynthConfig(width=64, height=48, frames=5), kf, progress=False)
    (root / "synthetic").mkdir()
    (root / "synthetic" / "demo").symlink_to(kf, target_is_directory=True)
    return root


def test_synth_tree_loads_through_scared_loader(synth_root):
    for spec in ("scared/d1k1", "synthetic/demo"):
        seq = open_sequence(spec, synth_root)
        assert seq.layout == "scared" and len(seq) == 5 and seq.has_depth and seq.has_poses
        assert seq.gt_mesh_path is not None and seq.gt_mesh_path.name == "gt_mesh.ply"
        K = seq.intrinsics
        assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == pytest.approx((0.82 * 64, 1.02 * 48, 32, 24, 64, 48))
        K320 = seq.frame(0, size=(320, 256)).intrinsics
        assert (K320.fx, K320.fy, K320.cx, K320.cy) == pytest.approx((262.4, 261.12, 160, 128))
        f = seq.frame(2)
        assert f.image.shape == (48, 64, 3) and f.depth_valid.mean() > 0.5
        np.testing.assert_allclose(seq.frame(0).T_world_cam, np.eye(4), atol=1e-9)  # world = first camera


def test_synth_tree_loads_through_split_file(synth_root, tmp_path):
    split = tmp_path / "test_files.txt"
    split.write_text("dataset1/keyframe1 2 l\ndataset1/keyframe1 4 l\n")
    ds = SnippetDataset.from_split(split, data_root=synth_root, with_depth=True)
    assert len(ds) == 2
    s = ds[1]
    assert s.images[0].shape == (3, 256, 320) and s.depth_gt.shape == (1, 256, 320)
    np.testing.assert_allclose(s.K[0].numpy(), [[262.4, 0, 160], [0, 261.12, 128], [0, 0, 1]], atol=1e-3)
    seq = open_sequence("scared/d1k1", synth_root)
    np.testing.assert_allclose(s.images[-1].numpy().transpose(1, 2, 0), seq.frame(2, size=(320, 256)).image)


def test_synth_download_layout_matches_extracted(synth_root, tmp_path):
    dl = synth.generate(synth.SynthConfig(width=64, height=48, frames=5, layout="scared-download"), tmp_path / "dl",
                        progress=False)
    a, b = open_sequence(str(synth_root / "scared" / "dataset1" / "keyframe1")), open_sequence(str(dl))
    assert b.layout == "scared-download" and len(b) == len(a) and b.intrinsics == a.intrinsics
    for i in range(len(a)):
        fa, fb = a.frame(i), b.frame(i)
        np.testing.assert_array_equal(fb.depth, fa.depth)  # TIFF in a tar: lossless
        np.testing.assert_allclose(fb.T_world_cam, fa.T_world_cam, atol=1e-9)
        assert np.abs(fb.image - fa.image).mean() < 0.03  # video: lossy
