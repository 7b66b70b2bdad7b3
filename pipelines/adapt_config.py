"""Settings of use-time adaptation (``recon run --adapt``, ``recon adapt``) as dataclasses whose
fields declare their CLI flags (``recon.cliargs``). Standard library only, so ``recon --help``
stays instant; the work is in ``pipelines.adapt``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pipelines.view_options import FitChoice, data_root_option, fit_option, mask_option, undistort_option
from recon import validate as V
from recon.cliargs import option
from recon.config import parse_size
from recon.data.badframes import BadFrameConfig

DEFAULT_STEPS = 100
"""Optimiser steps when neither --adapt-steps nor --adapt-minutes is given. Measured on the held-out
colon clip (seed 201, 90 frames, 160x128, severe; demo model, lr 5e-4, batch 4, 1 thread on the
shared 2-core AMD EPYC): depth Abs Rel 0.218 before, 0.111 after 100 steps (43 s), 0.118 / 0.122 /
0.122 after 200 / 300 / 400 while the held-out photometric error kept falling (0.0182 -> 0.0154)
and the depth consistency's share within 5 % fell from 0.79 to 0.68: the photometric optimum of
one clip overfits beyond ~100 steps. About a minute of training here, well inside the five minutes
a 100-frame 160x128 clip may take on a 2-core laptop."""


@dataclass
class AdaptConfig:
    """Fine-tuning the loaded networks on the input video with the self-supervised objective."""

    steps: int | None = option(None, "optimiser steps of the adaptation", flag="adapt-steps",
                               default_text=f"{DEFAULT_STEPS}, or unbounded when --adapt-minutes is given")
    minutes: float | None = option(None, "wall-clock budget of the adaptation's training (stops at whichever "
                                         "of steps and minutes comes first)", flag="adapt-minutes")
    lr: float = option(5e-4, "Adam learning rate of the adaptation (the demo model's training rate; 3e-4 and 1e-3 did as well on benchmarks/adapt.py's colon clip)", flag="adapt-lr")
    batch_size: int = option(4, "snippets per adaptation step", flag="adapt-batch-size")
    networks: Literal["depth-pose", "depth-pose-af"] = option(
        "depth-pose", "networks that adapt: DepthNet + PoseNet (the default: as good as also adapting AFNet on "
        "benchmarks/adapt.py, and faster), or with AFNet; OFNet stays frozen (its visibility mask and "
        "registration are the objective's reference)", flag="adapt-networks")
    holdout_every: int = option(10, "every N-th frame is held out as a target (never trained on) to measure the "
                                    "photometric error before and after", flag="adapt-holdout")
    seed: int = option(0, "seed of the adaptation's data order", flag="adapt-seed")
    cache: bool = option(True, "reuse an earlier adaptation of the same frames, settings and source weights "
                               "(kept in $RECON_CACHE/adapt, default ~/.cache/recon/adapt)", flag="adapt-cache")

    def network_names(self) -> tuple[str, ...]:
        return ("depth", "pose", "af") if self.networks == "depth-pose-af" else ("depth", "pose")


def check_adaptation(cfg: AdaptConfig) -> None:
    """One-line errors for adaptation settings no video could make valid (budgets, rates, the
    held-out spacing), before anything is opened or written."""
    V.at_least("--adapt-steps", cfg.steps, 1)
    V.positive("--adapt-minutes", cfg.minutes)
    V.positive("--adapt-lr", cfg.lr)
    V.at_least("--adapt-batch-size", cfg.batch_size, 1)
    V.at_least("--adapt-holdout", cfg.holdout_every, 2)


@dataclass
class AdaptCommandConfig:
    """Settings of ``recon adapt``."""

    sequence: str = option("", "a video file, an image folder or a spec (scared/d1k1, synthetic/NAME)",
                           default_text="required")
    intrinsics: str | None = option(None, "camera intrinsics (a 3x3 text file, calibration YAML/JSON, or "
                                          "fx,fy,cx,cy); overrides the sequence's own", metavar="SPEC")
    data_root: str | None = data_root_option()
    weights: str | None = option(None, "source weights: a recon checkpoint, a reference weights folder, or "
                                 "demo (the shipped demo model)", default_text="demo")
    out: str | None = option(None, "where to write the adapted checkpoint (the weights and their provenance)",
                             metavar="WEIGHTS.ckpt", default_text="required")
    size: tuple[int, int] | None = option(None, "working resolution WxH", parse=parse_size, metavar="WxH",
                                          default_text="the size the weights were trained at")
    max_frames: int | None = option(None, "use only the first N frames", flag="frames", metavar="N")
    device: Literal["auto", "cpu", "cuda"] = option("auto", "device for the networks")
    undistort: bool = undistort_option()
    mask: str = mask_option()
    fit: FitChoice = fit_option()
    progress: bool = option(True, "show a progress bar (on a terminal)")
    adaptation: AdaptConfig = option(default_factory=AdaptConfig)
    bad_frames: BadFrameConfig = option(default_factory=BadFrameConfig)
