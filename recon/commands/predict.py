"""`recon predict`: depth and relative poses for an image or a folder of frames."""

import sys

HELP = "predict disparity/depth (and poses for a sequence) with trained or released weights"

DESCRIPTION = (
    "Run DepthNet on every frame and PoseNet on consecutive pairs. --input takes what --sequence of "
    "`recon run` / `recon info` takes: a video (.mp4, .avi, .mov, .mkv), an image or a folder of "
    "frames, a spec (scared/d1k1, hamlyn/NAME, synthetic/NAME) or a SCARED folder in either layout; "
    "frames are undistorted when distortion coefficients are known. The network runs at --size, "
    "else at the size the weights were trained at. Writes to --out: disp.npy (N,H,W float32, "
    "scale-0 sigmoid disparity at the network size), depth.npy (N,H,W float32, disparity converted "
    "with min depth 0.1 / max depth 150), for >= 2 frames poses.npy (M,4,4 float64; one entry per pair "
    "of consecutive frame numbers a, a+1, from source = frame a+1, target = frame a: it maps camera-a "
    "points into camera a+1) with pose_frames.npy (M,2 int64, the frame numbers a, a+1; M = N-1 unless "
    "numbered files are missing: motions across a missing frame are skipped and reported), "
    "timestamps.npy (N float64 seconds) when the input knows them (videos), optional colour-mapped "
    "PNGs, and predict.json with provenance and settings. --weights takes a Monodepth2/AF-SfMLearner "
    "weights folder (encoder.pth, depth.pth, pose_encoder.pth, pose.pth, ...) or a recon checkpoint file."
)


def add_arguments(parser) -> None:
    from pipelines.predict import PredictConfig
    from recon.cliargs import add_config_arguments

    add_config_arguments(parser, PredictConfig, {"bad_frames": "broken frames"})


def run(args) -> int:
    from pipelines.predict import PredictConfig, predict
    from recon.cliargs import config_from_args

    cfg = config_from_args(PredictConfig, args)
    summary = predict(cfg)
    for notice in summary["notices"]:
        print(f"NOTICE: {notice}", file=sys.stderr)
    w, h = summary["settings"]["size"]
    undistorted = ", undistorted" if summary["input"]["undistorted"] else ""
    print(f"recon predict: {summary['num_frames']} frames, {summary['num_poses']} poses at {w}x{h}{undistorted} "
          f"({summary['device']}, {summary['precision']}, {summary['frames_per_second']} frames/s) -> {args.out}")
    return 0
