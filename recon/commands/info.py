"""`recon info`: open a sequence and print its summary (layout, frames, K, ground truth)."""

HELP = "print the summary of a sequence (layout, frames, intrinsics, ground truth)"
DESCRIPTION = (
    "Open a sequence (scared/d1k1, hamlyn/NAME, synthetic/NAME, a folder path or a video file; "
    "layouts and intrinsics formats in data/README.md) and print its summary, including the "
    "intrinsics the frames are read with and whether they are undistorted. With --check every "
    "frame, GT depth map and pose is read and validated, which finds corrupt, truncated or "
    "odd-sized frames anywhere in the sequence. With a stereo input (--right or --stereo, and "
    "--stereo-calib) it states the rig: baseline in mm, how T's unit was decided, the calibration file."
)


def add_input_arguments(parser) -> None:
    """--data-root, --intrinsics and --(no-)undistort (``pipelines.view_options.InputOptions``):
    how a --sequence spec is opened."""
    from pipelines.view_options import InputOptions
    from recon.cliargs import add_config_arguments

    add_config_arguments(parser, InputOptions)


def input_options(args):
    """The ``InputOptions`` of the flags given."""
    from pipelines.view_options import InputOptions
    from recon.cliargs import config_from_args

    return config_from_args(InputOptions, args)


def add_progress_argument(parser) -> None:
    """--(no-)progress (``pipelines.view_options.ProgressOptions``), for the commands without a config."""
    from pipelines.view_options import ProgressOptions
    from recon.cliargs import add_config_arguments

    add_config_arguments(parser, ProgressOptions)


def show_progress(args) -> bool:
    return getattr(args, "progress", True)


def add_bad_frame_arguments(parser) -> None:
    """--on-bad-frame and --max-bad-frames (``recon.data.badframes.BadFrameConfig``, declared once)."""
    from recon.cliargs import add_config_arguments
    from recon.data.badframes import BadFrameConfig

    add_config_arguments(parser.add_argument_group("broken frames"), BadFrameConfig)


def bad_frame_config(args):
    """The ``BadFrameConfig`` of the flags given."""
    from recon.cliargs import config_from_args
    from recon.data.badframes import BadFrameConfig

    return config_from_args(BadFrameConfig, args)


def add_arguments(parser) -> None:
    from pipelines.view_options import StereoInputConfig  # the flags recon run has, declared once
    from recon.cliargs import add_config_arguments

    parser.add_argument("--sequence", "-s", required=True,
                        help="sequence spec (scared/d1k1, hamlyn/NAME, synthetic/NAME), folder or video file "
                             "(.mp4, .avi, .mov, .mkv)")
    add_input_arguments(parser)
    add_config_arguments(parser.add_argument_group("stereo input"), StereoInputConfig)
    parser.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    parser.add_argument("--check", action="store_true",
                        help="read and validate every frame (and GT depth/pose) instead of only the first")
    add_progress_argument(parser)
    add_bad_frame_arguments(parser)


def check_sequence(seq, progress: bool = True) -> dict:
    """Read every frame of ``seq`` and of its right view, if any; a bad frame is skipped or stops
    the check as the rule attached to ``seq`` says (``recon.data.badframes``; none: the first bad
    frame raises). Returns counts."""
    from recon.data.badframes import SkippedFrame
    from recon.progress import progress_bar

    valid = read = 0
    stereo = seq.stereo_rig() is not None
    for i in progress_bar(range(len(seq)), enabled=progress, desc=f"checking {seq.name}", unit="frame"):
        try:
            f = seq.frame(i)
        except SkippedFrame:
            continue
        read += 1
        if f.depth is not None:
            valid += int(f.depth_valid.sum())
        if stereo:
            seq._load_right_image(i)  # the right view is read raw, as the stereo scale reads it
    out = {"frames_read": read, "gt_valid_pixels": valid, **({"right_frames_read": read} if stereo else {})}
    if seq.bad_frames is not None and len(seq.bad_frames):  # only when frames were skipped
        out["bad_frames"] = seq.bad_frames.to_dict()
    return out


def run(args) -> int:
    import json

    from pipelines.view_options import StereoInputConfig
    from recon.cliargs import config_from_args
    from recon.data import open_sequence
    from recon.data.badframes import guard_frames

    stereo = config_from_args(StereoInputConfig, args)
    inp = input_options(args)
    seq = open_sequence(args.sequence, inp.data_root, intrinsics=inp.intrinsics, undistort=inp.undistort,
                        **stereo.kwargs())
    guard_frames(seq, bad_frame_config(args))  # a video's undecodable frames already count here
    summary = seq.summary()
    if args.check:
        summary["check"] = check_sequence(seq, progress=show_progress(args))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    rows = []
    for key, value in summary.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items()
                              if v is not None)
        rows.append((key, value))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
