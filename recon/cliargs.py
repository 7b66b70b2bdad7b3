"""Command-line flags generated from config dataclasses, so each option is declared once.

A config field declares its flag with ``option(default, help, ...)``:

    @dataclass
    class FusionConfig:
        voxel_size: float | None = option(None, "TSDF voxel edge", default_text="median depth / 80")

``add_config_arguments(parser, RunConfig)`` adds one flag per leaf field (nested dataclasses are
walked; their flags are not prefixed unless ``option(flag=...)`` says otherwise), with the help
text from ``help``, choices from ``Literal`` types and ``--x/--no-x`` pairs for booleans.
Parsed values are *only* those the user typed (argparse's SUPPRESS default), so
``config_from_args(RunConfig, args, base)`` overlays them on a base config (defaults or a YAML
file) without the CLI re-stating any default.

This module imports only the standard library (``recon --help`` stays instant).
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, Callable, Literal, get_args, get_origin, get_type_hints

_SEP = "."  # dest = dotted path of the field in the config


def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,
           metavar: str | None = None, parse: Callable[[str], Any] | None = None,
           default_text: str | None = None, cli: bool = True, default_factory: Any = dataclasses.MISSING,
           aliases: tuple[str, ...] = ()):
    """A dataclass field with its CLI flag's description.

    help: one line; flag: the flag name without dashes (default: the field name with ``-``);
    parse: str -> value for types argparse cannot convert (e.g. ``WxH``); default_text: what
    the help shows as the default (e.g. how a ``None`` default is derived); cli: False for
    fields that are not flags (set from YAML or Python only); aliases: other spellings of the
    flag, with their dashes (``("--sequence", "-s")``). No default: a required flag.
    """
    meta = {"help": help, "flag": flag, "metavar": metavar, "parse": parse, "default_text": default_text,
            "cli": cli, "aliases": tuple(aliases)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _default_text(f: dataclasses.Field, value: Any) -> str | None:
    text = f.metadata.get("default_text")
    if text is not None:
        return text
    if value is None:
        return None
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (tuple, list)):
        return "x".join(map(str, value))
    return str(value)


def _field_default(f: dataclasses.Field) -> Any:
    """A field's default value (``dataclasses.MISSING`` for a required field)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def _leaf_fields(cls: type, prefix: str = "") -> typing.Iterator[tuple[str, dataclasses.Field, Any, Any]]:
    """(dotted path, field, type, default value) of every CLI leaf field of ``cls``; a required
    field (no default) has the value ``dataclasses.MISSING`` and becomes a required flag."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        value = _field_default(f)
        if dataclasses.is_dataclass(value):
            yield from _leaf_fields(type(value), prefix + f.name + _SEP)
        elif f.metadata.get("cli", True) and "help" in f.metadata:
            yield prefix + f.name, f, hints[f.name], value


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, group_titles: dict[str, str] | None = None) -> None:
    """Add one flag per leaf field of the config dataclass ``cls`` (see the module docstring).

    group_titles: nested-config field name -> title of an argparse group for its flags.
    """
    groups: dict[str, Any] = {}
    seen: set[str] = set()
    for path, f, tp, value in _leaf_fields(cls):
        head = path.split(_SEP)[0] if _SEP in path else ""
        if head and group_titles and head in group_titles:
            target = groups.setdefault(head, parser.add_argument_group(group_titles[head]))
        else:
            target = parser
        flag = "--" + (f.metadata.get("flag") or f.name).replace("_", "-")
        if flag in seen:
            raise ValueError(f"two config fields declare the flag {flag}")
        seen.add(flag)
        help_text = f.metadata["help"]
        required = value is dataclasses.MISSING
        shown = None if required else _default_text(f, value)
        if shown is not None:
            help_text += f" (default: {shown})"
        help_text = help_text.replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": path, "default": argparse.SUPPRESS, "help": help_text}
        if required:
            kwargs["required"] = True
        inner, _ = _strip_optional(tp)
        if inner is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            if get_origin(inner) is Literal:
                kwargs["choices"] = list(get_args(inner))
            elif f.metadata.get("parse") is not None:
                kwargs["type"] = _argparse_type(f.metadata["parse"])
            elif inner in (int, float, str):
                kwargs["type"] = inner
            if "choices" not in kwargs:
                kwargs["metavar"] = f.metadata.get("metavar") or f.name.upper()
        target.add_argument(flag, *f.metadata.get("aliases", ()), **kwargs)


def _argparse_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return parse(text)
        except Exception as exc:  # the project's ReconError, ValueError: argparse's one-line error
            raise argparse.ArgumentTypeError(str(exc)) from None

    return convert


def given_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """{dotted path: value} of the config flags the user typed."""
    paths = {p for p, *_ in _leaf_fields(cls)}
    return {k: v for k, v in vars(args).items() if k in paths}


def overlay(cfg: Any, values: dict[str, Any]) -> Any:
    """A copy of the (nested) dataclass ``cfg`` with ``values`` ({dotted path: value}) set."""
    nested: dict[str, dict[str, Any]] = {}
    direct: dict[str, Any] = {}
    for path, v in values.items():
        head, _, rest = path.partition(_SEP)
        if rest:
            nested.setdefault(head, {})[rest] = v
        else:
            direct[head] = v
    for head, sub in nested.items():
        direct[head] = overlay(getattr(cfg, head), sub)
    return dataclasses.replace(cfg, **direct)


def config_from_args(cls: type, args: argparse.Namespace, base: Any | None = None) -> Any:
    """``base`` (default: ``cls()``, with its required fields from the flags) with the flags the
    user typed applied."""
    values = given_values(args, cls)
    if base is None:
        required = {f.name: values.pop(f.name) for f in dataclasses.fields(cls)
                    if _field_default(f) is dataclasses.MISSING and f.name in values}
        base = cls(**required)
    return overlay(base, values)
