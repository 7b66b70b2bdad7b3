"""Training with a field of view (``data.mask``): masked pixels are 0 in every image, the sample's
valid mask is the field of view eroded by one pixel and mirrored with the frames, and a batch of
masked and unmasked samples stacks all-ones for the unmasked."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recon.data import open_sequence
from recon.synth import SynthConfig, generate
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset

W, H = 64, 48


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("tm")
    a = generate(SynthConfig(frames=4, width=W, height=H, seed=1), root / "a", progress=False)
    b = generate(SynthConfig(frames=4, width=W, height=H, seed=2), root / "b", progress=False)
    return open_sequence(str(a)), open_sequence(str(b))


def _disc():
    yy, xx = np.mgrid[:H, :W]
    return (xx - 20.0) ** 2 + (yy - 24.0) ** 2 < 18.0 ** 2  # off-centre: a flip moves it


def test_masked_pixels_are_zero_and_left_out(seqs):
    a, _ = seqs
    ds = SnippetDataset.from_sequences([a], size=(W, H), masks=lambda s: _disc())
    s = ds[0]
    m = torch.from_numpy(_disc())
    for img in list(s.images.values()) + list(s.images_aug.values()):
        assert float(img[:, ~m].abs().max()) == 0.0 and float(img[:, m].abs().max()) > 0
    eroded = s.valid_mask[0].bool()
    assert not eroded[~m].any() and eroded.sum() < m.sum()  # inside the disc, one pixel less
    # a pixel one step inside the edge is dropped, the centre kept
    assert eroded[24, 20] and not eroded[24, 20 - 17]


def test_the_mask_is_mirrored_with_the_frames(seqs):
    a, _ = seqs
    ds = SnippetDataset.from_sequences([a], size=(W, H), augment=True, seed=0, masks=lambda s: _disc())
    flipped = None
    for i in range(len(ds)):
        for epoch in range(6):
            ds.set_epoch(epoch)
            s = ds[i]
            if bool(s.valid_mask[0, 24, W - 1 - 20]) and not bool(s.valid_mask[0, 24, 5]):
                flipped = s
                break
        if flipped is not None:
            break
    assert flipped is not None, "no flipped draw"
    m = torch.from_numpy(_disc()[:, ::-1].copy())
    assert float(flipped.images[0][:, ~m].abs().max()) == 0.0


def test_mixed_batch_stacks_ones_for_unmasked(seqs):
    a, b = seqs
    ds = SnippetDataset.from_sequences([a, b], size=(W, H), masks=lambda s: _disc() if s is a else None)
    first_b = next(i for i, (s, _) in enumerate(ds.items) if s is b)
    batch = collate([ds[0], ds[first_b]])
    assert batch.valid_mask.shape == (2, 1, H, W)
    assert float(batch.valid_mask[1].min()) == 1.0 and float(batch.valid_mask[0].min()) == 0.0
    assert collate([ds[first_b]]).valid_mask is None


def test_mask_of_the_wrong_size_is_refused(seqs):
    from recon.errors import ReconError

    a, _ = seqs
    with pytest.raises(ReconError, match="training at 64x48"):
        SnippetDataset.from_sequences([a], size=(W, H), masks=lambda s: np.ones((10, 10), bool) & False)
