"""Variants of the adaptation's objective and settings on a *tuning* clip (not the benchmark's):

    .venv/bin/python research/scripts/adapt_variants.py SEQUENCE_FOLDER [base,in_view,offsets2,offsets12,lr1e-3,lrX,stepsN,lrX-stepsN] [--out NAME.json]

Each variant fine-tunes the demo model for the default 100 steps (2 threads) on the clip's frames
(every 10th held out) and reports the held-out photometric error, the held-out depth consistency's
share within 5 %, and depth Abs Rel against the clip's GT (every 3rd frame; GT only for this
evaluation). Variants: ``base`` (the defaults), ``in_view`` (``method.use_in_view_mask``),
``offsets2`` (sources at -2, +2), ``offsets12`` (-2, -1, +1, +2), ``lr1e-3``. Measured on colon seed
203 (90 frames, 160x128, severe; shared 2-core AMD EPYC): Abs Rel 0.228 before; base 0.132,
in_view 0.131, offsets2 0.149, offsets12 0.140, lr1e-3 0.136 -- the defaults stay
(results/adapt_variants_stage_a.json). With the stage-B demo model (which saw colon clips) every
variant made the same clip's depth worse: Abs Rel 0.117 before; base 0.143, lr 1e-4 0.124, lr 2e-4
0.123, 50 steps 0.125, lr 1e-4 x 200 steps 0.133, while the held-out photometric error fell in every
case (results/adapt_variants_stage_b.json): the photometric objective alone no longer points to
better depth there, which is why the run's gate also checks the depth consistency. Prints one line
per variant; writes research/results/<--out, default adapt_variants.json>.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main(argv: list[str]) -> int:
    import torch

    from pipelines import adapt as A
    from pipelines.adapt_config import AdaptConfig
    from pipelines.run_plan import DEMO_WEIGHTS
    from recon.checkpoints import load_weights
    from recon.data import open_sequence
    from recon.training.dataset import SnippetDataset
    from recon.evaluation import DepthEvaluator, DepthProtocol

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    seq, w, size = open_sequence(argv[0]), load_weights(DEMO_WEIGHTS), (160, 128)
    method, lw = A._objective_settings(w)
    n, held = len(seq), A.heldout_positions(len(seq), 10)
    _, test = A._datasets(seq, n, size, 10, 0)

    def abs_rel(nets) -> float:
        ev = DepthEvaluator(DepthProtocol(), pred_kind="sigmoid", label="variants")
        for i in range(0, n, 3):
            img = torch.from_numpy(np.ascontiguousarray(seq.frame(i, size=size).image)).permute(2, 0, 1)[None]
            with torch.no_grad():
                ev.add(i, nets.depth(img).disp[0][0, 0].numpy(), seq.frame(i, with_depth=True).depth)
        return round(float(ev.means()["abs_rel"]["mean"] if isinstance(ev.means()["abs_rel"], dict)
                           else ev.means()["abs_rel"]), 4)

    def snippets(offsets):
        m = max(abs(o) for o in offsets)
        return SnippetDataset([(seq, t) for t in range(m, n - m) if t not in held], size=size,
                              frame_offsets=offsets, augment=False)

    variants = {"base": (method, (0, -1, 1), AdaptConfig()),
                "in_view": (dataclasses.replace(method, use_in_view_mask=True), (0, -1, 1), AdaptConfig()),
                "offsets2": (method, (0, -2, 2), AdaptConfig()),
                "offsets12": (method, (0, -2, -1, 1, 2), AdaptConfig()),
                "lr1e-3": (method, (0, -1, 1), AdaptConfig(lr=1e-3))}

    def variant(name: str):
        """A named variant, or ``lrX`` / ``stepsN`` / ``lrX-stepsN`` on the defaults."""
        if name in variants:
            return variants[name]
        kw = {}
        for part in name.split("-steps"):
            if part.startswith("lr"):
                kw["lr"] = float(part[2:])
            elif part.startswith("steps"):
                kw["steps"] = int(part[5:])
            else:
                kw["steps"] = int(part)
        return method, (0, -1, 1), AdaptConfig(**kw)

    rows = {"before": {"abs_rel": abs_rel(w.networks)}}
    print("before", rows["before"], flush=True)
    for name in (argv[1].split(",") if len(argv) > 1 and not argv[1].startswith("--") else list(variants)):
        m, offsets, cfg = variant(name)
        nets, t0 = copy.deepcopy(w.networks), time.time()
        steps, _ = A._train(nets, snippets(offsets), cfg, m, lw, torch.device("cpu"), None, False)
        c = A.heldout_consistency(nets, test)
        rows[name] = {"steps": steps, "seconds": round(time.time() - t0, 1),
                      "heldout": round(A.heldout_error(nets, test).mean, 4), "consistency_share": round(c.share, 3),
                      "abs_rel": abs_rel(nets)}
        print(name, rows[name], flush=True)
    name = argv[argv.index("--out") + 1] if "--out" in argv else "adapt_variants.json"
    out = REPO / "research" / "results" / name
    from recon.provenance import display_path  # no machine paths in results

    shown = display_path(argv[0])
    out.write_text(json.dumps({"command": " ".join(["python", "research/scripts/adapt_variants.py", shown, *argv[1:]]),
                               "sequence": shown, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
