"""Networks of AF-SfMLearner. Plain nn.Modules: no files, no CLI, no state between calls."""

from nets.decoders import NUM_SCALES, PoseDecoder, PyramidDecoder
from nets.model import (AffineBrightnessNet, AppearanceFlowNet, DepthNet, NetConfig, Networks, OpticalFlowNet,
                        PoseNet)
from nets.outputs import AffineOutput, DepthOutput, FlowOutput, PoseOutput
from nets.resnet import ResNetEncoder

__all__ = [
    "NUM_SCALES", "PoseDecoder", "PyramidDecoder", "AffineBrightnessNet", "AppearanceFlowNet", "DepthNet",
    "NetConfig", "Networks", "OpticalFlowNet", "PoseNet", "AffineOutput", "DepthOutput", "FlowOutput",
    "PoseOutput", "ResNetEncoder",
]
