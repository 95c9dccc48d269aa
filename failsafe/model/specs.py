"""Strict loading of TOML tables into frozen dataclasses.

Every field of a config dataclass declares its allowed values with :func:`spec`.
Loading rejects unknown keys, missing keys, wrong types and out-of-range values,
and the error names the file, the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from failsafe.model.resources import resource_ref

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or out of range.

    Attributes:
        source: the file (or other origin) the value came from.
        field: dotted path of the offending key, e.g. ``motors[2].arm_length_m``.
        value: the offending value (``None`` for a missing key).
        allowed: a human-readable description of what is allowed.
    """

    def __init__(self, source: str, field: str, value: Any, allowed: str, problem: str):
        self.source = source
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{source}: {field} = {value!r} {problem} (allowed: {allowed})")


def spec(
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple | None = None,
    length: int | None = None,
    min_length: int | None = None,
    unit: str = "",
    default: Any = dataclasses.MISSING,
) -> Any:
    """Declare a config field: its range (applied element-wise to tuples), choices and unit."""
    meta = {
        "ge": ge,
        "gt": gt,
        "le": le,
        "lt": lt,
        "choices": choices,
        "length": length,
        "min_length": min_length,
        "unit": unit,
    }
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def allowed_text(meta: dict) -> str:
    parts = []
    if meta.get("choices") is not None:
        parts.append("one of " + ", ".join(repr(c) for c in meta["choices"]))
    for key, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if meta.get(key) is not None:
            parts.append(f"{sym} {meta[key]}")
    if meta.get("length") is not None:
        parts.append(f"exactly {meta['length']} elements")
    if meta.get("min_length") is not None:
        parts.append(f"at least {meta['min_length']} elements")
    text = " and ".join(parts) if parts else "any value of the declared type"
    if meta.get("unit"):
        text += f", in {meta['unit']}"
    return text


def _check_scalar(value: Any, meta: dict, source: str, name: str) -> None:
    allowed = allowed_text(meta)
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(source, name, value, allowed, "is not an allowed choice")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(source, name, value, allowed, "is not finite")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        bad = (
            (meta.get("ge") is not None and value < meta["ge"])
            or (meta.get("gt") is not None and value <= meta["gt"])
            or (meta.get("le") is not None and value > meta["le"])
            or (meta.get("lt") is not None and value >= meta["lt"])
        )
        if bad:
            raise ConfigError(source, name, value, allowed, "is out of range")


def _convert(value: Any, tp: Any, meta: dict, source: str, name: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    allowed = allowed_text(meta)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, meta, source, name)
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(source, name, value, "a table", "is not a table")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(source, name, value, f"a table of {tp.__name__}", "is not a table")
        return from_dict(tp, value, source, prefix=name + ".")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, name, value, allowed, "is not an array")
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(source, name, value, allowed, f"has {len(value)} elements")
        if meta.get("min_length") is not None and len(value) < meta["min_length"]:
            raise ConfigError(source, name, value, allowed, f"has {len(value)} elements")
        elem = args[0]
        elem_meta = {k: v for k, v in meta.items() if k not in ("length", "min_length")}
        return tuple(_convert(v, elem, elem_meta, source, f"{name}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, name, value, allowed, "is not a number")
        value = float(value)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, name, value, allowed, "is not an integer")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, name, value, "true or false", "is not a boolean")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, name, value, allowed, "is not a string")
    else:  # pragma: no cover - a programming error in a config dataclass
        raise TypeError(f"unsupported config field type {tp!r} for {name}")
    _check_scalar(value, meta, source, name)
    return value


def from_dict(cls: type[T], data: dict, source: str = "<config>", prefix: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, strictly."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = unknown[0]
        raise ConfigError(
            source,
            prefix + key,
            data[key],
            "keys " + ", ".join(sorted(k for k in fields if k != "base_dir")),
            "is an unknown key",
        )
    kwargs = {}
    for name, f in fields.items():
        meta = dict(f.metadata)
        if name not in data:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(source, prefix + name, None, allowed_text(meta), "is missing")
        kwargs[name] = _convert(data[name], hints[name], meta, source, prefix + name)
    obj = cls(**kwargs)
    validate = getattr(obj, "_validate", None)
    if validate is not None:
        validate(source, prefix)
    return obj


def read_toml(path: str | Path) -> dict:
    """Read a TOML file (a path, or a shipped file as ``failsafe:PATH``), turning a missing file or a
    syntax error into a ConfigError."""
    path = resource_ref(path) or Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", str(path), "an existing TOML file", "does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "<file>", str(exc), "valid TOML", "is not valid TOML") from None


def load(cls: type[T], path: str | Path) -> T:
    """Load a TOML file into the frozen dataclass ``cls``."""
    return from_dict(cls, read_toml(path), str(path))


def load_with_base_dir(cls: type[T], path: str | Path) -> T:
    """Load ``cls`` from a TOML file whose relative paths are relative to the file.

    ``cls`` has a ``base_dir`` field; it is set to the file's folder and may not be
    written in the file itself.
    """
    path = resource_ref(path) or Path(path)
    data = read_toml(path)
    if "base_dir" in data:
        raise ConfigError(str(path), "base_dir", data["base_dir"], "not set in the file (it is the file's folder)", "is reserved")
    data["base_dir"] = str(path.resolve().parent)
    return from_dict(cls, data, str(path))
