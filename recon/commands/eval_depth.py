"""`recon eval-depth`: Table 2's depth metrics with 95% CIs and paired tests."""

HELP = "evaluate predicted depth against GT (Table 2 metrics, median scaling, confidence intervals)"
DESCRIPTION = (
    "Protocol (the reference's evaluate_depth.py): per frame, a depth prediction is resized to the GT size "
    "(bilinear); a disparity (--disp: DepthNet's sigmoid output, scaled by disp_to_depth with min 0.1 / max "
    "150; --scaled-disp: the reference's --save_pred_disps file, already scaled) is resized as disparity and "
    "then inverted, the reference's order. GT pixels in (min, max) mm are evaluated, the prediction is "
    "multiplied by median(gt)/median(pred) over them (unless --no-median-scaling) and clamped to [min, max]. "
    "Metrics are averaged over frames. Prints a Markdown table; --json writes all numbers."
)
EPILOG = """\
JSON keys (exactly these):
  abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3   {"mean": m, "ci95": [lo, hi]} over evaluated frames
  n_frames            frames evaluated
  n_frames_total      predicted frames paired with a GT frame
  n_frames_excluded   frames without any valid GT / prediction pixel
  per_frame           [{"frame" (GT index), <7 metrics>, "scale", "n_valid", "n_excluded", "n_nonfinite"}]
  warnings            [{"frame", "kind", "count", "message"}], kind: nonfinite_pred (count = NaN/inf
                      input pixels, excluded), no_valid_gt / no_valid_pred (frame excluded)
  protocol            {"min_depth", "max_depth", "median_scaling", "pred_kind"}
  units               {metric: unit}: abs_rel "ratio", sq_rel / rmse "mm", rmse_log "log ratio", a1-a3
                      "fraction", scale "ratio", min_depth / max_depth "mm" (per_frame and compare alike)
  compare             null, or {"pred", "n_frames", "metrics": {<metric>: {"mean", "ci95",
                      "mean_diff" (pred - compare), "t_test_p", "wilcoxon_p"}}}
  settings            the options used
Inputs: --pred a .npy/.npz stack (N,h,w) (npz key depth/disp/data/arr_0, optional 'frames' = GT
frame index of each entry), a `recon predict` folder (depth.npy / disp.npy) or a `recon run` folder
(depth.npz with its frame indices, so keyframe-only runs pair with their GT frames; else
depth/*.png uint16 in 0.01 mm); --gt a .npy stack (N,H,W) mm, an .npz with key data or arr_0 (the
reference's gt_depths.npz, `recon export-gt`) or a sequence spec/folder.
Exit status 2 on unusable input (different frame counts, unreadable files, no evaluable frame)."""


def add_arguments(parser) -> None:
    import argparse

    from pipelines.evaluate import DepthEvalConfig
    from recon.cliargs import add_config_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    add_config_arguments(parser, DepthEvalConfig)
    add_pred_kind_arguments(parser)
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def add_pred_kind_arguments(parser) -> None:
    """--disp / --scaled-disp: the command line's spelling of ``pred_kind`` (default depth)."""
    kind = parser.add_mutually_exclusive_group()
    kind.add_argument("--disp", action="store_true",
                      help="prediction is DepthNet's sigmoid disparity (disp_to_depth min 0.1, max 150; resized as "
                           "disparity)")
    kind.add_argument("--scaled-disp", action="store_true",
                      help="prediction is scaled disparity 1/depth, e.g. the reference's --save_pred_disps .npy "
                           "(resized as disparity)")


def pred_kind(args) -> str:
    """The prediction kind named by --disp / --scaled-disp (default depth)."""
    return "sigmoid" if args.disp else "disparity" if getattr(args, "scaled_disp", False) else "depth"


def run(args) -> int:
    import dataclasses

    from pipelines.evaluate import DepthEvalConfig, evaluate_depth, markdown_table
    from recon.cliargs import config_from_args
    from recon.io import write_json_atomic
    from recon.metrics import DEPTH_METRICS
    from recon.validate import writable_file

    if args.json:  # checked before the evaluation runs: nothing is computed for an unwritable file
        writable_file("--json", args.json)
    cfg = dataclasses.replace(config_from_args(DepthEvalConfig, args), pred_kind=pred_kind(args))
    result = evaluate_depth(cfg)
    if args.json:
        write_json_atomic(args.json, result)
    print(markdown_table(result, DEPTH_METRICS, f"depth: {result['n_frames']}/{result['n_frames_total']} frames"))
    if result["warnings"]:
        print(f"\n{len(result['warnings'])} warning(s); first: {result['warnings'][0]['message']}")
    return 0
