"""Broken frames: what a command does with a frame it cannot use, by one stated rule.

A frame is *bad* when its file cannot be decoded (corrupt or truncated image, an undecodable
video packet, a frame lost from a truncated video) or has another size than the sequence's
first frame. Readers raise ``BadFrameError`` for it (a ``ReconError``: without a rule attached
the command stops with that one-line message, as before).

The rule (``BadFrameConfig``, flags ``--on-bad-frame`` and ``--max-bad-frames`` on every command
that reads frames: run, predict, adapt, info):

* ``--on-bad-frame skip`` (default): the frame is left out; ``Sequence.frame`` raises
  ``SkippedFrame`` for it and the reading loops go on with the next frame. Every other frame
  keeps its position, frame number and timestamp (nothing is renumbered); a motion across a
  skipped frame is estimated from the two frames around it, as across a missing file. The
  skipped frames are listed (position, frame number, why) in the command's summary.
* the limit: the command stops with an error once *more than* ``--max-bad-frames`` of the frames
  it reads are bad: a count ``N`` or a share ``X%`` of those frames (default 5 %; ``0`` stops at
  the first bad frame).
* ``--on-bad-frame fail``: stop at the first bad frame with its error, naming the file or frame.

The first frame of an image folder must be readable (it sets the sequence's size); a video's
first decodable frame does.

Standard library only at top level (imported by ``recon --help`` through the configs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from recon.cliargs import option
from recon.errors import ReconError
from recon.provenance import display_path

OnBadFrame = Literal["skip", "fail"]
DEFAULT_LIMIT = "5%"


class BadFrameError(ReconError):
    """One frame cannot be used (undecodable, truncated, lost, another size). The message names
    the file or the frame and the fix, as every ReconError's."""


class SkippedFrame(ReconError):
    """``Sequence.frame(i)`` for a frame the rule leaves out (``--on-bad-frame skip``): reading
    loops catch it and go on. ``position``: the frame's position in the sequence."""

    def __init__(self, message: str, position: int):
        super().__init__(message)
        self.position = int(position)


def parse_bad_frame_limit(text: str) -> str:
    """``--max-bad-frames``: ``N`` (a count >= 0) or ``X%`` (0 <= X <= 100); returns it normalised
    (``"3"``, ``"5%"``). ReconError naming the value otherwise."""
    s = str(text).strip()
    try:
        if s.endswith("%"):
            x = float(s[:-1])
            if not (math.isfinite(x) and 0 <= x <= 100):
                raise ValueError
            return f"{x:g}%"
        n = int(s)
        if n < 0:
            raise ValueError
        return str(n)
    except ValueError:
        raise ReconError(f"--max-bad-frames {text!r}: give a count N >= 0 (e.g. 3) or a share X% of the "
                         f"frames with 0 <= X <= 100 (e.g. {DEFAULT_LIMIT})") from None


def bad_frame_limit(limit: str, frames: int) -> int:
    """The most bad frames allowed among ``frames``: the count itself, or floor(X % x frames)."""
    limit = parse_bad_frame_limit(limit)
    if limit.endswith("%"):
        return math.floor(float(limit[:-1]) / 100.0 * int(frames) + 1e-9)
    return int(limit)


@dataclass
class BadFrameConfig:
    """What a command does with frames it cannot use (see ``recon.data.badframes``)."""

    on_bad_frame: OnBadFrame = option(
        "skip", "a frame that cannot be decoded (corrupt or truncated file, lost video packet) or has another "
                "size: skip = leave it out and go on (it is named in the summary; the other frames keep their "
                "numbers and timestamps); fail = stop with an error naming it")
    max_bad_frames: str = option(
        DEFAULT_LIMIT, "with --on-bad-frame skip: stop with an error once more than this many of the frames read "
                       "are bad: a count N or a share X% of the frames (0: stop at the first)",
        parse=parse_bad_frame_limit, metavar="N|X%")


@dataclass(frozen=True)
class BadFrame:
    """A frame left out: its position, its frame number and why (the reader's one-line message)."""

    position: int
    frame_number: int
    reason: str

    def to_dict(self) -> dict:
        return {"position": self.position, "frame": self.frame_number, "reason": self.reason}


@dataclass(frozen=True)
class BadFrameReport:
    """The summaries' ``bad_frames`` block: the rule, the limit it came to among ``frames_read``
    frames, and the frames skipped."""

    rule: str
    max_bad_frames: str
    limit: int
    frames_read: int
    skipped: tuple[BadFrame, ...]

    def to_dict(self) -> dict:
        return {"rule": self.rule, "max_bad_frames": self.max_bad_frames, "limit": self.limit,
                "frames_read": self.frames_read, "skipped": len(self.skipped),
                "frames": [b.frame_number for b in self.skipped], "details": [b.to_dict() for b in self.skipped]}


class BadFrames:
    """The bad frames met so far among the ``frames`` a command reads, and the rule.

    ``record`` raises the ReconError that stops the command when the rule says so (``fail``, or
    one frame over the limit), else returns the ``SkippedFrame`` to raise to the reader.
    """

    def __init__(self, cfg: BadFrameConfig, frames: int, root=None):
        self.cfg = cfg
        self._root = str(root) if root is not None else None  # shown as display_path in the summary
        self.frames = int(frames)
        self.limit = bad_frame_limit(cfg.max_bad_frames, self.frames)
        self._bad: dict[int, BadFrame] = {}

    def __len__(self) -> int:
        return len(self._bad)

    def is_bad(self, position: int) -> bool:
        return int(position) in self._bad

    @property
    def positions(self) -> list[int]:
        return sorted(self._bad)

    def skipped(self, position: int) -> SkippedFrame:
        b = self._bad[int(position)]
        return SkippedFrame(f"frame {b.frame_number} skipped (--on-bad-frame skip): {b.reason}", b.position)

    def record(self, position: int, frame_number: int, error: Exception) -> SkippedFrame:
        """Note that frame ``position`` is bad because of ``error``; see the class docstring."""
        position = int(position)
        if position >= self.frames:  # beyond what the command reads: not counted, not skipped
            raise error
        if self.cfg.on_bad_frame == "fail":
            raise ReconError(f"{error} (--on-bad-frame fail; --on-bad-frame skip leaves such frames out)") from None
        if position not in self._bad:
            reason = str(error)
            if self._root:
                reason = reason.replace(self._root, display_path(self._root))
            self._bad[position] = BadFrame(position, int(frame_number), reason)
            if len(self._bad) > self.limit:
                first = self._bad[min(self._bad)]
                raise ReconError(
                    f"{len(self._bad)} of {self.frames} frames are unusable, more than --max-bad-frames "
                    f"{self.cfg.max_bad_frames} allows (frames {', '.join(str(self._bad[p].frame_number) for p in self.positions[:5])}"
                    f"{' ...' if len(self._bad) > 5 else ''}); the first: {first.reason}; repair the input or raise "
                    "--max-bad-frames") from None
        return self.skipped(position)

    def report(self) -> BadFrameReport:
        """What the summaries list (``BadFrameReport``)."""
        return BadFrameReport(self.cfg.on_bad_frame, self.cfg.max_bad_frames, self.limit, self.frames,
                              tuple(self._bad[p] for p in self.positions))

    def to_dict(self) -> dict:
        """The summary's ``bad_frames`` block (``report().to_dict()``)."""
        return self.report().to_dict()

    def notice(self) -> str | None:
        """One line for the command's notices, None when no frame was skipped."""
        if not self._bad:
            return None
        nums = [str(self._bad[p].frame_number) for p in self.positions]
        return (f"{len(nums)} bad frame(s) skipped (--on-bad-frame skip): frame {', '.join(nums[:10])}"
                f"{' ...' if len(nums) > 10 else ''} ({self._bad[self.positions[0]].reason}); the others keep "
                "their numbers and timestamps")


def guard_frames(seq, cfg: BadFrameConfig | None, frames: int | None = None) -> BadFrames | None:
    """Attach the rule ``cfg`` to ``seq`` for its first ``frames`` frames (default all) and record
    the bad frames the reader already knows (a video's scan: ``seq.known_bad_frames()``); raises
    when they already break the rule. None (``cfg`` None): bad frames raise as before."""
    if cfg is None:
        seq.bad_frames = None
        return None
    n = len(seq) if frames is None else min(int(frames), len(seq))
    log = BadFrames(cfg, n, getattr(seq, "root", None))
    seq.bad_frames = log
    known = getattr(seq, "known_bad_frames", None)
    for position, error in (known() if callable(known) else []):
        if position < n:
            log.record(position, seq.frame_ids[position], error)
    return log


__all__ = [
    "DEFAULT_LIMIT",
    "BadFrame",
    "BadFrameConfig",
    "BadFrameError",
    "BadFrameReport",
    "BadFrames",
    "SkippedFrame",
    "bad_frame_limit",
    "guard_frames",
    "parse_bad_frame_limit",
]
