"""Inference engines beside PyTorch's own: ONNX Runtime and OpenVINO, optional packages.

An engine runs one network's inference outputs (what ``recon.inference`` reads of it: DepthNet's
scale-0 disparity, PoseNet's axis-angle and translation) from an ONNX export of the network's
inference copy (BatchNorm folded, only the heads inference reads). recon works fully without the
packages: ``available(name)`` says whether one can be used, and every caller falls back to PyTorch.

Variants (``VARIANTS``): ``onnxruntime`` (fp32), ``openvino`` (fp32, or bf16 where the PyTorch
path runs bf16: OpenVINO's own inference-precision hint) and ``openvino-int8`` (post-training
quantisation with NNCF, calibrated on frames the caller gives; never picked by ``auto``:
``AUTO_VARIANTS``). ``measure`` times candidates
interleaved, round by round, and ``pick`` keeps the fastest whose outputs stay within
``MAX_ABS_REL`` of fp32 (``output_error``). Exports, quantised models and choices are cached in
``cache_dir()`` under keys of the weights' content (``network_digest``), the input size and
(choices) the CPU model (``choice_key``).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import os
import platform
import statistics
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np
import torch
from torch import nn

from recon import geometry
from recon.io import atomic_path, cache_root, write_json_atomic

VARIANTS: tuple[str, ...] = ("torch", "onnxruntime", "openvino", "openvino-int8")
# what ``auto`` measures besides PyTorch: not int8, whose error on held-out frames exceeded the
# tolerance (benchmarks/inference.py --engines, demo model: depth Abs Rel 0.8 % calibrated on real
# frames, 13.6 % on real frames when calibrated on synthetic ones; pose vectors 3-21 %), and which a
# gate measured on its own calibration frames would not see
AUTO_VARIANTS: tuple[str, ...] = ("onnxruntime", "openvino")
# the packages each variant needs (onnx: torch.onnx.export writes through it)
PACKAGES = {"torch": (), "onnxruntime": ("onnxruntime", "onnx"), "openvino": ("openvino", "onnx"),
            "openvino-int8": ("openvino", "nncf", "onnx")}
MAX_ABS_REL = 0.005  # an engine may move depth (or pose vectors) by at most 0.5 % from fp32
EXPORT_VERSION = 1  # bump when the exported graph changes: old cache entries are then not read
Runner = Callable[..., tuple[torch.Tensor, ...]]


def cache_dir() -> Path:
    """``$RECON_CACHE/engines`` (default ``~/.cache/recon/engines``)."""
    return cache_root() / "engines"


def missing_packages(variant: str) -> list[str]:
    """The packages ``variant`` needs that are not installed here (``torch``: none)."""
    return [p for p in PACKAGES[variant] if importlib.util.find_spec(p) is None]


def available(variant: str) -> bool:
    """True when the packages of ``variant`` import here (``torch`` always)."""
    return not missing_packages(variant)


def cpu_model() -> str:
    """The CPU's model name and its vector-extension flags that the engines' kernels key on
    (``avx2``, ``avx512*``, ``amx*``), e.g. ``"AMD EPYC | avx2 avx512_bf16 ..."``."""
    name, flags = platform.processor() or platform.machine(), ""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and name in ("", platform.machine(), platform.processor()):
            name = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = " ".join(sorted(f for f in value.split()
                                    if f == "avx2" or f.startswith(("avx512", "amx"))))
    return f"{name} | {flags}" if flags else name


def network_digest(module: nn.Module) -> str:
    """SHA-256 of a network's state dict (names, dtypes, shapes, values): the weights' content,
    so adapted weights in memory get their own cache entries."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def model_stem(digest: str, name: str, size: tuple[int, int]) -> str:
    """File stem of a network's cached exports: ``<name>-<W>x<H>-<digest[:16]>-v<EXPORT_VERSION>``."""
    return f"{name}-{size[0]}x{size[1]}-{digest[:16]}-v{EXPORT_VERSION}"


def choice_key(cpu: str, digest: str, name: str, shape: Sequence[int], threads: int, torch_precision: str) -> str:
    """The cache key of an ``auto`` choice: SHA-256 of the CPU model and flags, the weights' digest,
    the network, the input shape (B, C, H, W), the thread count, PyTorch's precision and the
    engines' package versions (a new version is measured anew)."""
    versions = {p: _version(p) for p in ("onnx", "onnxruntime", "openvino", "nncf")}
    text = json.dumps({"cpu": cpu, "digest": digest, "name": name, "shape": [int(s) for s in shape],
                       "threads": int(threads), "torch_precision": torch_precision, "torch": torch.__version__,
                       "versions": versions, "export": EXPORT_VERSION}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _version(package: str) -> str | None:
    if importlib.util.find_spec(package) is None:
        return None
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


# --------------------------------------------------------------------------- export and runners
def export_onnx(module: nn.Module, example: tuple[torch.Tensor, ...], path: Path,
                input_names: Sequence[str], output_names: Sequence[str]) -> Path:
    """Export ``module(*example)`` (float32 (B, C, H, W) inputs, batch dimension dynamic) to the
    ONNX file ``path``, written atomically (TorchScript exporter, opset 17)."""
    dynamic = {n: {0: "batch"} for n in (*input_names, *output_names)}
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), tuple(example), str(tmp), input_names=list(input_names),
                          output_names=list(output_names), dynamic_axes=dynamic, opset_version=17, dynamo=False)
    return path


def onnxruntime_runner(path: Path, threads: int) -> Runner:
    """An ONNX Runtime CPU session of ``path`` as a function of torch tensors -> float32 tensors."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = int(threads), 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # idle threads would take the
    # cores from the rest of a run (tracking, fusion run between the network calls)
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]

    def run(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        feed = {n: _numpy(x) for n, x in zip(names, inputs)}
        return tuple(torch.from_numpy(o) for o in session.run(None, feed))

    return run


def openvino_runner(path: Path, threads: int, precision: Literal["fp32", "bf16"] = "fp32") -> Runner:
    """An OpenVINO CPU model of ``path`` (ONNX or OpenVINO IR), compiled per input shape at its
    first call, as a function of torch tensors -> float32 tensors. precision: OpenVINO's
    inference-precision hint (bf16 only where the CPU has native bf16)."""
    import openvino as ov

    core = ov.Core()
    model = core.read_model(str(path))
    config = {"INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY",
              "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32"}
    compiled: dict[tuple, object] = {}

    def run(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        key = tuple(tuple(x.shape) for x in inputs)
        if key not in compiled:
            m = model.clone()
            m.reshape({m.inputs[k].get_any_name(): list(s) for k, s in enumerate(key)})
            compiled[key] = core.compile_model(m, "CPU", config)
        request = compiled[key]
        out = request([_numpy(x) for x in inputs])
        return tuple(torch.from_numpy(np.array(out[o])) for o in request.outputs)

    return run


def quantize_openvino(onnx_path: Path, calibration: Sequence[tuple[torch.Tensor, ...]], out_path: Path) -> Path:
    """Post-training int8 quantisation of the ONNX model with NNCF (per-channel weights, the
    'performance' preset: symmetric activations), calibrated on ``calibration`` (a list of input
    tuples, e.g. single frames); writes OpenVINO IR ``out_path`` (.xml + .bin) atomically."""
    import nncf
    import openvino as ov

    model = ov.Core().read_model(str(onnx_path))
    samples = [[_numpy(x) for x in inputs] for inputs in calibration]
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):  # NNCF's progress bars
        warnings.simplefilter("ignore")
        nncf.set_log_level(40)  # errors only
        quantized = nncf.quantize(model, nncf.Dataset(samples), subset_size=len(samples),
                                  preset=nncf.QuantizationPreset.PERFORMANCE)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.stem}.{os.getpid()}.xml")
    ov.save_model(quantized, str(tmp), compress_to_fp16=False)
    os.replace(tmp.with_suffix(".bin"), out_path.with_suffix(".bin"))
    os.replace(tmp, out_path)
    return out_path


def _numpy(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())


# --------------------------------------------------------------------------- measurement and choice
def output_error(name: str, out: Sequence[torch.Tensor], ref: Sequence[torch.Tensor]) -> float:
    """How far an engine's outputs are from fp32's: for ``depth`` (disparity (B, 1, H, W)) the
    Abs Rel of ``disp_to_depth`` depth, mean |d - d_ref| / d_ref; for the other networks the
    relative L2 error ||out - ref|| / ||ref|| of all outputs together (pose: axis-angle and
    translation, (B, 3) each)."""
    if name == "depth":
        d = geometry.disp_to_depth(out[0].float())[1]
        r = geometry.disp_to_depth(ref[0].float())[1]
        return float(((d - r).abs() / r).mean())
    diff = sum(float(((o.double() - r.double()) ** 2).sum()) for o, r in zip(out, ref))
    norm = sum(float((r.double() ** 2).sum()) for r in ref)
    return float(np.sqrt(diff / max(norm, 1e-300)))


@dataclass
class Measured:
    """One candidate of a measurement: seconds per call (median over rounds), error against fp32
    (``output_error``), or why it could not run."""

    variant: str
    seconds: float | None = None
    error: float | None = None
    failure: str | None = None


def measure(candidates: dict[str, Runner], inputs: tuple[torch.Tensor, ...], reference: tuple[torch.Tensor, ...],
            name: str, rounds: int = 3) -> dict[str, Measured]:
    """Time each candidate on ``inputs`` (one warm-up call each, then ``rounds`` rounds calling every
    candidate in turn: a shared machine's load hits all alike) and its ``output_error`` against
    ``reference`` (fp32 outputs for ``inputs``). A candidate that raises is recorded as failed."""
    results: dict[str, Measured] = {}
    live: dict[str, Runner] = {}
    for variant, run in candidates.items():
        try:
            out = run(*inputs)
            results[variant] = Measured(variant, error=output_error(name, out, reference))
            live[variant] = run
        except Exception as e:  # noqa: BLE001 - an engine failing on this model: not a candidate
            results[variant] = Measured(variant, failure=_one_line(e))
    times: dict[str, list[float]] = {v: [] for v in live}
    for _ in range(rounds):
        for variant, run in live.items():
            t = time.perf_counter()
            run(*inputs)
            times[variant].append(time.perf_counter() - t)
    for variant, ts in times.items():
        results[variant].seconds = statistics.median(ts)
    return results


def pick(results: dict[str, Measured], tolerance: float = MAX_ABS_REL) -> str:
    """The fastest variant whose error is within ``tolerance``; ``torch`` (PyTorch's own path,
    the baseline) is always eligible and wins ties."""
    ok = {v: m.seconds for v, m in results.items() if m.seconds is not None
          and (v == "torch" or (m.error is not None and m.error <= tolerance))}
    if not ok:
        return "torch"
    best = min(ok.values())
    return "torch" if ok.get("torch") == best else min(ok, key=ok.get)


@dataclass
class EngineDecision:
    """What runs one network: the variant, why, and what was measured (``summary.json`` records it).

    variant: "torch" | "onnxruntime" | "openvino" | "openvino-int8"; requested: the ``--engine``
    asked for; reason: "measured" | "cached" | "requested" | a fallback's cause; measured:
    candidates' seconds per batch and error against fp32 (auto only)."""

    network: str
    variant: str
    requested: str
    reason: str
    shape: list[int] = field(default_factory=list)  # (B, C, H, W) of the first call
    measured: list[Measured] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def read_choice(key: str) -> EngineDecision | None:
    """A cached ``auto`` decision, or None (missing or unreadable: measured again)."""
    path = cache_dir() / f"choice-{key}.json"
    try:
        d = json.loads(path.read_text())
        measured = [Measured(**m) for m in d["measured"]]
        return EngineDecision(d["network"], d["variant"], d["requested"], d["reason"], list(d["shape"]), measured)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_choice(key: str, decision: EngineDecision) -> None:
    write_json_atomic(cache_dir() / f"choice-{key}.json", decision.to_dict())


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:300] if text else ''}"
