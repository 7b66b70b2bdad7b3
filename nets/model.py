"""The AF-SfMLearner sub-networks and the ``Networks`` bundle built from ``NetConfig``.

* DepthNet (structure module): ResNet encoder + Monodepth2 depth decoder, sigmoid disparity.
* PoseNet (motion module): ResNet encoder on [source, target] + Monodepth2 pose decoder.
* AFNet (appearance module): ResNet-18 encoder on [registered source, target] + the paper's
  Table 1 decoder with 3-channel Tanh heads (appearance flow C).
* OFNet (correspondence module): ResNet-18 encoder on [source, target] + the same decoder with
  2-channel linear heads (optical flow, pixels).
* Affine (optional, ablations): a D3VO-style per-image affine brightness ``a, b``.

Difference from the paper: its Section 3 describes AFNet's/OFNet's encoder as a plain
pyramid of stride-2 conv blocks; the reference implementation (and its released
``transform_encoder.pth`` / ``position_encoder.pth``) uses a ResNet-18 encoder on the
6-channel pair, which is what is built here so released weights load. The decoders follow
Table 1 (which equals the Monodepth2 depth decoder: 256, 128, 64, 32, 16 channels, nearest
upsampling, skips, 3x3 ELU convs) except that, as in the reference, iconv1 also receives the
stem feature (econv1 at stride 2) and all convs except OFNet's heads use reflection padding.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import nn

from nets.decoders import PoseDecoder, PyramidDecoder
from nets.outputs import AffineOutput, DepthOutput, FlowOutput, PoseOutput
from nets.resnet import ResNetEncoder, scaled


@dataclass
class NetConfig:
    """Architecture of the networks (all that is needed to rebuild them from a state dict)."""

    num_layers: int = 18
    """ResNet depth of the DepthNet and PoseNet encoders (18, 34 or 50)."""
    width: float = 1.0
    """Channel multiplier for every network (1.0 = the paper's sizes; <1 for small CPU models)."""
    use_af: bool = True
    """Build AFNet (appearance flow)."""
    use_of: bool = True
    """Build OFNet (optical flow)."""
    use_affine: bool = False
    """Build the D3VO-style affine brightness network (ablations)."""
    flow_num_layers: int = 18
    """ResNet depth of the AFNet/OFNet encoders (the reference uses 18)."""
    pose_scale: float = 0.001
    """PoseNet output multiplier: 0.001 for AF-SfMLearner weights, 0.01 for Monodepth2's."""
    pose_rotation_scale: float | None = None
    """Multiplier of PoseNet's axis-angle outputs alone (None: ``pose_scale``, as both references).
    A departure for experiments: the rotation is in radians while the translation's unit follows
    the depth's, so one scale can leave the rotation's raw outputs far larger than the translation's."""
    normalize_input: bool = False
    """Normalise inputs as (x - 0.45) / 0.225 inside the encoders (Monodepth2's own weights
    expect this; AF-SfMLearner's take RGB in [0, 1] as is)."""


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.shape != b.shape or a.dim() != 4 or a.shape[1] != 3:
        raise ValueError(f"expected two (B, 3, H, W) images of equal shape, got {tuple(a.shape)} and {tuple(b.shape)}")


class _Encoder(ResNetEncoder):
    """ResNetEncoder with the optional Monodepth2 input normalisation (no parameters)."""

    def __init__(self, num_layers: int, num_input_images: int, width: float, normalize_input: bool):
        super().__init__(num_layers, num_input_images, width)
        self.normalize_input = normalize_input

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if self.normalize_input:
            x = (x - 0.45) / 0.225
        return super().forward(x)


class DepthNet(nn.Module):
    """forward(image: (B, 3, H, W) RGB [0, 1], H, W multiples of 32) -> DepthOutput."""

    def __init__(self, num_layers: int = 18, width: float = 1.0, normalize_input: bool = False):
        super().__init__()
        self.encoder = _Encoder(num_layers, 1, width, normalize_input)
        self.decoder = PyramidDecoder(self.encoder.num_ch_enc, 1, "sigmoid", "reflect", width)

    def forward(self, image: torch.Tensor) -> DepthOutput:
        return DepthOutput(self.decoder(self.encoder(image)))


class PoseNet(nn.Module):
    """forward(source, target: (B, 3, H, W)) -> PoseOutput of T_src_tgt (channels [source, target])."""

    def __init__(self, num_layers: int = 18, width: float = 1.0, scale: float = 0.001, normalize_input: bool = False,
                 rotation_scale: float | None = None):
        super().__init__()
        self.encoder = _Encoder(num_layers, 2, width, normalize_input)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1], width, scale, rotation_scale)

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> PoseOutput:
        _check_pair(source, target)
        vec = self.decoder(self.encoder(torch.cat([source, target], dim=1))[-1])
        return PoseOutput(axis_angle=vec[:, :3], translation=vec[:, 3:])


class AppearanceFlowNet(nn.Module):
    """AFNet. forward(registered_source, target: (B, 3, H, W)) -> FlowOutput, 3 channels in [-1, 1]."""

    def __init__(self, num_layers: int = 18, width: float = 1.0, normalize_input: bool = False):
        super().__init__()
        self.encoder = _Encoder(num_layers, 2, width, normalize_input)
        self.decoder = PyramidDecoder(self.encoder.num_ch_enc, 3, "tanh", "reflect", width)

    def forward(self, registered_source: torch.Tensor, target: torch.Tensor) -> FlowOutput:
        _check_pair(registered_source, target)
        return FlowOutput(self.decoder(self.encoder(torch.cat([registered_source, target], dim=1))))


class OpticalFlowNet(nn.Module):
    """OFNet. forward(source, target: (B, 3, H, W)) -> FlowOutput, 2 channels (du, dv), pixels.

    The flow at target pixel p points to where p is found in the source, so
    ``recon.geometry.warp_by_flow(source, flow)`` registers the source onto the target (how
    the scales are used in training: see ``recon.losses``). Heads are plain zero-padded 3x3 convs initialised with
    N(0, 1e-5) weights and zero bias, so training starts from (almost) zero flow.
    """

    def __init__(self, num_layers: int = 18, width: float = 1.0, normalize_input: bool = False):
        super().__init__()
        self.encoder = _Encoder(num_layers, 2, width, normalize_input)
        self.decoder = PyramidDecoder(self.encoder.num_ch_enc, 2, "linear", "zeros", width)
        for head in self.decoder.heads:
            nn.init.normal_(head.weight, 0.0, 1e-5)
            nn.init.zeros_(head.bias)

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> FlowOutput:
        _check_pair(source, target)
        return FlowOutput(self.decoder(self.encoder(torch.cat([source, target], dim=1))))


class AffineBrightnessNet(nn.Module):
    """D3VO-style affine brightness: per-pair scalars with ``target ~ a * source + b``.

    A tiny stride-2 conv encoder on [source, target] (6 channels), global average pooling and
    a linear head. ``a = exp(max_log_a * tanh(.))`` (so a > 0, within [1/e^0.5, e^0.5] by
    default), ``b = max_b * tanh(.)``. The head starts at zero: a = 1, b = 0 (identity).
    forward(source, target: (B, 3, H, W)) -> AffineOutput(a, b: (B, 1, 1, 1)).
    """

    def __init__(self, width: float = 1.0, max_log_a: float = 0.5, max_b: float = 0.2):
        super().__init__()
        chans = [6] + [scaled(c, width) for c in (16, 32, 64, 64)]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, 3, 2, 1), nn.ReLU(inplace=True)]
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(chans[-1], 2)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.max_log_a = max_log_a
        self.max_b = max_b

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> AffineOutput:
        _check_pair(source, target)
        x = self.features(torch.cat([source, target], dim=1)).mean(dim=(2, 3))
        raw = self.head(x)
        a = torch.exp(self.max_log_a * torch.tanh(raw[:, 0]))
        b = self.max_b * torch.tanh(raw[:, 1])
        return AffineOutput(a=a.view(-1, 1, 1, 1), b=b.view(-1, 1, 1, 1))


_INIT_FILLS = ("uniform_", "normal_", "trunc_normal_", "constant_", "ones_", "zeros_", "eye_", "dirac_",
               "xavier_uniform_", "xavier_normal_", "kaiming_uniform_", "kaiming_normal_", "orthogonal_", "sparse_")
_init_lock = threading.Lock()


@contextmanager
def weights_left_unset() -> Iterator[None]:
    """While modules are built in this thread, ``torch.nn.init``'s fills do nothing: parameters keep
    ``torch.empty``'s contents (garbage) until a state dict overwrites them. Other threads still get
    the real fills. The random init of the full-width DepthNet + PoseNet costs ~0.3 s of CPU (two
    thirds of it uniform_/normal_ in ``reset_parameters``), wasted when a checkpoint follows."""
    me = threading.get_ident()

    def unless_here(fill):
        def fill_elsewhere(tensor, *args, **kwargs):
            return tensor if threading.get_ident() == me else fill(tensor, *args, **kwargs)
        return fill_elsewhere

    with _init_lock:  # one patcher at a time, so the originals are restored in order
        saved = {name: getattr(nn.init, name) for name in _INIT_FILLS if hasattr(nn.init, name)}
        try:
            for name, fill in saved.items():
                setattr(nn.init, name, unless_here(fill))
            yield
        finally:
            for name, fill in saved.items():
                setattr(nn.init, name, fill)


class Networks(nn.Module):
    """All sub-networks of one model: ``depth``, ``pose`` and the optional ``af``, ``of``, ``affine``
    (None when disabled in the config). Holds no state between calls.

    init_weights=False: parameters are left uninitialised (``weights_left_unset``), for a caller
    that loads every sub-network's state dict strictly right after (``recon.checkpoints``).
    """

    NAMES = ("depth", "pose", "af", "of", "affine")

    def __init__(self, config: NetConfig | None = None, init_weights: bool = True):
        super().__init__()
        cfg = config or NetConfig()
        self.config = cfg
        with nullcontext() if init_weights else weights_left_unset():
            self.depth = DepthNet(cfg.num_layers, cfg.width, cfg.normalize_input)
            self.pose = PoseNet(cfg.num_layers, cfg.width, cfg.pose_scale, cfg.normalize_input,
                                cfg.pose_rotation_scale)
            self.af = AppearanceFlowNet(cfg.flow_num_layers, cfg.width, cfg.normalize_input) if cfg.use_af else None
            self.of = OpticalFlowNet(cfg.flow_num_layers, cfg.width, cfg.normalize_input) if cfg.use_of else None
            self.affine = AffineBrightnessNet(cfg.width) if cfg.use_affine else None

    def present(self) -> dict[str, nn.Module]:
        """name -> sub-network, for the ones that exist (in ``NAMES`` order)."""
        return {n: getattr(self, n) for n in self.NAMES if getattr(self, n) is not None}
