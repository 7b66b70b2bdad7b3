"""Typed configuration: nested dataclasses, loaded from YAML, overridable from the command line.

    cfg = load_config(TrainConfig, "configs/stage2.yaml", ["optim.lr=2e-4", "data.batch_size=4"])
    save_config(cfg, run_dir / "config.yaml")

Unknown keys and values of the wrong type raise ``ReconError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

from recon.errors import ReconError
from recon.io import write_text_atomic

T = TypeVar("T")


def to_dict(cfg: Any) -> Any:
    """Dataclass (nested) -> plain dict of YAML-serialisable values."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ReconError(f"config key '{key}' must be a mapping, got {value!r}")
        return from_dict(tp, value, prefix=key + ".")
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ReconError as e:
                errors.append(str(e))
        raise ReconError(errors[0] if errors else f"config key '{key}': bad value {value!r}")
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ReconError(f"config key '{key}' must be one of {', '.join(map(str, choices))}; got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ReconError(f"config key '{key}' must be a list, got {value!r}")
        args = get_args(tp)
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:  # free-form mapping, checked by whoever consumes it
        if not isinstance(value, dict):
            raise ReconError(f"config key '{key}' must be a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ReconError(f"config key '{key}' must be true or false, got {value!r}")
    if tp is float:
        number = None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            number = float(value)
        elif isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                number = float(value)
            except ValueError:
                pass
        if number is None:
            raise ReconError(f"config key '{key}' must be a number, got {value!r}")
        if not math.isfinite(number):  # no setting means anything with NaN; inf is spelt None
            raise ReconError(f"config key '{key}' must be a finite number, got {value!r}")
        return number
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ReconError(f"config key '{key}' must be an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ReconError(f"config key '{key}' must be a string, got {value!r}")
    if tp is Path:
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict, prefix: str = "") -> T:
    """Build dataclass ``cls`` from a (partial) dict; missing keys keep their defaults."""
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        key = prefix + sorted(unknown)[0]
        raise ReconError(f"unknown config key '{key}'; valid keys here: {', '.join(sorted(names))}")
    base = cls()
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            cur = getattr(base, f.name)
            val = data[f.name]
            if dataclasses.is_dataclass(cur) and isinstance(val, dict):
                merged = to_dict(cur)
                merged.update(val)
                val = merged
            kwargs[f.name] = _coerce(val, hints[f.name], prefix + f.name)
    return dataclasses.replace(base, **kwargs)


def _parse_scalar(text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` strings (values parsed as YAML) to a nested dict, in place."""
    for item in overrides:
        if "=" not in item:
            raise ReconError(f"override '{item}' must look like key.subkey=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ReconError(f"override '{item}': '{p}' is not a section")
        node[parts[-1]] = _parse_scalar(text)
    return data


def load_yaml(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """The mapping of a YAML config file, merged over the file its ``base:`` names (if any).

    A ``base:`` chain that comes back to a file already in it is an error naming the loop."""
    import yaml

    path = Path(path)
    if not path.is_file():
        where = f" (named by 'base:' in {_chain[-1]})" if _chain else ""
        raise ReconError(f"{path}: config file not found{where}")
    key = path.resolve()
    if key in _chain:
        loop = " -> ".join(p.name for p in (*_chain[_chain.index(key):], key))
        raise ReconError(f"{path}: 'base:' chain loops ({loop}); make the last 'base:' name a file outside the loop")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ReconError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ReconError(f"{path}: a config must be a YAML mapping at the top level")
    base = data.pop("base", None)  # configs may extend another file: `base: stage2.yaml`
    if base:
        if not isinstance(base, str):
            raise ReconError(f"{path}: 'base:' must be a file name, got {base!r}")
        parent = load_yaml(path.parent / base, (*_chain, key))
        data = _deep_merge(parent, data)
    return data


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """Defaults of ``cls``, updated by the YAML file at ``path``, then by ``overrides``."""
    data = load_yaml(path) if path else {}
    apply_overrides(data, list(overrides or []))
    return from_dict(cls, data)


def dump_yaml(cfg: Any) -> str:
    import yaml

    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def save_config(cfg: Any, path: str | Path, header: str | None = None) -> Path:
    """``cfg`` as YAML at ``path`` (atomically), after ``header`` as a comment line if given."""
    return write_text_atomic(path, (f"# {header}\n" if header else "") + dump_yaml(cfg))


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"320x256"`` -> ``(320, 256)`` (width, height as integers). ReconError otherwise.

    The one parser of WIDTHxHEIGHT strings; callers add their own range checks.
    """
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m:
        raise ReconError(f"{option} {text!r}: expected WIDTHxHEIGHT, e.g. {option} 320x256")
    return int(m.group(1)), int(m.group(2))
