"""What a use-time adaptation returns (``pipelines.adapt.adapt_sequence``): ``AdaptOutcome``.

Apart from ``pipelines.adapt`` so that the run's plan and summary can name the type without
importing the adaptation (which imports them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from recon import quality as Q


@dataclass
class AdaptOutcome:
    """What ``adapt_sequence`` returns (``to_dict`` for JSON; ``networks`` stays in memory).

    accepted: the gate let the adaptation through (``networks`` are then the adapted ones, else
    the source's, untouched); reason: one line saying why; cached: reused from the cache (no
    training); key: the cache key; steps, seconds: training done (0 when cached: the values of
    the run that trained are in ``provenance``); before / after: held-out photometric errors;
    consistency_before / _after: held-out depth consistency (median relative error, share within
    5 %); provenance: what the adapted checkpoint records.
    """

    accepted: bool
    reason: str
    cached: bool
    key: str
    steps: int
    seconds: float
    before: Q.HeldOutError
    after: Q.HeldOutError
    consistency_before: Q.Consistency
    consistency_after: Q.Consistency
    provenance: dict = field(default_factory=dict)
    checkpoint: str | None = None
    """Where the adapted checkpoint was written (``save_adapted``), None until then."""
    networks: Any = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "reason": self.reason, "cached": self.cached, "key": self.key,
                "steps": self.steps, "seconds": round(self.seconds, 3), "heldout_before": self.before.to_dict(),
                "heldout_after": self.after.to_dict(), "consistency_before": self.consistency_before.to_dict(),
                "consistency_after": self.consistency_after.to_dict(), "checkpoint": self.checkpoint}
