"""Decoders: the Monodepth2 depth decoder (also AFNet's and OFNet's, paper Table 1) and the
Monodepth2 pose decoder.

Module names are the project's own and stable (``upconv.<level>``, ``iconv.<level>``,
``heads.<scale>``; ``squeeze``, ``conv1``, ``conv2``, ``head``). The mapping to the reference
implementation's key names (``decoder.0`` ... ``decoder.13``, ``net.0`` ... ``net.3``) lives in
``recon.checkpoints`` only.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from nets.resnet import scaled

DECODER_CHANNELS = (16, 32, 64, 128, 256)  # per level 0..4 (level l at stride 2^l)
NUM_SCALES = 4


def reflect_pad_cat(parts: list[torch.Tensor]) -> torch.Tensor:
    """``F.pad(torch.cat(parts, 1), (1, 1, 1, 1), mode="reflect")`` as copies into one buffer.

    parts: (B, C_i, H, W) tensors, H, W >= 2. Returns (B, sum C_i, H + 2, W + 2) in the memory
    format of ``parts[0]``. Same values; on channels_last CPU tensors aten's
    reflection_pad2d and cat were a third of a decoder's time (~5x slower than these copies).
    Under autograd the copies' backward (a full-buffer clone per in-place copy) is the slower
    one, so there torch's own cat + pad run instead (measured: stage-2 training step 1.13-1.23 vs
    0.93-0.98 samples/s with the copies). Traced by ``torch.compile`` (the training option
    ``device.compile_networks``) the padding is a concatenation of edge slices instead
    (``_reflect_pad1``): the same values, and a backward of slice additions that inductor fuses
    (with ``F.pad`` there the compiled stage-2 step's backward took 2.6 s against 2.0 s, one thread).
    """
    if torch.compiler.is_compiling():
        return _reflect_pad1(torch.cat(parts, 1) if len(parts) > 1 else parts[0])
    if torch.is_grad_enabled() and any(p.requires_grad for p in parts):
        x = torch.cat(parts, 1) if len(parts) > 1 else parts[0]
        # CPU autocast runs reflection_pad2d in float32: a bf16 activation would be cast up, padded
        # and cast back down by the convolution (the casts' backward was ~0.5 s of a stage-2 step).
        # Padding only copies values, so it runs in the activation's own dtype; the same values.
        with torch.autocast(x.device.type, enabled=False):
            return F.pad(x, (1, 1, 1, 1), mode="reflect")
    x0 = parts[0]
    B, _, H, W = x0.shape
    nhwc = x0.is_contiguous(memory_format=torch.channels_last) and not x0.is_contiguous()
    fmt = torch.channels_last if nhwc else torch.contiguous_format
    out = torch.empty((B, sum(p.shape[1] for p in parts), H + 2, W + 2), dtype=x0.dtype, device=x0.device,
                      memory_format=fmt)
    c = 0
    for p in parts:
        out[:, c:c + p.shape[1], 1:-1, 1:-1] = p
        c += p.shape[1]
    out[:, :, 0, 1:-1] = out[:, :, 2, 1:-1]  # reflection: row -1 mirrors row 1
    out[:, :, -1, 1:-1] = out[:, :, -3, 1:-1]
    out[:, :, :, 0] = out[:, :, :, 2]
    out[:, :, :, -1] = out[:, :, :, -3]
    return out


def _reflect_pad1(x: torch.Tensor) -> torch.Tensor:
    """Reflection padding by 1 of (B, C, H, W), H, W >= 2, as concatenated edge slices: row -1
    mirrors row 1, row H mirrors row H-2 (likewise columns) -> (B, C, H + 2, W + 2)."""
    x = torch.cat([x[..., 1:2, :], x, x[..., -2:-1, :]], dim=-2)
    return torch.cat([x[..., :, 1:2], x, x[..., :, -2:-1]], dim=-1)


class ConvBlock(nn.Module):
    """3x3 convolution (reflection padding) + ELU; ``forward`` takes the channel-concatenated
    inputs as a list (the decoder's upsampled features and skip connection)."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3, padding=0)  # padded by reflect_pad_cat
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
        return self.nonlin(self.conv(reflect_pad_cat(x if isinstance(x, list) else [x])))


class Head(nn.Conv2d):
    """3x3 output convolution with reflection (``reflect_pad_cat``) or zero padding."""

    def __init__(self, in_ch: int, out_ch: int, padding: Literal["reflect", "zeros"]):
        super().__init__(in_ch, out_ch, 3, padding=0 if padding == "reflect" else 1)
        self.reflect = padding == "reflect"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(reflect_pad_cat([x]) if self.reflect else x)


class PyramidDecoder(nn.Module):
    """U-Net decoder over a 5-level encoder pyramid with output heads at scales 0..3.

    For level l = 4..0: ``upconv[l]`` (3x3 + ELU), nearest x2 upsampling, concatenation with
    encoder feature l-1 (none at level 0), ``iconv[l]`` (3x3 + ELU); at levels 0..3 a head
    (3x3 conv to ``out_channels``) then ``activation``. Channels 16, 32, 64, 128, 256 at width 1.

    head_padding: "reflect" (depth, AFNet) or "zeros" (OFNet's plain heads).
    forward(features: 5 tensors from ``ResNetEncoder``) -> list of 4 (B, out_channels,
    H / 2^s, W / 2^s), s = 0..3.
    """

    def __init__(self, num_ch_enc: list[int], out_channels: int,
                 activation: Literal["sigmoid", "tanh", "linear"], head_padding: Literal["reflect", "zeros"] = "reflect",
                 width: float = 1.0):
        super().__init__()
        ch = [scaled(c, width) for c in DECODER_CHANNELS]
        self.activation = activation
        self.upconv = nn.ModuleList()
        self.iconv = nn.ModuleList()
        for level in range(5):
            in_up = num_ch_enc[-1] if level == 4 else ch[level + 1]
            self.upconv.append(ConvBlock(in_up, ch[level]))
            in_i = ch[level] + (num_ch_enc[level - 1] if level > 0 else 0)
            self.iconv.append(ConvBlock(in_i, ch[level]))
        self.heads = nn.ModuleList(Head(ch[s], out_channels, head_padding) for s in range(NUM_SCALES))

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        outputs: list[torch.Tensor | None] = [None] * NUM_SCALES
        x = features[-1]
        for level in range(4, -1, -1):
            x = self.upconv[level](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            x = self.iconv[level]([x, features[level - 1]] if level > 0 else [x])
            if level < NUM_SCALES:
                y = self.heads[level](x)
                if self.activation == "sigmoid":
                    y = torch.sigmoid(y)
                elif self.activation == "tanh":
                    y = torch.tanh(y)
                outputs[level] = y
        return outputs  # type: ignore[return-value]


class PoseDecoder(nn.Module):
    """Monodepth2 pose decoder for one stacked pair.

    ``squeeze`` 1x1 C->256, ReLU, ``conv1`` 3x3 256->256, ReLU, ``conv2`` 3x3 256->256, ReLU,
    ``head`` 1x1 256->12, mean over space, times ``scale``; viewed as (B, 2, 1, 6) like the
    reference, of which only frame 0 is used: returns (B, 6) = (axis-angle 3, translation 3).
    scale: 0.001 for AF-SfMLearner weights, 0.01 for Monodepth2's. rotation_scale: the axis-angle's
    own multiplier (None: ``scale``, as in both references). The translation's unit follows the
    depth's, which training is free to choose, but the rotation is in radians: a separate scale
    lets the raw outputs of both be O(1) for a given motion (a departure, for experiments).
    """

    def __init__(self, in_channels: int, width: float = 1.0, scale: float = 0.001,
                 rotation_scale: float | None = None):
        super().__init__()
        ch = scaled(256, width)
        self.scale = scale
        self.rotation_scale = rotation_scale
        self.squeeze = nn.Conv2d(in_channels, ch, 1)
        self.conv1 = nn.Conv2d(ch, ch, 3, 1, 1)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1)
        self.head = nn.Conv2d(ch, 6 * 2, 1)
        self.relu = nn.ReLU()

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.squeeze(feature))
        x = self.relu(self.conv1(x))
        x = self.relu(self.conv2(x))
        x = self.head(x).mean(dim=(2, 3))
        vec = (self.scale * x).view(-1, 2, 6)[:, 0]
        if self.rotation_scale is None:
            return vec
        rot = (self.rotation_scale * x).view(-1, 2, 6)[:, 0, :3]
        return torch.cat([rot, vec[:, 3:]], dim=1)
