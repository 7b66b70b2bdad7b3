"""The ``recon`` command line: a thin layer over library functions.

Every subcommand lives in ``recon/commands/<name>.py`` and defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int | None``. Command modules import only the
standard library at top level, so ``recon --help`` is instant; heavy imports (torch, Open3D,
rerun) happen inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

# name -> module; order is the order shown by ``recon --help``.
COMMANDS: dict[str, str] = {
    "run": "recon.commands.run",
    "train": "recon.commands.train",
    "predict": "recon.commands.predict",
    "eval-depth": "recon.commands.eval_depth",
    "eval-pose": "recon.commands.eval_pose",
    "eval-pointcloud": "recon.commands.eval_pointcloud",
    "export-gt": "recon.commands.export_gt",
    "synth": "recon.commands.synth",
    "info": "recon.commands.info",
}


def _version() -> str:
    from recon import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recon",
        description="Endoscopic depth, ego-motion and 3D reconstruction with appearance flow "
        "(AF-SfMLearner). Run `recon COMMAND --help` for the options of a command.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    parser.add_argument("--version", action="version", version=f"recon {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=getattr(module, "FORMATTER", argparse.ArgumentDefaultsHelpFormatter),
        )
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show full tracebacks on errors")
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv:
        argv = ["run"]  # the main job on its embedded default
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from recon.errors import ReconError

    try:
        code = args._module.run(args)
        return int(code or 0)
    except ReconError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"recon {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"recon {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
