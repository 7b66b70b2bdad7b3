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
    from pipelines.engine_option import ENGINE_HELP, ENGINE_NAMES
    from pipelines.view_options import FIT_HELP, MASK_HELP
    from recon.cliargs import add_config_arguments
    from recon.commands.info import add_bad_frame_arguments, add_input_arguments
    from recon.lock import OutputOptions

    parser.add_argument("--weights", required=True,
                        help="reference weights folder, recon checkpoint (.ckpt/.pth), or demo (the shipped demo model); loaded with "
                             "torch.load(weights_only=True), files that would run code are refused")
    parser.add_argument("--input", "--sequence", "-s", dest="input", required=True,
                        help="a video, an image, a folder of ordered frames (png/jpg/bmp, natural sort order), or "
                             "a sequence spec/folder as for `recon run --sequence`")
    parser.add_argument("--out", required=True, help="output folder (created if missing; see --overwrite)")
    add_config_arguments(parser, OutputOptions)
    parser.add_argument("--size", default=None, metavar="WxH",
                        help="network input size, multiples of 32; default: the size the weights were trained at "
                             "(a reference folder's encoder.pth width/height, a recon checkpoint's training size), "
                             "else 320x256")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                        help="auto = cuda when available, else cpu")
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16", "fp16"],
                        help="auto = bf16 on CPUs with AVX512-BF16/AMX and on CUDA (fp16 on older GPUs), else "
                             "fp32; fp32 = exact reference arithmetic")
    parser.add_argument("--batch-size", type=int, default=8, help="frames per forward pass")
    parser.add_argument("--engine", default="torch", choices=ENGINE_NAMES, help=ENGINE_HELP.replace("%", "%%"))
    parser.add_argument("--png", action="store_true", help="also write colour-mapped disparity PNGs to OUT/png/")
    parser.add_argument("--pose-scale", type=float, default=None,
                        help="PoseNet output scale: 0.001 for AF-SfMLearner weights (used for reference folders "
                             "when not given; a recon checkpoint keeps its own), 0.01 for Monodepth2 weights")
    parser.add_argument("--monodepth2", action="store_true",
                        help="weights are Monodepth2's own: normalise inputs with (x - 0.45) / 0.225 inside the "
                             "encoders as Monodepth2 does, and use pose scale 0.01 unless --pose-scale is given")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="hide the progress bar")
    parser.add_argument("--mask", default="auto", metavar="auto|none|FILE", help=MASK_HELP.replace("%", "%%"))
    parser.add_argument("--fit", default="crop", choices=["crop", "pad"], help=FIT_HELP)
    add_input_arguments(parser)
    add_bad_frame_arguments(parser)


def run(args) -> int:
    from pipelines.predict import PredictConfig, parse_network_size, predict
    from recon.cliargs import config_from_args
    from recon.commands.info import bad_frame_config
    from recon.lock import OutputOptions

    cfg = PredictConfig(
        weights=args.weights, input=args.input, out=args.out,
        size=parse_network_size(args.size) if args.size else None,
        device=args.device, precision=args.precision, batch_size=args.batch_size, engine=args.engine,
        png=args.png, pose_scale=args.pose_scale, monodepth2=args.monodepth2, progress=args.progress,
        data_root=args.data_root, intrinsics=args.intrinsics, undistort=args.undistort, mask=args.mask, fit=args.fit,
        overwrite=config_from_args(OutputOptions, args).overwrite,
        bad_frames=bad_frame_config(args),
    )
    summary = predict(cfg)
    for notice in summary["notices"]:
        print(f"NOTICE: {notice}", file=sys.stderr)
    w, h = summary["settings"]["size"]
    undistorted = ", undistorted" if summary["input"]["undistorted"] else ""
    print(f"recon predict: {summary['num_frames']} frames, {summary['num_poses']} poses at {w}x{h}{undistorted} "
          f"({summary['device']}, {summary['precision']}, {summary['frames_per_second']} frames/s) -> {args.out}")
    return 0
