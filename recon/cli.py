"""The ``recon`` command line: a thin layer over library functions.

Every subcommand lives in ``recon/commands/<name>.py`` and defines ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int | None``. Command modules import only the
standard library at top level, so ``recon --help`` is instant; heavy imports (torch, Open3D,
rerun) happen inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

# name -> module; order is the order shown by ``recon --help``.
COMMANDS: dict[str, str] = {
    "run": "recon.commands.run",
    "train": "recon.commands.train",
    "adapt": "recon.commands.adapt",
    "predict": "recon.commands.predict",
    "eval-depth": "recon.commands.eval_depth",
    "eval-pose": "recon.commands.eval_pose",
    "eval-pointcloud": "recon.commands.eval_pointcloud",
    "export-gt": "recon.commands.export_gt",
    "synth": "recon.commands.synth",
    "info": "recon.commands.info",
}


def _version() -> str:
    """``0.1.0 (commit abc1234)``, ``... modified`` for a dirty checkout; the bare version when
    recon is not a git checkout (an installed wheel)."""
    from recon.provenance import git_commit
    from recon.version import __version__

    commit = git_commit()
    if not commit:
        return __version__
    return f"{__version__} (commit {commit.split('+')[0][:12]}{', modified' if commit.endswith('+dirty') else ''})"


class _VersionAction(argparse.Action):
    """``--version``: the commit is looked up when asked, not on every start."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"recon {_version()}")
        parser.exit(0)


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds ``(default: X)`` only where it says something: not to a help that already states its
    default, a required option, a flag (store_true/false) or an option whose default is None."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text.lower() or action.required or action.default in (None, argparse.SUPPRESS)
                or isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction,
                                       argparse.BooleanOptionalAction))):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``recon CMD: error: MESSAGE (see recon CMD --help)``
    instead of a multi-line usage block (the usage is one ``--help`` away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _requested_command(argv: Sequence[str]) -> str | None:
    """The command ``argv`` invokes (its first word that names one), None for none."""
    return next((a for a in argv if a in COMMANDS), None)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with ``only``, every command is listed but only that one gets its
    options (its module's ``add_arguments``), so ``recon CMD ...`` and ``recon --help`` do not
    import what the other commands' option defaults need (``eval-depth``'s pull in torch)."""
    parser = _Parser(
        prog="recon",
        description="Endoscopic depth, ego-motion and 3D reconstruction with appearance flow "
        "(AF-SfMLearner). Run `recon COMMAND --help` for the options of a command.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    parser.add_argument("--version", action=_VersionAction, help="print recon's version and git commit, then exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=getattr(module, "FORMATTER", _DefaultsFormatter),
        )
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show full tracebacks on errors")
        if only is None or name == only:
            module.add_arguments(p)
        p.set_defaults(_module=module, _parser=p)
    return parser


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """Parse ``argv``; a command whose module names ``EXTRA_POSITIONALS`` (a list dest, e.g.
    train's KEY=VALUE overrides) also takes those positionals after later options
    (``recon train --config C a=1 --out R b=2``)."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        module = getattr(args, "_module", None)
        dest = getattr(module, "EXTRA_POSITIONALS", None)
        target = getattr(args, "_parser", parser)
        if dest is None or any(e.startswith("-") for e in extra):
            target.error(f"unrecognized arguments: {' '.join(extra)}")
        setattr(args, dest, list(getattr(args, dest) or []) + extra)
    return args


def _quiet_native_decoders() -> None:
    """OpenCV's own log lines (libtiff errors, FFmpeg's "moov atom not found" for a video cut short
    by a full disk, ...) would print before recon's one-line error; recon reports every
    unreadable or incomplete file itself. A user's OPENCV_LOG_LEVEL / OPENCV_FFMPEG_LOGLEVEL wins."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET; read when FFmpeg is first used
    cv2 = sys.modules.get("cv2")  # already imported (Python callers of main): its level is set by now
    if cv2 is not None and os.environ["OPENCV_LOG_LEVEL"] == "OFF":
        try:
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        except AttributeError:
            pass


def _from_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by a Ctrl-C (an extension module's import turns a
    KeyboardInterrupt into ``ImportError: initialization failed``)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _silence_stdout() -> None:
    """After a BrokenPipeError (``recon ... | head``): point stdout at /dev/null so the
    interpreter's final flush does not raise again (the recipe of Python's signal docs)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = "recon"
    debug = "--debug" in argv
    try:
        _quiet_native_decoders()
        parser = build_parser(only=_requested_command(argv) or "")
        if not argv:  # bare `recon`: say what there is (`make demo` runs `recon run`)
            parser.print_help()
            return 0
        args = _parse(parser, argv)
        if args.command is None:
            parser.print_help()
            return 0
        command = f"recon {args.command}"
        debug = getattr(args, "debug", False)
        return _run_command(args, command, debug)
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a shell reports for a reader that went away
    except Exception as exc:
        if debug or not _from_interrupt(exc):
            raise
        print(f"{command}: interrupted", file=sys.stderr)  # e.g. ImportError of an extension cut by Ctrl-C
        return 130


def _run_command(args: argparse.Namespace, command: str, debug: bool) -> int:
    from recon.errors import ReconError

    try:
        code = args._module.run(args)
        return int(code or 0)
    except ReconError as exc:
        if debug:
            raise
        print(f"{command}: error: {exc}", file=sys.stderr)
        for notice in getattr(exc, "notices", ()):  # what the command noticed before it failed, after the error
            print(notice, file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        # A file the system refused (disk full, permissions changed mid-run, ...): still the
        # user's to fix, so one line; errors without a file name are bugs and keep their traceback.
        if debug or exc.filename is None or isinstance(exc, BrokenPipeError):
            raise
        print(f"{command}: error: {exc.filename}: {exc.strerror or exc}; check the path, its "
              "permissions and free space", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
