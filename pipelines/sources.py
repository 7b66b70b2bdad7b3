"""Extension points of training: where the appearance calibration and the motion come from.

The product trains with its networks: AFNet's appearance flow C (``method.appearance: afnet``)
and PoseNet's motion (``method.motion: posenet``). Other code, an experiment for instance, can
replace either by a named source registered here and chosen by name in a config; the config's
``plugins`` lists the modules to import so that they register (``research/`` does this for its
ground-truth bounds). A registered source says which ``recon.training.dataset.SampleExtra``s its
training data must carry and whether it needs the target's GT depth.

    register_appearance("name", AppearanceSource(calibrate=..., extras=(...,)))
    register_motion("name", MotionSource(motion=..., extras=(...,), needs_depth=True))
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

import torch

from recon.training.batch import Batch
from recon.training.dataset import SampleExtra
from recon.errors import ReconError

NETWORK_APPEARANCE = "afnet"
NETWORK_MOTION = "posenet"


@dataclass(frozen=True)
class AppearanceSource:
    """Replaces AFNet in the full objective.

    calibrate(batch, o, target, V) -> (C per scale, refined target per scale): source offset
    ``o``, target (B,3,H,W) in [0, 1], V (B,1,H,W) the visibility mask; each list holds one
    (B,3,H,W) tensor per scale at full resolution, without gradient. A replaced AFNet is neither
    run nor trained, and L_rs (which regularises AFNet's C) is off.
    extras: what each training sample must carry; needs_depth: the target's GT depth too.
    """

    calibrate: Callable[[Batch, int, torch.Tensor, torch.Tensor], tuple[list[torch.Tensor], list[torch.Tensor]]]
    extras: tuple[SampleExtra, ...] = ()
    needs_depth: bool = False


@dataclass(frozen=True)
class MotionSource:
    """Replaces PoseNet in the full objective.

    motion(batch, o, depth0) -> T_src_tgt (B,4,4) float32 mapping target-camera points into the
    camera of source ``o``, in the units of DepthNet's full-resolution depth ``depth0``
    (B,1,H,W; None where the objective has none). A replaced PoseNet is neither run nor trained.
    """

    motion: Callable[[Batch, int, torch.Tensor | None], torch.Tensor]
    extras: tuple[SampleExtra, ...] = ()
    needs_depth: bool = False


APPEARANCE_SOURCES: dict[str, AppearanceSource] = {}
MOTION_SOURCES: dict[str, MotionSource] = {}


def register_appearance(name: str, source: AppearanceSource) -> None:
    """Make ``method.appearance: name`` mean ``source`` (re-registering a name replaces it)."""
    if name == NETWORK_APPEARANCE:
        raise ValueError(f"{name!r} is AFNet's own name")
    APPEARANCE_SOURCES[name] = source


def register_motion(name: str, source: MotionSource) -> None:
    """Make ``method.motion: name`` mean ``source`` (re-registering a name replaces it)."""
    if name == NETWORK_MOTION:
        raise ValueError(f"{name!r} is PoseNet's own name")
    MOTION_SOURCES[name] = source


def appearance_source(name: str) -> AppearanceSource | None:
    """The registered source ``name``; None for AFNet; ReconError naming the choices otherwise."""
    return _lookup("appearance", name, NETWORK_APPEARANCE, APPEARANCE_SOURCES)


def motion_source(name: str) -> MotionSource | None:
    """The registered source ``name``; None for PoseNet; ReconError naming the choices otherwise."""
    return _lookup("motion", name, NETWORK_MOTION, MOTION_SOURCES)


def _lookup(field: str, name: str, own: str, registered: dict):
    if name == own:
        return None
    if name not in registered:
        choices = " or ".join([own, *sorted(registered)])
        raise ReconError(f"config: method.{field} {name!r}: choose {choices} (a module listed in the config's "
                         "plugins registers the others)")
    return registered[name]


def load_plugins(modules: list[str]) -> None:
    """Import each module of a config's ``plugins`` (they register sources as they load)."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as e:
            raise ReconError(f"config: plugins: cannot import {name!r} ({e}); run from the folder that holds it "
                             "or add that folder to PYTHONPATH") from None
