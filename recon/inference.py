"""Fast inference with trained networks: the fastest correct path per device.

``Predictor`` runs the networks under ``torch.inference_mode`` in batches. The fast path
("bf16" on CPUs with AVX512-BF16/AMX, "bf16"/"fp16" on CUDA) runs an inference-only copy of
each network with BatchNorm folded into the preceding convolutions, weights and activations
in the reduced precision and channels_last memory layout (casting the whole network measured
faster here than ``torch.autocast``, which re-casts the weights on every call; keeping the heads
in float32 cost ~20% speed for little accuracy). "fp32" runs the same inference copy in float32:
the networks' own arithmetic up to rounding (folding moves outputs by ~2e-7 relative), and on a
CPU without bf16 1.2-1.6x the networks as they are (``benchmarks/layer_profile.py``: unfolded
BatchNorm, an NCHW layout oneDNN reorders around every convolution, and the three coarse heads
inference never reads). Every output is float32 (poses float64) on the input's device.
``Predictor(compile=True)`` additionally runs full batches through ``torch.compile`` (see there).
``Predictor(engine=...)`` runs DepthNet and PoseNet on CPU through another inference engine
(``recon.engines``: ONNX Runtime, OpenVINO, OpenVINO int8) or lets ``auto`` measure which is fastest
here within 0.5 % of fp32; a missing package or a failed export falls back to PyTorch with a notice.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
import typing
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import torch
import torch.nn.functional as F
from torch import nn

from nets.decoders import ConvBlock, Head
from recon import engines as E
from recon import geometry
from recon.allocator import tune_for_large_tensors
from recon.errors import ReconError
from recon.losses import calibrate_brightness, visibility_mask

Precision = Literal["auto", "fp32", "bf16", "fp16"]
Engine = Literal["auto", "torch", "onnxruntime", "openvino", "openvino-int8"]
ENGINE_NETWORKS = ("depth", "pose")  # the networks another engine may run (AFNet / OFNet: PyTorch)
_IO_NAMES = {"depth": (("image",), ("disp",)), "pose": (("source", "target"), ("axis_angle", "translation"))}
PRECISION_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def cpu_has_bf16() -> bool:
    """True when this CPU computes bf16 matrix products natively (AVX512-BF16 or AMX-BF16)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    if "amx_bf16" in flags or "avx512_bf16" in flags:
        # and oneDNN may use it: ONEDNN_MAX_CPU_ISA=AVX2 (what an AVX2-only CPU runs) turns it off
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return True
    # without /proc/cpuinfo (macOS, Windows): oneDNN's own check
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()) and torch.backends.cpu.get_cpu_capability() != "DEFAULT"
    except (AttributeError, RuntimeError):
        return False


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU -> ReconError."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ReconError("--device cuda: no CUDA GPU is available to PyTorch here; use --device cpu or auto")
    return dev


def resolve_precision(precision: str, device: torch.device, option: str = "--precision") -> str:
    """"auto" -> bf16 on CUDA GPUs that support it (else fp16) and on CPUs with native bf16,
    else fp32. Explicit choices are checked against the device; ``option`` names the setting
    in error messages (``--precision`` for the CLI, ``device.precision`` for training)."""
    if precision not in ("auto", *PRECISION_DTYPES):
        raise ReconError(f"{option} {precision}: unknown; use auto, fp32, bf16 or fp16")
    if device.type == "cuda":
        if precision == "auto":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        return precision
    if precision == "fp16":
        raise ReconError(f"{option} fp16: half precision is for CUDA GPUs; on CPU use bf16 or fp32")
    if precision == "auto":
        return "bf16" if cpu_has_bf16() else "fp32"
    return precision


# --------------------------------------------------------------------------- inference-only copies
def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm2d that directly follows a Conv2d attribute of the same
    parent (``conv1``/``bn1``, ``downsample.0``/``downsample.1``, ...) into the conv, in place.
    Exact up to rounding; only for inference (the BN becomes an identity)."""
    for parent in module.modules():
        children = dict(parent.named_children())
        pairs = [(c, b) for c, b in (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"), ("0", "1"))
                 if isinstance(children.get(c), nn.Conv2d) and isinstance(children.get(b), nn.BatchNorm2d)]
        for conv_name, bn_name in pairs:
            conv, bn = children[conv_name], children[bn_name]
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            with torch.no_grad():
                conv.weight.mul_(scale.view(-1, 1, 1, 1))
                conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias)
            setattr(parent, bn_name, nn.Identity())
    return module


class _Fp32Head(nn.Module):
    """An output head run in fp32 on a low-precision trunk's features.

    A bf16 head + sigmoid quantises disparity to bf16's 8-bit mantissa: the depth maps come out
    in a few dozen levels (terraces in the fused mesh).
    """

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head.float()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(x.float())


class _UnusedHead(nn.Module):
    """Stands in for the heads of scales 1-3, which inference never reads: (B, C, 1, 1) zeros.

    On this CPU an fp32 head costs ~10x a bf16 one (no AMX for fp32); skipping the three coarse
    heads pays for the fp32 head at scale 0 (measured: DepthNet batch 8 at the bf16 speed).
    """

    def __init__(self, out_channels: int):
        super().__init__()
        self.out_channels = int(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.new_zeros(x.shape[0], self.out_channels, 1, 1)


def _fast_copy(module: nn.Module, dtype: torch.dtype, device: torch.device) -> nn.Module:
    """Inference-only copy: BatchNorm folded, weights in ``dtype``, channels_last; of the
    decoders' output heads only scale 0 is computed, in fp32 (``_Fp32Head``, ``_UnusedHead``):
    the copy's outputs at scales 1-3 are placeholders."""
    fast = fold_batchnorm(copy.deepcopy(module).eval().float()).to(device=device, dtype=dtype)
    fast = fast.to(memory_format=torch.channels_last)
    for sub in fast.modules():
        heads = getattr(sub, "heads", None)
        if isinstance(heads, nn.ModuleList):
            for k, head in enumerate(heads):
                heads[k] = _Fp32Head(head) if k == 0 else _UnusedHead(head.out_channels)
    return fast


# --------------------------------------------------------------------------- torch.compile
class _CatPadConvBlock(nn.Module):
    """A decoder ``ConvBlock`` for torch.compile: concatenation and reflection padding as plain
    ``cat`` + ``F.pad``, which inductor fuses with the ELU / upsampling before them into one
    kernel writing the next convolution's input. (Eager keeps ``reflect_pad_cat``'s copies, faster
    there; traced, those in-place copies compiled to kernels ~4x slower than these.)"""

    def __init__(self, block: nn.Module):
        super().__init__()
        self.conv, self.nonlin = block.conv, block.nonlin

    def forward(self, x: torch.Tensor | list[torch.Tensor]) -> torch.Tensor:
        parts = x if isinstance(x, list) else [x]
        x = torch.cat(parts, 1) if len(parts) > 1 else parts[0]
        return self.nonlin(self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect")))


class _PadHead(nn.Module):
    """A decoder ``Head`` for torch.compile (reflection padding as ``F.pad``, like ``_CatPadConvBlock``)."""

    def __init__(self, head: nn.Conv2d):
        super().__init__()
        self.conv, self.reflect = head, bool(getattr(head, "reflect", False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.reflect:
            x = F.pad(x, (1, 1, 1, 1), mode="reflect")
        return F.conv2d(x, self.conv.weight, self.conv.bias, self.conv.stride, self.conv.padding)


def _compile_ready(fast: nn.Module) -> nn.Module:
    """A copy of a ``_fast_copy`` with the decoders' blocks swapped for their compile-friendly
    twins (same arithmetic)."""

    ready = copy.deepcopy(fast)
    for parent in list(ready.modules()):
        for name, child in parent.named_children():
            if isinstance(child, ConvBlock):
                setattr(parent, name, _CatPadConvBlock(child))
            elif isinstance(child, Head):
                setattr(parent, name, _PadHead(child))
    return ready


class _Outputs(nn.Module):
    """What inference reads of a network, as plain tensors (what torch.compile traces):
    depth -> scale-0 disparity; pose -> (axis_angle, translation); of / af -> scale-0 flow.
    With ``dtype`` the inputs are first cast to it, channels_last (inside the compiled graph, the
    cast fuses with PoseNet's input concatenation)."""

    def __init__(self, name: str, net: nn.Module, dtype: torch.dtype | None = None):
        super().__init__()
        self.name, self.net, self.dtype = name, net, dtype

    def forward(self, *x: torch.Tensor):
        if self.dtype is not None:
            x = tuple(t.to(self.dtype).contiguous(memory_format=torch.channels_last) for t in x)
        out = self.net(*x)
        if self.name == "depth":
            return out.disp[0]
        if self.name == "pose":
            return out.axis_angle, out.translation
        return out.flow[0]


def compile_outputs(outputs: nn.Module) -> Callable:
    """torch.compile (inductor, static shapes) with weight freezing: the weights become constants
    that inductor prepacks for oneDNN and fuses with the following ReLU/add. Compiles lazily, at the
    first call of each input shape. (``torch.compile(options={"freezing": True})`` did not freeze
    here, torch 2.13: the convolutions stayed aten's; the global setting, patched around each call,
    does.)"""
    compiled = torch.compile(outputs, dynamic=False)

    def run(*x: torch.Tensor):
        with torch._inductor.config.patch(freezing=True):
            return compiled(*x)

    return run


def _round(x: float | None, digits: int = 6) -> float | None:
    return None if x is None else round(x, digits)


def _as_tuple(out) -> tuple[torch.Tensor, ...]:
    return tuple(out) if isinstance(out, (tuple, list)) else (out,)


@dataclass
class AppearanceOutput:
    """Full-resolution appearance outputs for pairs (source -> target).

    af: (N, 3, H, W) appearance flow C (AFNet on [registered source, target]), in [-1, 1];
    of: (N, 2, H, W) optical flow (du, dv) px, target pixel -> source;
    visibility: (N, 1, H, W) V in {0, 1} (range map of the backward flow > 0.95);
    refined: (N, 3, H, W) brightness-calibrated target clamp(I_t + C V, 0, 1);
    registered: (N, 3, H, W) the source warped onto the target by ``of``.
    """

    af: torch.Tensor
    of: torch.Tensor
    visibility: torch.Tensor
    refined: torch.Tensor
    registered: torch.Tensor


class Predictor:
    """Batched inference with a ``nets.Networks``.

    device: "auto" | "cpu" | "cuda" (| torch.device); precision: "auto" | "fp32" | "bf16" |
    "fp16" (see ``resolve_precision``); batch_size: images per forward pass.

    compile: False (default) | True | "auto". True runs full batches (exactly ``batch_size``
    images) through ``torch.compile`` (inductor, static shapes, weight freezing) of the same
    inference copies; partial batches and single images run eager (they never pay a compile).
    "auto" compiles only where that was measured to pay: CPU with the bf16 fast path. Each network
    and image size compiles once, at its first full batch. If compilation fails (no C++ compiler,
    an unsupported op, ...) the Predictor warns once and runs eager from then on.
    Measured on the 2-core AVX-512/AMX CPU (bf16, full-width ResNet-18, 320x256, batch 8, compiled
    and eager alternated in one process): with the machine otherwise idle 96-102 vs 56-66 f/s for
    the DepthNet forward pass (1.6x); in ``benchmarks/inference.py`` runs under load 4.5-6 from
    other jobs, 1.7-2.6x (DepthNet) and 1.7-2.1x (PoseNet) the eager fast path. Depth Abs Rel vs
    fp32 0.361 % (eager fast path: 0.361 %; compiled vs eager fast 0.005 %). Compile time with an
    empty inductor cache: DepthNet 30-36 s for the first shape in a process (~19 s per further
    batch size), PoseNet ~4 s; inductor's on-disk cache makes later runs faster. The default stays
    eager because a run pays that before its first batch: at ~45 vs ~90 f/s the compile pays off
    only after ~3000 frames (the SCARED test trajectories have 410 and 833).

    engine: "torch" (default) | "onnxruntime" | "openvino" | "openvino-int8" | "auto" (see
    ``recon.engines``): what runs DepthNet and PoseNet on CPU, decided per network and image size
    at its first call. "openvino" uses OpenVINO's bf16 hint where ``precision`` resolves to bf16;
    "openvino-int8" is calibrated on ``calibration`` (N, 3, H, W) frames of the network size (PoseNet
    on their consecutive pairs; default: the first batch the network runs on) and cached by the
    weights' content and size (a later Predictor with the same weights reuses that calibration).
    "auto" measures PyTorch (this precision and ``compile``) against ONNX Runtime and OpenVINO
    where installed (``recon.engines.AUTO_VARIANTS``: not int8) on that first batch, keeps the
    fastest whose output moves less than ``recon.engines.MAX_ABS_REL`` (depth Abs Rel) from fp32,
    and caches the choice per CPU model, weights, network and input shape. A missing package or a
    failing export or engine falls back to PyTorch. Each decision is in ``engine_decisions`` and
    said in ``notices`` (one line each).
    """

    def __init__(self, networks, device: str | torch.device = "auto", precision: Precision = "auto",
                 batch_size: int = 8, compile: bool | Literal["auto"] = False, engine: Engine = "torch",
                 calibration: torch.Tensor | None = None):
        if batch_size < 1:
            raise ReconError(f"--batch-size {batch_size}: must be at least 1")
        if compile not in (True, False, "auto"):
            raise ReconError(f"compile {compile!r}: unknown; use True, False or \"auto\"")
        if engine not in typing.get_args(Engine):
            raise ReconError(f"--engine {engine}: unknown; use {', '.join(typing.get_args(Engine))}")
        if engine not in typing.get_args(Engine):
            raise ReconError(f"--engine {engine}: unknown; use {', '.join(typing.get_args(Engine))}")
        self.networks = networks.eval()
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            tune_for_large_tensors()  # DepthNet batch 8 at 320x256: 1.2-1.3x (recon.allocator)
        self.precision = resolve_precision(precision, self.device)
        self.dtype = PRECISION_DTYPES[self.precision]
        self.batch_size = batch_size
        self.compile = bool(compile is True or (compile == "auto" and self.device.type == "cpu"
                                                 and self.precision == "bf16"))
        self._nets: dict[str, nn.Module] = {}
        self._eager: dict[str, nn.Module] = {}
        # one network call at a time: a run's sinks may call it from their thread (recordings of the
        # flows, the held-out check) while the stream does; engine runners are not thread-safe
        self._lock = threading.RLock()
        self._compiled: dict[str, Callable] = {}
        self.compile_error: str | None = None  # set when compilation failed and eager took over
        self.compile_seconds = 0.0  # wall time of the first (compiling) call of each compiled network and shape
        self._compiled_shapes: set = set()
        self.engine = engine
        self.calibration = calibration
        self.engine_decisions: dict[str, E.EngineDecision] = {}  # network -> what runs it
        self.notices: list[str] = []  # one line per engine decision or fallback
        self._runners: dict[tuple, E.Runner | None] = {}  # (network, H, W) -> engine runner, None = PyTorch
        self._digests: dict[str, str] = {}

    def _net(self, name: str) -> nn.Module:
        if name not in self._nets:
            module = getattr(self.networks, name, None)
            if module is None:
                raise ReconError(f"these weights have no {name} network (AFNet/OFNet missing?); use weights that "
                                 f"include it")
            self._nets[name] = _fast_copy(module, self.dtype, self.device)
        return self._nets[name]

    def _run(self, name: str, *inputs: torch.Tensor):
        """The network's inference outputs (see ``_Outputs``) for one batch of inputs (images
        as given, any device): through the chosen engine (``engine``), else PyTorch."""
        with self._lock:
            if self.engine != "torch" and name in ENGINE_NETWORKS:
                runner = self._engine_runner(name, inputs)
                if runner is not None:
                    out = runner(*inputs)
                    return out[0] if name != "pose" else (out[0], out[1])
            return self._torch_run(name, *inputs)

    def _torch_run(self, name: str, *inputs: torch.Tensor):
        """PyTorch's inference outputs: compiled for full batches when ``compile`` is on, else eager."""
        if name not in self._eager:
            self._eager[name] = _Outputs(name, self._net(name))
        if self.compile and self.compile_error is None and inputs[0].shape[0] == self.batch_size:
            try:
                if name not in self._compiled:
                    self._compiled[name] = compile_outputs(_Outputs(name, _compile_ready(self._net(name)), self.dtype))
                inputs = tuple(x.to(self.device, non_blocking=True) for x in inputs)
                key = (name, tuple(inputs[0].shape))
                if key in self._compiled_shapes:
                    return self._compiled[name](*inputs)
                t0 = time.perf_counter()  # the first call of a shape compiles it
                out = self._compiled[name](*inputs)
                self._compiled_shapes.add(key)
                self.compile_seconds += time.perf_counter() - t0
                return out
            except Exception as e:  # noqa: BLE001 - any compiler failure: fall back, once, loudly
                self.compile_error = f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"
                self._compiled.clear()
                warnings.warn(f"torch.compile failed ({self.compile_error[:300]}); running the networks eager",
                              RuntimeWarning, stacklevel=3)
        return self._eager[name](*(self._prep(x) for x in inputs))

    # ----------------------------------------------------------------------- other engines
    def _engine_runner(self, name: str, inputs: tuple[torch.Tensor, ...]) -> E.Runner | None:
        """The engine runner for network ``name`` at this input size (None: PyTorch), decided at
        the first call for the size (``engine``); every decision and fallback is noted."""
        key = (name, *inputs[0].shape[-2:])
        if key in self._runners:
            return self._runners[key]
        runner: E.Runner | None = None
        shape = [int(s) for s in inputs[0].shape]
        label = f"{'DepthNet' if name == 'depth' else 'PoseNet'} at {shape[-1]}x{shape[-2]}"
        if self.device.type != "cpu":
            decision = E.EngineDecision(name, "torch", self.engine, f"the engines run on CPU; {self.device.type}: PyTorch", shape)
        elif self.engine == "auto":
            runner, decision = self._auto(name, inputs, shape)
        elif E.missing_packages(self.engine):
            missing = E.missing_packages(self.engine)
            decision = E.EngineDecision(name, "torch", self.engine, f"{' and '.join(missing)} not installed "
                                        f"(pip install {' '.join(missing)}); running PyTorch", shape)
        else:
            try:
                runner = self._build(self.engine, name, inputs)
                decision = E.EngineDecision(name, self.engine, self.engine, "requested", shape)
            except Exception as e:  # noqa: BLE001 - export / engine failure: PyTorch, loudly
                decision = E.EngineDecision(name, "torch", self.engine, f"{E._one_line(e)}; running PyTorch", shape)
        self._runners[key] = runner
        self.engine_decisions.setdefault(name, decision)
        self.notices.append(f"engine {self.engine}: {label} runs on {decision.variant} ({decision.reason})")
        return runner

    def _auto(self, name: str, inputs: tuple[torch.Tensor, ...], shape: list[int]):
        """(runner or None, decision) for ``engine="auto"``: the cached choice for this CPU, weights,
        network and shape, else a measurement of every installed variant on ``inputs``."""
        if not any(E.available(v) for v in E.AUTO_VARIANTS):
            return None, E.EngineDecision(name, "torch", "auto", "no other engine installed (pip install "
                                          "'recon[engines]'); PyTorch", shape)
        torch_precision = self.precision + ("+compile" if self.compile else "")
        key = E.choice_key(E.cpu_model(), self._digest(name), name, shape, torch.get_num_threads(), torch_precision)
        cached = E.read_choice(key)
        if cached is not None:
            if cached.variant == "torch" or not E.available(cached.variant):
                return None, dataclasses.replace(cached, variant="torch", reason="cached choice")
            try:
                return self._build(cached.variant, name, inputs), dataclasses.replace(cached, reason="cached choice")
            except Exception as e:  # noqa: BLE001
                return None, E.EngineDecision(name, "torch", "auto", f"cached {cached.variant}: {E._one_line(e)}", shape)
        candidates: dict[str, E.Runner] = {"torch": lambda *x: self._torch_run(name, *x)}
        failures: dict[str, str] = {}
        for variant in E.AUTO_VARIANTS:
            if not E.available(variant):
                continue
            try:
                candidates[variant] = self._build(variant, name, inputs)
            except Exception as e:  # noqa: BLE001 - this variant cannot run here: not a candidate
                failures[variant] = E._one_line(e)
        reference = _as_tuple(_Outputs(name, self._module(name).float())(*(x.to(self.device).float() for x in inputs)))
        measured = E.measure({v: (lambda *x, r=r: _as_tuple(r(*x))) for v, r in candidates.items()}, inputs, reference, name)
        for variant, why in failures.items():
            measured[variant] = E.Measured(variant, failure=why)
        variant = E.pick(measured)
        summary = [dataclasses.replace(m, seconds=_round(m.seconds), error=_round(m.error)) for m in measured.values()]
        t, best = measured["torch"].seconds, measured[variant]
        reason = (f"measured: {t / best.seconds:.2f}x PyTorch, output {100 * (best.error or 0):.3f} % from fp32"
                  if variant != "torch" else "measured: no engine faster within "
                                                 f"{100 * E.MAX_ABS_REL:.1f} % of fp32")
        decision = E.EngineDecision(name, variant, "auto", reason, shape, summary)
        E.write_choice(key, dataclasses.replace(decision, reason="cached choice"))
        return (candidates[variant] if variant != "torch" else None), decision

    def _module(self, name: str) -> nn.Module:
        """The network ``name`` as given (fp32, eval mode)."""
        return getattr(self.networks, name).eval()

    def _digest(self, name: str) -> str:
        if name not in self._digests:
            self._digests[name] = E.network_digest(self._module(name))
        return self._digests[name]

    def _build(self, variant: str, name: str, inputs: tuple[torch.Tensor, ...]) -> E.Runner:
        """A runner of ``variant`` for network ``name`` at the inputs' size: the ONNX export (and
        int8 model) from the cache (``recon.engines.cache_dir``), made first if missing."""
        size = (int(inputs[0].shape[-1]), int(inputs[0].shape[-2]))
        stem = E.model_stem(self._digest(name), name, size)
        onnx_path = E.cache_dir() / f"{stem}.onnx"
        if not onnx_path.is_file():
            module = _Outputs(name, _compile_ready(_fast_copy(self._module(name), torch.float32,
                                                              torch.device("cpu"))))
            example = tuple(x[:1].to("cpu", torch.float32) for x in inputs)
            E.export_onnx(module, example, onnx_path, *_IO_NAMES[name])
        threads = torch.get_num_threads()
        if variant == "onnxruntime":
            return E.onnxruntime_runner(onnx_path, threads)
        if variant == "openvino":
            return E.openvino_runner(onnx_path, threads, "bf16" if self.precision == "bf16" else "fp32")
        int8_path = E.cache_dir() / f"{stem}-int8.xml"
        if not int8_path.is_file():
            c = self.calibration
            frames = inputs if c is None else (c,) if name == "depth" else (c[1:], c[:-1])  # pose: consecutive pairs
            calib = [tuple(x[i:i + 1].to("cpu", torch.float32) for x in frames) for i in range(frames[0].shape[0])]
            E.quantize_openvino(onnx_path, calib, int8_path)
        return E.openvino_runner(int8_path, threads, "fp32")

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.device, non_blocking=True).to(self.dtype).contiguous(memory_format=torch.channels_last)

    @staticmethod
    def _check(images: torch.Tensor, name: str = "images") -> None:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3, H, W), got {tuple(images.shape)}")
        if images.shape[-1] % 32 or images.shape[-2] % 32:
            raise ReconError(f"image size {images.shape[-1]}x{images.shape[-2]}: width and height must be multiples "
                             f"of 32 for the networks; resize (e.g. --size 320x256)")

    def _batches(self, n: int):
        for i in range(0, n, self.batch_size):
            yield slice(i, min(i + self.batch_size, n))

    @torch.inference_mode()
    def disparity(self, images: torch.Tensor) -> torch.Tensor:
        """images: (N, 3, H, W) RGB [0, 1] -> scale-0 sigmoid disparity (N, 1, H, W) float32."""
        self._check(images)
        out = [self._run("depth", images[s]).float().contiguous() for s in self._batches(images.shape[0])]
        return torch.cat(out).to(images.device)

    def depth(self, images: torch.Tensor, min_depth: float = geometry.MIN_DEPTH,
              max_depth: float = geometry.MAX_DEPTH) -> torch.Tensor:
        """images: (N, 3, H, W) -> depth (N, 1, H, W) float32 in network units (min 0.1, max 150)."""
        return geometry.disp_to_depth(self.disparity(images), min_depth, max_depth)[1]

    @torch.inference_mode()
    def relative_poses(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """source, target: (N, 3, H, W) -> T_src_tgt (N, 4, 4) float64 (maps target-camera points
        into the source camera: the convention AF-SfMLearner trains with, not inverted)."""
        self._check(source, "source")
        self._check(target, "target")
        mats = []
        for s in self._batches(source.shape[0]):
            axis_angle, translation = self._run("pose", source[s], target[s])
            mats.append(geometry.pose_vec_to_matrix(axis_angle.double(), translation.double()))
        return torch.cat(mats).to(source.device)

    @torch.inference_mode()
    def flow(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """source, target: (N, 3, H, W) -> OFNet's full-resolution flow (N, 2, H, W) float32, px
        (du, dv): target pixel -> source, so ``geometry.warp_by_flow(source, flow)`` registers the
        source onto the target. Needs OFNet only (a stage-1 checkpoint)."""
        self._check(source, "source")
        self._check(target, "target")
        out = [self._run("of", source[s], target[s]).float().contiguous()
               for s in self._batches(source.shape[0])]
        return torch.cat(out).to(source.device)

    @torch.inference_mode()
    def appearance(self, source: torch.Tensor, target: torch.Tensor) -> AppearanceOutput:
        """source, target: (N, 3, H, W) -> AppearanceOutput at full resolution (float32)."""

        self._check(source, "source")
        self._check(target, "target")
        self._net("of"), self._net("af")  # both present before any work
        parts: list[AppearanceOutput] = []
        for s in self._batches(source.shape[0]):
            src, tgt = source[s].to(self.device).float(), target[s].to(self.device).float()
            flow = self._run("of", src, tgt).float()
            backward = self._run("of", tgt, src).float()
            registered = geometry.warp_by_flow(src, flow)
            vis = visibility_mask(backward)
            af = self._run("af", registered, tgt).float()
            parts.append(AppearanceOutput(af, flow, vis, calibrate_brightness(tgt, af, vis), registered))
        cat = lambda name: torch.cat([getattr(p, name).contiguous() for p in parts]).to(source.device)  # noqa: E731
        return AppearanceOutput(cat("af"), cat("of"), cat("visibility"), cat("refined"), cat("registered"))
