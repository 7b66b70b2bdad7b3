"""`recon train`: train the networks with a stage/ablation preset from configs/."""

HELP = "train DepthNet/PoseNet/AFNet/OFNet with a config preset (stages, ablations, resume, torchrun)"

DESCRIPTION = (
    "Train with a YAML preset: configs/af_stagewise.yaml is the paper's default recipe (stage 1 OFNet, "
    "stage 2 DepthNet + PoseNet + AFNet with OFNet frozen); the other files in configs/ are the schedules "
    "of Table 7 and the ablations of Tables 5 and 6. Change any field with KEY=VALUE overrides "
    "(data.train=[synthetic/train1] data.batch_size=4; list entries by index: stages.0.epochs=1). "
    "The run folder gets config.yaml (the resolved config), latest.ckpt (atomic, with optimiser, scheduler, "
    "RNG and data-order state; continue with --resume RUN_DIR), per-epoch checkpoints, final.ckpt, "
    "metrics.jsonl and samples/. Multi-GPU / multi-node: torchrun --nproc_per_node N -m recon train ..."
)

EXTRA_POSITIONALS = "overrides"  # KEY=VALUE overrides may also follow later options (recon/cli.py)


def add_arguments(parser) -> None:
    parser.add_argument("--config", metavar="CONFIG.yaml", default=None,
                        help="training preset (YAML; may extend another with 'base:')")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides, values parsed as YAML (data.train=[synthetic/train1])")
    from recon.cliargs import add_config_arguments
    from recon.lock import OutputOptions

    parser.add_argument("--out", metavar="RUN_DIR", default=None,
                        help="run folder (default runs/<name>-<date>; see --overwrite)")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue the run in RUN_DIR from its latest.ckpt with its saved config")
    parser.add_argument("--data-root", default=None,
                        help="root of the sequence specs (default $RECON_DATA or ./data); same as data.data_root=")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser, OutputOptions)


def run(args) -> int:
    import json
    import sys

    from pipelines.train import prepare_run, train
    from recon.cliargs import config_from_args
    from recon.lock import OutputOptions

    overrides = list(args.overrides)
    if args.data_root is not None:
        overrides.append(f"data.data_root={args.data_root}")
    overwrite = config_from_args(OutputOptions, args).overwrite
    cfg, run_dir, resuming = prepare_run(args.config, overrides, args.out, args.resume, overwrite=overwrite)
    result = train(cfg, run_dir, resume=resuming, progress=False if args.no_progress else None, overwrite=overwrite)
    print(json.dumps(result.to_dict(), indent=2))
    for notice in result.notices:  # after the result, as after an error (recon.cli)
        print(notice, file=sys.stderr)
    return 0
