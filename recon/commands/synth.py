"""`recon synth`: write a synthetic endoscopy sequence with exact ground truth."""

HELP = "generate a synthetic endoscopy sequence with exact GT depth, poses and mesh"
DESCRIPTION = (
    "Render a synthetic endoscopy sequence (Open3D ray casting) with exact ground truth and write it "
    "in the SCARED layout: RGB frames, per-pixel XYZ (mm) TIFFs, per-frame camera-pose JSON, "
    "endoscope_calibration.yaml, gt_mesh.ply (mm, first camera's frame) and sequence.json. "
    "Intrinsics: fx = 0.82 W, fy = 1.02 H, principal point at the centre. Deterministic per --seed. "
    "--format video writes only clip.mp4 and K.txt instead: an input like a user's own video, without GT "
    "(--gt-dir keeps the same frames' SCARED tree elsewhere for evaluation)."
)

# the valid names (validated, with a one-line error, by recon.synth.SynthConfig.validate)
SCENES = ("abdomen", "colon")
LIGHTINGS = ("constant", "endoscope", "severe", "wet")
LAYOUTS = ("scared", "scared-download")
FORMATS = ("tree", "video")


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (see --overwrite; it applies to --gt-dir too)")
    parser.add_argument("--scene", default="abdomen", metavar="{" + ",".join(SCENES) + "}",
                        help="abdomen: tissue surface with folds seen from 40-110 mm; "
                             "colon: tube with haustral folds traversed from inside")
    parser.add_argument("--lighting", default="endoscope", metavar="{" + ",".join(LIGHTINGS) + "}",
                        help="constant: albedo only, brightness constancy holds exactly; endoscope: light at the "
                             "camera with inverse-square falloff, Lambert + specular, vignetting; severe: plus "
                             "auto-exposure changes, stronger speculars and interreflection-like ambient light; wet: as "
                             "severe with a water film's sharp, saturating glints that flow over the tissue")
    parser.add_argument("--frames", type=int, default=60, help="number of frames")
    parser.add_argument("--size", default="320x256", metavar="WxH", help="image size in pixels (even, 32-4096)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scene, texture, trajectory and noise")
    parser.add_argument("--layout", default="scared", metavar="{" + ",".join(LAYOUTS) + "}",
                        help="scared: extracted PNG/TIFF/JSON tree (image_02/data/...); scared-download: "
                             "data/rgb.mp4 (left over right view) with frame_data.tar.gz and scene_points.tar.gz")
    parser.add_argument("--format", default="tree", metavar="{" + ",".join(FORMATS) + "}", dest="output_format",
                        help="tree: the SCARED tree of --layout with all GT; video: only --out/clip.mp4 (left view, "
                             "mp4v, 25 fps) and --out/K.txt (3x3 intrinsics at the video's size), no GT")
    parser.add_argument("--gt-dir", default=None, metavar="DIR",
                        help="with --format video: also write the same frames' SCARED tree (--layout, all GT) "
                             "into DIR, outside --out, for evaluating against the hidden GT")
    parser.add_argument("--fov", default="none", choices=["none", "circle"],
                        help="none: the whole image sees the scene; circle: a scope's field of view, a disc with a "
                             "soft edge, extra vignetting and a dark border, its GT mask written as fov_mask.png "
                             "beside the tree / clip (255 = inside)")
    parser.add_argument("--intermediates", action="store_true",
                        help="also write the GT optical flow, visibility mask and brightness change of every "
                             "adjacent frame pair, both directions, into the tree's intermediates/ folder "
                             "(pair_TTTTTT_SSSSSS.npz; data/README.md; read with recon.synth.intermediates)")
    from recon.cliargs import add_config_arguments
    from recon.lock import OutputOptions

    add_config_arguments(parser, OutputOptions)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    from recon.cliargs import config_from_args
    from recon.lock import OutputOptions
    from recon.synth import SynthConfig, generate, parse_synth_size
    from recon.synth.writer import VIDEO_FPS

    width, height = parse_synth_size(args.size)
    cfg = SynthConfig(scene=args.scene, lighting=args.lighting, frames=args.frames, width=width, height=height,
                      seed=args.seed, layout=args.layout, fov=getattr(args, "fov", "none")).validate()
    start = time.perf_counter()
    overwrite = config_from_args(OutputOptions, args).overwrite

    def say(notice: str) -> None:  # what --overwrite replaced
        print(f"NOTICE: {notice}", file=sys.stderr)

    out = generate(cfg, args.out, progress=not args.no_progress, overwrite=overwrite, output_format=args.output_format,
                   gt_dir=args.gt_dir, intermediates=getattr(args, "intermediates", False), say=say)
    what = f"{cfg.frames} frames {width}x{height}, scene {cfg.scene}, lighting {cfg.lighting}, seed {cfg.seed}"
    took = f"{time.perf_counter() - start:.1f} s"
    if args.output_format == "video":
        print(f"wrote {out / 'clip.mp4'} and {out / 'K.txt'} (no GT) in {took}: {what}, {VIDEO_FPS:g} fps")
        if args.gt_dir is None:
            return 0
        tree = Path(args.gt_dir)
        print(f"  GT of the same frames: {tree} ({cfg.layout} layout)")
    else:
        tree = out
        print(f"wrote {out} ({cfg.layout} layout) in {took}: {what}")
    meta = json.loads((tree / "sequence.json").read_text())
    d, tr, rot = meta["depth_mm"], meta["translation_mm_per_frame"], meta["rotation_deg_per_frame"]
    print(f"  depth {d['min']:.1f}-{d['max']:.1f} mm (median {d['median_of_frame_medians']:.1f}), "
          f"valid pixels >= {100 * meta['valid_fraction_min']:.1f}%; motion per frame "
          f"{tr['median']:.2f} mm (max {tr['max']:.2f}), {rot['median']:.2f} deg (max {rot['max']:.2f})")
    if "intermediates" in meta:
        print(f"  GT intermediates: {meta['intermediates']['pairs']} pair files in {tree / 'intermediates'}")
    return 0
