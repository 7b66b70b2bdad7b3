"""Checkpoints: the project's one-file format, released reference weights folders, ImageNet init.

* Project format (one file, ``save_checkpoint``): ``{"format": "recon-checkpoint", "version": 1,
  "net_config": {...}, "networks": {name: state_dict}, "config": {...}, **extra}``.
* Reference folders (AF-SfMLearner / Monodepth2 releases): ``encoder.pth``, ``depth.pth``,
  ``pose_encoder.pth``, ``pose.pth`` and optionally ``transform_encoder.pth``/``transform.pth``
  (AFNet) and ``position_encoder.pth``/``position.pth`` (OFNet). The key mapping between them
  and the project's module names is in ONE place: ``reference_key`` with the adapter pair
  ``reference_to_project`` / ``project_to_reference`` (which also swap the OFNet heads' output
  channels: the reference's flow is (dv, du), the project's (du, dv)).

Every file is read with ``torch.load(..., weights_only=True)`` (``safe_load``): a pickle that
would run code is refused. Loading is strict: missing, unexpected or mis-shaped tensors raise
``ReconError`` naming them.
"""

from __future__ import annotations

import dataclasses
import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import torch

from recon.config import from_dict
from recon.errors import ReconError
from recon.io import atomic_path
from recon.provenance import display_path, path_from, sha256_weights
from nets import NetConfig, Networks

FORMAT = "recon-checkpoint"
VERSION = 1
DEMO_WEIGHTS = Path(__file__).resolve().parent / "assets" / "demo.ckpt"  # the shipped demo model
DEMO_NAME = "demo"  # ``--weights demo``: the shipped demo model, from any folder

# sub-network -> (encoder file, decoder file, decoder kind)
REFERENCE_FILES: dict[str, tuple[str, str, str]] = {
    "depth": ("encoder.pth", "depth.pth", "pyramid"),
    "pose": ("pose_encoder.pth", "pose.pth", "pose"),
    "af": ("transform_encoder.pth", "transform.pth", "pyramid"),
    "of": ("position_encoder.pth", "position.pth", "plain_heads"),
}
_POSE_LAYERS = ("squeeze", "conv1", "conv2", "head")  # reference net.0 .. net.3

IMAGENET_URLS = {
    18: "https://download.pytorch.org/models/resnet18-f37072fd.pth",
    34: "https://download.pytorch.org/models/resnet34-b627a593.pth",
    50: "https://download.pytorch.org/models/resnet50-0676ba61.pth",
}

_HINT = "is this a Monodepth2/AF-SfMLearner weights folder?"


# --------------------------------------------------------------------------- safe loading
def safe_load(path: str | Path) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with one-line errors.

    A file whose pickle would construct arbitrary Python objects (and could run code) is
    refused with ``ReconError``; nothing in it is executed.
    """
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: checkpoint file not found; check the --weights path")
    try:
        with warnings.catch_warnings():  # torch's note on a raw pickle's protocol: the error below says more
            warnings.filterwarnings("ignore", message=".*pickle protocol", category=UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines()]
        refused = [ln for ln in lines if "Unsupported global" in ln or "GLOBAL" in ln]
        calls = [] if refused else _pickle_calls(path)
        if calls:  # a plain pickle (not torch's zip format) that would construct or call objects
            raise ReconError(f"{path}: refused: would run code while loading ({calls[0]}); weights_only loading "
                             "executes nothing; only use checkpoints from a source you trust, re-saved as plain "
                             "state dicts") from None
        if not refused:  # not a pickle of anything: garbage or truncated
            detail = next((ln for ln in lines if ln.startswith("Unsupported")), "")
            raise ReconError(f"{path}: not a readable PyTorch checkpoint ({detail[:100] or 'unpickling failed'}); "
                             f"the file may be truncated or not a .pth file") from None
        what = refused[0].split("GLOBAL", 1)[-1].split(" was not", 1)[0].strip()
        raise ReconError(
            f"{path}: refused to load: the file asks to call Python code ({what}) while unpickling, which "
            f"weights_only loading forbids; only use checkpoints from a source you trust, re-saved as plain state dicts"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as exc:
        raise ReconError(f"{path}: not a readable PyTorch checkpoint ({type(exc).__name__}: {str(exc)[:120]}); "
                         f"the file may be truncated or not a .pth file") from None


def _pickle_calls(path: Path, limit: int = 1 << 26) -> list[str]:
    """The ``module.name`` globals a raw pickle file would import (and call), read with
    ``pickletools`` opcode by opcode: nothing is imported or executed. [] if the file is not a
    pickle, names nothing, or is over ``limit`` bytes."""
    import pickletools

    if path.stat().st_size > limit:
        return []
    found: list[str] = []
    strings: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(path.read_bytes()):
            if op.name == "GLOBAL" and isinstance(arg, str):
                found.append(arg.replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found.append(f"{strings[-2]}.{strings[-1]}")
            elif isinstance(arg, str):
                strings.append(arg)
    except Exception:  # not a pickle, or cut short after the globals
        pass
    return found


# --------------------------------------------------------------------------- key adapter
def reference_key(net: str, key: str) -> tuple[str, str]:
    """Project key of sub-network ``net`` (e.g. ``decoder.upconv.4.conv.weight`` of "depth")
    -> (reference file, reference key) (e.g. ``("depth.pth", "decoder.0.conv.conv.weight")``)."""
    enc_file, dec_file, kind = REFERENCE_FILES[net]
    if key.startswith("encoder."):
        return enc_file, key  # torchvision names under the same "encoder." prefix
    m = re.fullmatch(r"decoder\.(upconv|iconv)\.(\d)\.conv\.(weight|bias)", key)
    if m and kind != "pose":
        index = 2 * (4 - int(m.group(2))) + (m.group(1) == "iconv")
        return dec_file, f"decoder.{index}.conv.conv.{m.group(3)}"
    m = re.fullmatch(r"decoder\.heads\.(\d)\.(weight|bias)", key)
    if m and kind != "pose":
        inner = "" if kind == "plain_heads" else "conv."
        return dec_file, f"decoder.{10 + int(m.group(1))}.{inner}{m.group(2)}"
    m = re.fullmatch(r"decoder\.(squeeze|conv1|conv2|head)\.(weight|bias)", key)
    if m and kind == "pose":
        return dec_file, f"net.{_POSE_LAYERS.index(m.group(1))}.{m.group(2)}"
    raise KeyError(f"no reference name for {net}.{key}")


def _swap_flow_channels(net: str, key: str, value: torch.Tensor) -> torch.Tensor:
    """The reference OFNet's heads output (dv, du) (its warper indexes (row, col)); the project's
    flows are (du, dv) (``geometry.warp_by_flow``). Swapping the heads' two output channels
    converts exactly, in either direction (the heads are linear)."""
    if net == "of" and key.startswith("decoder.heads."):
        return value[[1, 0]]
    return value


def _optional_buffer(key: str) -> bool:
    # checkpoints saved by PyTorch < 0.4.1 have no BatchNorm step counters
    return key.endswith("num_batches_tracked")


def reference_to_project(files: dict[str, dict], networks) -> dict[str, dict[str, torch.Tensor]]:
    """Reference state dicts (file name -> dict) -> project state dicts (sub-network -> dict)
    for the sub-networks present in ``networks`` (a ``nets.Networks``).

    Raises ReconError naming missing, unexpected and mis-shaped tensors (``fc.*`` of the
    encoders and the non-tensor entries ``height``/``width``/``use_stereo`` are ignored).
    """
    problems: list[str] = []
    out: dict[str, dict[str, torch.Tensor]] = {}
    used: dict[str, set[str]] = {}
    for net, module in networks.present().items():
        if net not in REFERENCE_FILES:
            continue
        state = {}
        for key, target in module.state_dict().items():
            fname, ref = reference_key(net, key)
            src = files.get(fname, {})
            used.setdefault(fname, set()).add(ref)
            if ref not in src:
                if _optional_buffer(key):
                    state[key] = target.clone()
                    continue
                problems.append(f"{fname}: missing {ref}")
                continue
            value = src[ref]
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(target.shape):
                shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                problems.append(f"{fname}: {ref} has shape {shape}, the network needs {tuple(target.shape)}")
                continue
            state[key] = _swap_flow_channels(net, key, value)
        out[net] = state
    for fname, refs in used.items():
        extra = [k for k, v in files.get(fname, {}).items()
                 if isinstance(v, torch.Tensor) and k not in refs and not k.startswith("encoder.fc.")]
        problems += [f"{fname}: unexpected {k}" for k in extra]
    if problems:
        more = f" (and {len(problems) - 6} more)" if len(problems) > 6 else ""
        raise ReconError("; ".join(problems[:6]) + more + f"; {_HINT}")
    return out


def project_to_reference(states: dict[str, dict[str, torch.Tensor]], height: int = 256, width: int = 320) -> dict[str, dict]:
    """Project state dicts (sub-network -> dict) -> reference files (file name -> dict), the
    inverse of ``reference_to_project``; ``encoder.pth`` also gets ``height``/``width``/``use_stereo``."""
    files: dict[str, dict] = {}
    for net, state in states.items():
        if net not in REFERENCE_FILES:
            continue
        for key, value in state.items():
            fname, ref = reference_key(net, key)
            files.setdefault(fname, {})[ref] = _swap_flow_channels(net, key, value)
    if "encoder.pth" in files:
        files["encoder.pth"].update(height=int(height), width=int(width), use_stereo=False)
    return files


# --------------------------------------------------------------------------- architecture detection
def _detect_encoder(state: dict, fname: str) -> tuple[int, float]:
    """(num_layers, width) of a ResNet encoder state dict with the ``encoder.`` prefix."""
    conv1 = state.get("encoder.conv1.weight")
    if not isinstance(conv1, torch.Tensor):
        raise ReconError(f"{fname}: missing encoder.conv1.weight; {_HINT}")
    bottleneck = "encoder.layer1.0.conv3.weight" in state
    blocks = {int(m.group(1)) for k in state if (m := re.match(r"encoder\.layer3\.(\d+)\.", k))}
    layers = {(False, 2): 18, (False, 6): 34, (True, 6): 50}.get((bottleneck, len(blocks)))
    if layers is None:
        raise ReconError(f"{fname}: unsupported ResNet ({'bottleneck' if bottleneck else 'basic'} blocks, "
                         f"{len(blocks)} in layer3); recon supports ResNet-18, 34 and 50 encoders")
    return layers, conv1.shape[0] / 64.0


def _load_reference_folder(folder: Path, overrides: dict) -> tuple[Any, dict]:
    if not (folder / "encoder.pth").is_file():
        raise ReconError(f"{folder}: no encoder.pth in this folder; pass a Monodepth2/AF-SfMLearner weights folder "
                         f"(encoder.pth, depth.pth, pose_encoder.pth, pose.pth) or a recon checkpoint file")
    present = {n: all((folder / f).is_file() for f in REFERENCE_FILES[n][:2]) for n in REFERENCE_FILES}
    for net in ("depth", "pose"):
        if not present[net]:
            missing = [f for f in REFERENCE_FILES[net][:2] if not (folder / f).is_file()]
            raise ReconError(f"{folder}: missing {', '.join(missing)}; {_HINT}")
    for net in ("af", "of"):
        partial = [f for f in REFERENCE_FILES[net][:2] if (folder / f).is_file()]
        if partial and not present[net]:
            missing = [f for f in REFERENCE_FILES[net][:2] if f not in partial]
            raise ReconError(f"{folder}: has {partial[0]} but not {missing[0]}; copy the complete weights folder")
    files: dict[str, dict] = {}
    for net, ok in present.items():
        for fname in REFERENCE_FILES[net][:2] if ok else ():
            data = safe_load(folder / fname)
            if not isinstance(data, dict):
                raise ReconError(f"{folder / fname}: expected a state dict, got {type(data).__name__}; {_HINT}")
            files[fname] = data
    num_layers, width = _detect_encoder(files["encoder.pth"], "encoder.pth")
    flow_layers = 18
    for net in ("af", "of"):
        if present[net]:
            flow_layers, _ = _detect_encoder(files[REFERENCE_FILES[net][0]], REFERENCE_FILES[net][0])
    cfg = NetConfig(num_layers=num_layers, width=width, use_af=present["af"], use_of=present["of"],
                    use_affine=False, flow_num_layers=flow_layers)
    cfg = _apply_overrides(cfg, overrides, str(folder))
    # Every sub-network with a reference file is loaded strictly below: skip their random init
    # (the affine net has no reference file, so it keeps its own).
    networks = Networks(cfg, init_weights=cfg.use_affine)
    states = reference_to_project(files, networks)
    for net, state in states.items():
        getattr(networks, net).load_state_dict(state, strict=True)
    enc = files["encoder.pth"]
    info: dict[str, Any] = {"source": "reference", "path": str(folder), "net_config": dataclasses.asdict(cfg)}
    if isinstance(enc.get("height"), int) and isinstance(enc.get("width"), int):
        info["size"] = (int(enc["width"]), int(enc["height"]))
    return networks, info


def _apply_overrides(cfg, overrides: dict, where: str):
    names = {f.name for f in dataclasses.fields(cfg)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ReconError(f"{where}: unknown network setting '{bad[0]}'; valid: {', '.join(sorted(names))}")
    return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


# --------------------------------------------------------------------------- project format
def save_checkpoint(path: str | Path, networks, config: dict, **extra) -> Path:
    """Write ``networks`` (a ``nets.Networks``), the run ``config`` and ``extra`` entries (step,
    optimizer state, ...) as one project checkpoint, atomically. Returns ``path``."""
    reserved = {"format", "version", "net_config", "networks", "config"}
    clash = sorted(reserved & set(extra))
    if clash:
        raise ValueError(f"save_checkpoint: extra key '{clash[0]}' is reserved")
    ckpt = {
        "format": FORMAT,
        "version": VERSION,
        "net_config": dataclasses.asdict(networks.config),
        "networks": {name: {k: v.detach().cpu() for k, v in m.state_dict().items()}
                     for name, m in networks.present().items()},
        "config": config,
        **extra,
    }
    with atomic_path(path, durable=True) as tmp, open(tmp, "wb") as f:
        _torch_save(ckpt, f)
    return Path(path)


class _WriteRecorder:
    """A file's ``write`` / ``flush`` that remembers the first OSError: ``torch.save`` turns the
    file's error into a RuntimeError ("unexpected pos") and drops the errno."""

    def __init__(self, f):
        self.f, self.error = f, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.f.flush()


def _torch_save(obj, f) -> None:
    """``torch.save(obj, f)`` streamed into the open binary file ``f``; a failed write raises
    its OSError (errno ENOSPC, EIO, ...) rather than torch's RuntimeError."""
    rec = _WriteRecorder(f)
    try:
        torch.save(obj, rec)
        f.flush()
    except RuntimeError:
        if rec.error is not None:
            raise rec.error from None
        raise


def _check_state(module, state: dict, label: str) -> None:
    expected = module.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [f"{k} has shape {tuple(state[k].shape)}, the network needs {tuple(v.shape)}"
                 for k, v in expected.items()
                 if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != v.shape)]
    if problems:
        more = f" (and {len(problems) - 6} more)" if len(problems) > 6 else ""
        raise ReconError(f"{label}: " + "; ".join(problems[:6]) + more + "; the checkpoint does not match its net_config")


def _load_project(path: Path, ckpt: dict, overrides: dict) -> tuple[Any, dict]:
    version = ckpt.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise ReconError(f"{path}: checkpoint format version {version!r} is newer than this recon supports "
                         f"({VERSION}); update recon")
    for key in ("net_config", "networks"):
        if not isinstance(ckpt.get(key), dict):
            raise ReconError(f"{path}: checkpoint has no '{key}' entry; the file is damaged")
    cfg = _apply_overrides(from_dict(NetConfig, ckpt["net_config"]), overrides, str(path))
    networks = Networks(cfg, init_weights=False)  # every present sub-network is loaded strictly below
    stored = ckpt["networks"]
    present = networks.present()
    for name in present:
        if name not in stored:
            raise ReconError(f"{path}: net_config enables '{name}' but the checkpoint has no weights for it")
    for name in stored:
        if name not in present:
            raise ReconError(f"{path}: checkpoint has weights for '{name}', which its net_config disables")
    for name, module in present.items():
        _check_state(module, stored[name], f"{path} [{name}]")
        module.load_state_dict(stored[name], strict=True)
    info = {k: v for k, v in ckpt.items() if k != "networks"}
    info.update(source="project", path=str(path), net_config=dataclasses.asdict(cfg))
    return networks, info


def resolve_weights(weights: str | Path) -> Path:
    """The weights' path: ``demo`` names the shipped demo model (unless a file or folder of that
    name is in the working directory)."""
    path = Path(weights)
    if str(weights) == DEMO_NAME and not path.exists():
        return DEMO_WEIGHTS
    return path


def weights_label(weights: str | Path, folder: str | Path | None = None) -> str:
    """How result files name the weights so that ``--weights`` finds them again: ``demo`` for the
    shipped model, else the path relative to ``folder`` (the folder of the file that records it),
    else as ``display_path`` shows it."""
    path = resolve_weights(weights)
    if path.resolve() == DEMO_WEIGHTS:
        return DEMO_NAME
    return path_from(path, folder) if folder is not None else display_path(path)


def load_networks(weights: str | Path, device: str | torch.device = "cpu", **overrides) -> tuple[Any, dict]:
    """Load a reference weights folder or a project checkpoint file.

    overrides: ``NetConfig`` fields to change after detection, e.g. ``pose_scale=0.01`` for
    Monodepth2 weights, or ``num_layers=18`` to insist on an architecture (None values are
    ignored). Returns (``nets.Networks`` in eval mode on ``device``, info dict with ``source``
    ("reference" | "project"), ``path``, ``net_config`` and, when known, ``size`` (W, H); a
    project checkpoint's other entries (``config``, extras) are included).
    """
    path = resolve_weights(weights)
    if path.is_dir():
        networks, info = _load_reference_folder(path, overrides)
    elif path.is_file():
        ckpt = safe_load(path)
        if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
            if isinstance(ckpt, dict) and any(isinstance(k, str) and k.startswith(("encoder.", "decoder.", "net."))
                                              for k in ckpt):
                raise ReconError(f"{path}: a single reference state dict; pass the folder that holds encoder.pth, "
                                 f"depth.pth, pose_encoder.pth and pose.pth")
            raise ReconError(f"{path}: not a recon checkpoint (no format '{FORMAT}'); pass a recon checkpoint or "
                             f"a Monodepth2/AF-SfMLearner weights folder")
        networks, info = _load_project(path, ckpt, overrides)
    else:
        raise ReconError(f"{path}: weights not found; pass a weights folder or a recon checkpoint file")
    return networks.to(device).eval(), info


DEFAULT_INPUT_SIZE = (320, 256)  # (W, H) the paper trains and evaluates at


@dataclasses.dataclass
class LoadedWeights:
    """What ``load_weights`` returns: the networks and everything known about how they were made.

    input_size: (W, H) the networks were trained at — the one size rule of ``predict``, ``run``
    and ``recon.predict_depth``: a reference folder's ``encoder.pth`` ``width``/``height``, else a
    recon checkpoint's training config ``data.width``/``data.height``, else the paper's 320x256.
    """

    networks: Any  # nets.Networks, eval mode
    source: str  # "reference" (a released weights folder) | "project" (a recon checkpoint)
    path: Path
    input_size: tuple[int, int]
    input_size_source: str  # where input_size came from (for messages and summaries)
    net_config: dict
    train_config: dict | None = None  # a recon checkpoint's training config
    extra: dict = dataclasses.field(default_factory=dict)  # step, epoch, ... of a recon checkpoint

    @property
    def has_flow_nets(self) -> bool:
        """Whether AFNet and OFNet are present (the appearance outputs can be computed)."""
        return getattr(self.networks, "af", None) is not None and getattr(self.networks, "of", None) is not None

    def sha256(self) -> str:
        return sha256_weights(self.path)


def _input_size(info: dict) -> tuple[tuple[int, int], str]:
    if info.get("size"):
        return (int(info["size"][0]), int(info["size"][1])), "encoder.pth width/height"
    data = (info.get("config") or {}).get("data") or {}
    if isinstance(data, dict) and data.get("width") and data.get("height"):
        return (int(data["width"]), int(data["height"])), "the checkpoint's training config (data.width/height)"
    return DEFAULT_INPUT_SIZE, "the paper's default (the weights do not say)"


def load_weights(weights: str | Path, device: str | torch.device = "cpu", **overrides) -> LoadedWeights:
    """Load a reference weights folder or a recon checkpoint into a typed ``LoadedWeights``
    (see ``load_networks`` for ``overrides`` and the errors)."""
    networks, info = load_networks(weights, device, **overrides)
    size, why = _input_size(info)
    extra = {k: v for k, v in info.items() if k not in ("source", "path", "net_config", "config", "size")}
    return LoadedWeights(networks=networks, source=info["source"], path=resolve_weights(weights), input_size=size,
                         input_size_source=why, net_config=info["net_config"], train_config=info.get("config"),
                         extra=extra)


# --------------------------------------------------------------------------- ImageNet init
def imagenet_state_for_encoder(state: dict[str, torch.Tensor], num_input_images: int = 1) -> dict[str, torch.Tensor]:
    """torchvision ImageNet ResNet state dict -> encoder state dict (no ``fc``); for stacked
    frames conv1's weights are repeated ``num_input_images`` times and divided by it."""
    out = {k: v for k, v in state.items() if not k.startswith("fc.")}
    if num_input_images > 1:
        w = out["conv1.weight"]
        out["conv1.weight"] = torch.cat([w] * num_input_images, dim=1) / num_input_images
    return out


def load_imagenet_state(num_layers: int, path: str | Path | None = None) -> dict[str, torch.Tensor]:
    """ImageNet weights of a torchvision ResNet: from ``path``, else downloaded (cached by torch.hub)."""
    if path is not None:
        state = safe_load(path)
        if not isinstance(state, dict) or "conv1.weight" not in state:
            raise ReconError(f"{path}: not a torchvision ResNet state dict (no conv1.weight); pass e.g. "
                             f"resnet{num_layers}-*.pth from download.pytorch.org")
        return state
    url = IMAGENET_URLS.get(num_layers)
    if url is None:
        raise ReconError(f"no ImageNet weights URL for ResNet-{num_layers}; use 18, 34 or 50, or pass --imagenet PATH")
    try:
        return torch.hub.load_state_dict_from_url(url, map_location="cpu", progress=True, weights_only=True)
    except Exception as exc:  # network errors come in many types (URLError, OSError, HTTPError, ...)
        raise ReconError(f"{url}: could not download the ImageNet ResNet-{num_layers} weights ({type(exc).__name__}); "
                         f"offline? download the file elsewhere and pass it with --imagenet PATH") from None


def init_from_imagenet(networks, path: str | Path | None = None, flow_path: str | Path | None = None) -> None:
    """Initialise every encoder of ``networks`` from ImageNet weights (width 1.0 only).

    path: weights for ``config.num_layers`` (DepthNet, PoseNet); flow_path: for
    ``config.flow_num_layers`` (AFNet, OFNet), defaulting to ``path`` when the depths agree.
    None downloads from download.pytorch.org.
    """
    cfg = networks.config
    if cfg.width != 1.0:
        raise ReconError(f"width {cfg.width}: ImageNet weights exist only for width 1.0; set width: 1.0 or train "
                         f"from scratch (imagenet: null)")
    cache: dict[int, dict] = {cfg.num_layers: load_imagenet_state(cfg.num_layers, path)}
    for name, module in networks.present().items():
        encoder = getattr(module, "encoder", None)
        if encoder is None:
            continue
        layers = encoder.num_layers
        if layers not in cache:
            cache[layers] = load_imagenet_state(layers, flow_path if flow_path is not None else
                                                (path if layers == cfg.num_layers else None))
        state = _with_counters(encoder, imagenet_state_for_encoder(cache[layers], encoder.num_input_images))
        _check_state(encoder, state, f"ImageNet ResNet-{layers} -> {name}.encoder")
        encoder.load_state_dict(state, strict=True)


def _with_counters(module, state: dict) -> dict:
    """Add BatchNorm ``num_batches_tracked`` counters that some ImageNet files lack."""
    full = dict(state)
    for k, v in module.state_dict().items():
        if _optional_buffer(k) and k not in full:
            full[k] = v.clone()
    return full
