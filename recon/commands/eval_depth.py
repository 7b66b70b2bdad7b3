"""`recon eval-depth`: Table 2's depth metrics with 95% CIs and paired tests."""

HELP = "evaluate predicted depth against GT (Table 2 metrics, median scaling, confidence intervals)"
DESCRIPTION = (
    "Per frame: the prediction is resized to the GT size (bilinear), GT pixels in (min, max) are "
    "evaluated, the prediction is multiplied by median(gt)/median(pred) (unless "
    "--no-median-scaling) and clamped to [min, max]. Prints a Markdown table; --json writes all numbers."
)
EPILOG = """\
JSON keys (exactly these):
  abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3   {"mean": m, "ci95": [lo, hi]} over evaluated frames
  n_frames            frames evaluated
  n_frames_total      frames in the GT
  n_frames_excluded   frames without any valid GT / prediction pixel
  per_frame           [{"frame", <7 metrics>, "scale", "n_valid", "n_excluded", "n_nonfinite"}]
  warnings            [{"frame", "kind", "count", "message"}], kind: nonfinite_pred (count = NaN/inf
                      input pixels, excluded), no_valid_gt / no_valid_pred (frame excluded)
  compare             null, or {"pred", "n_frames", "metrics": {<metric>: {"mean", "ci95",
                      "mean_diff" (pred - compare), "t_test_p", "wilcoxon_p"}}}
  settings            the options used
Inputs: --pred a .npy stack (N,h,w), a `recon predict` folder (depth.npy / disp.npy) or a `recon run`
folder (depth.npz key depth, or depth/*.png uint16 in 0.01 mm); --gt a .npy stack (N,H,W) mm, an
.npz with key data (the reference's gt_depths.npz, `recon export-gt`) or a sequence spec/folder.
Exit status 2 on unusable input (different frame counts, unreadable files, no evaluable frame)."""


def add_arguments(parser) -> None:
    import argparse

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--pred", required=True, help="predicted depth: .npy stack or recon predict/run output folder")
    parser.add_argument("--gt", required=True, help="GT depth: .npy stack, .npz (key data) or sequence spec (scared/d1k1, folder)")
    parser.add_argument("--min-depth", type=float, default=1e-3, help="GT valid above this (mm); predictions clamped to it (default 1e-3)")
    parser.add_argument("--max-depth", type=float, default=150.0, help="GT valid below this (mm); 150 SCARED/Hamlyn, 180 SERV-CT (default 150)")
    parser.add_argument("--no-median-scaling", action="store_true", help="compare absolute depths (no per-frame median scale)")
    parser.add_argument("--disp", action="store_true", help="prediction is sigmoid disparity (converted with min 0.1, max 150)")
    parser.add_argument("--compare", metavar="P2", help="second prediction: paired t-test and Wilcoxon p-values per metric")
    parser.add_argument("--data-root", help="data root for sequence specs (default $RECON_DATA, else ./data)")
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def run(args) -> int:
    from pipelines.evaluate import DepthEvalConfig, evaluate_depth, markdown_table
    from recon.io import write_json_atomic
    from recon.metrics import DEPTH_METRICS

    cfg = DepthEvalConfig(pred=args.pred, gt=args.gt, min_depth=args.min_depth, max_depth=args.max_depth,
                          median_scaling=not args.no_median_scaling, disp=args.disp, compare=args.compare,
                          data_root=args.data_root)
    result = evaluate_depth(cfg)
    if args.json:
        write_json_atomic(args.json, result)
    print(markdown_table(result, DEPTH_METRICS, f"depth: {result['n_frames']}/{result['n_frames_total']} frames"))
    if result["warnings"]:
        print(f"\n{len(result['warnings'])} warning(s); first: {result['warnings'][0]['message']}")
    return 0
