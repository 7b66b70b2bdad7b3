"""Decoder padding under bf16 autocast with gradients (training): the reflection padding runs in
the activation's dtype (CPU autocast would run it in float32, casting every activation up and
back), giving the convolution the same values; checked against the plain autocast path
(``F.pad`` inside the autocast region), written out here."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from nets.decoders import ConvBlock, reflect_pad_cat


def _plain_block(block: ConvBlock, parts: list[torch.Tensor]) -> torch.Tensor:
    return block.nonlin(block.conv(F.pad(torch.cat(parts, 1), (1, 1, 1, 1), mode="reflect")))


def test_padding_keeps_bf16_and_the_block_matches_the_plain_autocast_path():
    torch.manual_seed(0)
    block = ConvBlock(12, 8)
    a = torch.randn(2, 8, 9, 11).to(torch.bfloat16).requires_grad_()
    b = torch.randn(2, 4, 9, 11).to(torch.bfloat16).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        padded = reflect_pad_cat([a, b])
        assert padded.dtype == torch.bfloat16 and padded.shape == (2, 12, 11, 13)
        with torch.autocast("cpu", enabled=False):
            ref_pad = F.pad(torch.cat([a, b], 1).float(), (1, 1, 1, 1), mode="reflect")
        assert torch.equal(padded.float(), ref_pad)  # copies only: the values are exact
        out = block([a, b])
        ref = _plain_block(block, [a, b])
    assert out.dtype == ref.dtype == torch.bfloat16
    assert torch.equal(out, ref)
    g = torch.randn_like(out, dtype=torch.float32).to(out.dtype)
    grads = torch.autograd.grad(out, [a, b, block.conv.weight], g)
    ref_grads = torch.autograd.grad(ref, [a, b, block.conv.weight], g)
    for x, y in zip(grads, ref_grads):
        assert x.dtype == y.dtype
        # the border pixels' reflected gradients are summed in bf16 instead of float32: one bf16
        # rounding of the summands (a cancelling sum can lose more of itself, not more than that)
        scale = float(y.float().abs().max())
        torch.testing.assert_close(x.float(), y.float(), rtol=2 ** -7, atol=2 ** -7 * scale)
        interior = (slice(None), slice(None), slice(2, -2), slice(2, -2))
        if x.dim() == 4:  # away from the border the gradients are the same bits
            assert torch.equal(x[interior], y[interior])


def test_fp32_training_path_is_unchanged():
    torch.manual_seed(1)
    block = ConvBlock(6, 4)
    x = torch.randn(1, 6, 7, 5, requires_grad=True)
    out, ref = block([x]), _plain_block(block, [x])
    assert torch.equal(out, ref)
    g = torch.randn_like(out)
    assert torch.equal(torch.autograd.grad(out, x, g)[0], torch.autograd.grad(ref, x, g)[0])
