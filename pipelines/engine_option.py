"""The ``--engine`` option, declared once for the commands that run the networks (``recon run``,
``recon predict``): what runs DepthNet and PoseNet on CPU (``recon.engines``)."""

from __future__ import annotations

from typing import Literal, get_args

from recon.cliargs import option

EngineName = Literal["torch", "auto", "onnxruntime", "openvino", "openvino-int8"]
ENGINE_NAMES: tuple[str, ...] = get_args(EngineName)
ENGINE_HELP = ("what runs DepthNet and PoseNet on CPU: torch = PyTorch (--precision, --compile); auto = the "
               "fastest of PyTorch, ONNX Runtime and OpenVINO here whose depth stays within 0.5 % Abs Rel of fp32, "
               "measured on the first batch and cached per CPU model and weights ($RECON_CACHE/engines); "
               "onnxruntime, openvino (bf16 where --precision resolves to bf16), openvino-int8 (NNCF int8 "
               "calibrated on the first batch; measured up to 0.8 % depth Abs Rel from fp32): that engine, "
               "needs its package (pip install onnxruntime / openvino nncf), else PyTorch with a notice")


def engine_option():
    """The ``--engine`` field (default ``torch``)."""
    return option("torch", ENGINE_HELP)
