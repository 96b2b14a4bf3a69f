"""Typed, nested configs: dataclasses loaded from YAML presets, overridden with ``key.sub=value``,
and written next to every output so a result can be reproduced from what sits beside it.

Each stage owns its config dataclass next to its code (``SimConfig`` in ``dbff.sources.sim``,
``FusionConfig`` in ``dbff.fusion.pairs``...). Constructors take explicit arguments; configs stop at the
edge of each module (a small factory maps a section to constructor arguments).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from dbff.errors import InputError

T = TypeVar("T")

PRESET_DIR = Path(__file__).resolve().parent / "configs"


def json_safe(x: Any) -> Any:
    """``x`` (nested dicts, lists, numbers, numpy scalars) as strict JSON data: string keys, plain
    numbers, every non-finite float as None."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if hasattr(x, "item") and getattr(x, "ndim", None) == 0:  # numpy / torch scalars
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def to_dict(cfg: Any) -> Any:
    """A dataclass config (recursively) as plain YAML-able data."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` as type ``tp`` (dataclasses, unions, Literal, tuples, lists, scalars), or a one-line
    :class:`InputError` naming ``where``. YAML scalars are read as a user means them: ``32`` for a
    string or Literal field is ``"32"``; ``1e-3`` (a string to YAML 1.1) for a float field is 0.001."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, _mapping(value, where), where)
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(typing.get_args(tp), value, where)
    if origin is typing.Literal:
        return _coerce_literal(typing.get_args(tp), value, where)
    if origin in (tuple, list):
        return _coerce_sequence(origin, typing.get_args(tp), value, where)
    if origin is dict:
        return dict(_mapping(value, where))
    scalar = _SCALARS.get(tp)
    return scalar(value, where) if scalar is not None else value


def _mapping(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(f"config {where}: expected a mapping, got {value!r}")
    return value


def _coerce_union(args: tuple, value: Any, where: str) -> Any:
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return coerce(arg, value, where)
        except InputError as exc:
            errors.append(str(exc))
    raise InputError(errors[0] if errors else f"config {where}: bad value {value!r}")


def _coerce_literal(allowed: tuple, value: Any, where: str) -> Any:
    if value in allowed:
        return value
    text = _scalar_text(value)
    if text is not None and text in allowed:
        return text
    raise InputError(f"config {where}: {value!r} is not one of {list(allowed)}")


def _coerce_sequence(origin: type, args: tuple, value: Any, where: str) -> tuple | list:
    if not isinstance(value, (list, tuple)):
        raise InputError(f"config {where}: expected a list, got {value!r}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise InputError(f"config {where}: expected {len(args)} values, got {len(value)}")
        return tuple(coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    inner = args[0] if args else Any
    seq = [coerce(inner, v, f"{where}[{i}]") for i, v in enumerate(value)]
    return tuple(seq) if origin is tuple else seq


def _to_float(value: Any, where: str) -> float:
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads 1e-3 (no dot) as a string
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"config {where}: expected a number, got {value!r}")
    return float(value)


def _to_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise InputError(f"config {where}: expected an integer, got {value!r}")
    return value


def _to_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"config {where}: expected true or false, got {value!r}")
    return value


def _to_str(value: Any, where: str) -> str:
    text = value if isinstance(value, str) else _scalar_text(value)
    if text is None:
        raise InputError(f"config {where}: expected a string, got {value!r}")
    return text


_SCALARS = {float: _to_float, int: _to_int, bool: _to_bool, str: _to_str, Path: lambda value, where: Path(value)}
"""How a YAML value becomes each scalar field type."""


def _scalar_text(value: Any) -> str | None:
    """A YAML number as the text the user typed (``32`` -> ``"32"``); None for anything else."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return str(value)


def from_dict(cls: type[T], data: dict[str, Any] | None, where: str = "") -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and wrong types are clear errors."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise InputError(
            f"config: unknown key {prefix}{unknown[0]} (known in {cls.__name__}: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            sub = f"{where}.{f.name}" if where else f.name
            kwargs[f.name] = coerce(hints[f.name], data[f.name], sub)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"config {where or cls.__name__}: {exc}") from exc


def apply_overrides(data: dict[str, Any], overrides: list[str] | None) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (values parsed as YAML) to a nested mapping."""
    out = _deepcopy(data)
    for item in overrides or []:
        if "=" not in item:
            raise InputError(f"override {item!r}: expected KEY=VALUE, e.g. grid.res_m=0.04")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise InputError(f"override {item!r}: empty key")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise InputError(f"override {item!r}: {p} is not a section")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            first = str(exc).strip().splitlines()[0]
            raise InputError(f"override {item!r}: the value is not valid YAML ({first}); quote strings, "
                             f"e.g. --set '{key}=\"text\"'") from None
    return out


def _deepcopy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _deepcopy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deepcopy(v) for v in data]
    return data


def preset_names() -> list[str]:
    """Names of the presets shipped with dbff."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def resolve_preset(path_or_preset: str | Path) -> Path:
    """The YAML file a ``--preset`` names. A shipped preset's name (``paper``, ``demo``...) is that
    preset, whatever lies in the working directory; anything else is a path, and must be a file
    (``./demo`` names a local file called ``demo``)."""
    text = str(path_or_preset)
    is_name = isinstance(path_or_preset, str) and "/" not in text and os.sep not in text
    if is_name and text in preset_names():
        return PRESET_DIR / f"{text}.yaml"
    p = Path(path_or_preset)
    if p.is_dir():
        raise InputError(f"--preset {text}: is a folder, not a YAML file; presets: {', '.join(preset_names())} "
                         "(or give a file such as STORE/config.yaml)")
    if p.is_file():
        return p
    if is_name and not p.suffix:
        raise InputError(f"--preset {text}: unknown preset; presets: {', '.join(preset_names())} (or give a YAML file)")
    raise InputError(f"--preset {text}: config file not found")


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping (plain YAML keeps the
    last one silently, so a second ``sim:`` section would replace the first)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        line = key_node.start_mark.line + 1
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice (lines {seen[key]} and {line}); the second would replace the first",
                key_node.start_mark)
        seen[key] = line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def safe_load_unique(text: str) -> Any:
    """``yaml.safe_load`` that refuses duplicate keys (:class:`_UniqueKeyLoader`)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)


def load_yaml(path_or_preset: str | Path | None) -> dict[str, Any]:
    """A preset by name (``paper``, ``demo``, ``small``...) or a YAML file path (see
    :func:`resolve_preset`); None gives {}."""
    if path_or_preset is None:
        return {}
    p = resolve_preset(path_or_preset)
    try:
        data = safe_load_unique(p.read_text()) or {}
    except yaml.constructor.ConstructorError as exc:
        where = f"line {exc.problem_mark.line + 1}: " if exc.problem_mark else ""
        raise InputError(f"{p}: {where}{exc.problem}") from exc
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()[0]
        raise InputError(f"{p}: not valid YAML ({first})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: cannot read it as a YAML file ({exc})") from exc
    if not isinstance(data, dict):
        raise InputError(f"{p}: expected a mapping at the top level")
    return data


def load_config(cls: type[T], preset: str | Path | None = None, overrides: list[str] | None = None,
                section: str | None = None) -> T:
    """Load ``cls`` from a preset/file (optionally one ``section`` of it) plus overrides."""
    data = load_yaml(preset)
    if section is not None:
        data = data.get(section, {}) or {}
    data = apply_overrides(data, overrides)
    return from_dict(cls, data)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_temp(path: Path, suffix: str = "") -> tuple[int, str]:
    """A temporary file beside ``path`` (for write-then-rename), with the permissions a plain
    ``open()`` would give (mkstemp's are owner-only)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{Path(path).name}.", suffix=suffix, dir=Path(path).parent)
    os.fchmod(fd, 0o666 & ~_umask())
    return fd, tmp


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = atomic_temp(path)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_config(cfg: Any, path: Path, extra: dict[str, Any] | None = None) -> Path:
    """Write the effective config (plus e.g. the command line and versions) as YAML."""
    data = to_dict(cfg)
    if extra:
        data = {**extra, **(data if isinstance(data, dict) else {"config": data})}
    atomic_write_text(Path(path), yaml.safe_dump(data, sort_keys=False))
    return Path(path)
