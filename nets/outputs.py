"""Typed network outputs (dataclasses, not tuple-keyed dictionaries)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class DepthOutput:
    """disp[s]: (B, 1, H / 2^s, W / 2^s) sigmoid disparity in [0, 1], s = 0..3 (0 = full resolution)."""

    disp: list[torch.Tensor]

    def to(self, *args, **kwargs) -> "DepthOutput":
        return DepthOutput([d.to(*args, **kwargs) for d in self.disp])


@dataclass
class PoseOutput:
    """Relative motion T_src_tgt as Monodepth2 pose vectors.

    axis_angle: (B, 3) rad; translation: (B, 3) (network units). The matrix is
    ``recon.geometry.pose_vec_to_matrix(axis_angle, translation)``: it maps target-camera points
    into the source camera.
    """

    axis_angle: torch.Tensor
    translation: torch.Tensor

    def to(self, *args, **kwargs) -> "PoseOutput":
        return PoseOutput(self.axis_angle.to(*args, **kwargs), self.translation.to(*args, **kwargs))


@dataclass
class FlowOutput:
    """flow[s]: (B, C, H / 2^s, W / 2^s), s = 0..3.

    AFNet: C = 3, appearance flow (brightness offsets) in [-1, 1] (Tanh).
    OFNet: C = 2, optical flow (du, dv) in pixels of scale s (linear).
    """

    flow: list[torch.Tensor]

    def to(self, *args, **kwargs) -> "FlowOutput":
        return FlowOutput([f.to(*args, **kwargs) for f in self.flow])


@dataclass
class AffineOutput:
    """Per-image affine brightness: ``target ~ a * source + b``. a, b: (B, 1, 1, 1)."""

    a: torch.Tensor
    b: torch.Tensor

    def apply(self, image: torch.Tensor) -> torch.Tensor:
        """image: (B, C, H, W) -> a * image + b (not clamped)."""
        return self.a * image + self.b

    def to(self, *args, **kwargs) -> "AffineOutput":
        return AffineOutput(self.a.to(*args, **kwargs), self.b.to(*args, **kwargs))
