"""Typed configuration: TOML/JSON tables checked against frozen dataclasses at load.

Every configuration of AquaShield (the daemon's settings, scenarios, missions, the demo) is a
frozen dataclass; :func:`build` turns a parsed table into one, checking at load what the
field types say (``int``, ``float``, ``bool``, ``str``, ``Path``, an :class:`~enum.Enum`,
``X | None``, ``tuple[X, ...]``, ``tuple[X, Y]``, nested dataclasses) and what
:func:`bounded` adds (a range). An unknown key, a value of the wrong type or out of range
raises :class:`ConfigError` naming the key (dotted, from the file's top), the value and the
fix; a dataclass's own ``__post_init__`` checks (a ``ValueError``) are reported the same
way. Nothing is converted silently: ``"3"`` is not an integer, ``true`` is not a number,
``2.5`` is not an integer.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key, the value and the fix."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def _bad(key: str, value: Any, problem: str) -> ConfigError:
    return ConfigError(key, f"{key} = {_show(value)} {problem}")


def bounded(default: Any = dataclasses.MISSING, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose numeric value (or every number of a tuple) must lie in a range."""
    meta = {"bounds": (ge, gt, le, lt)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def read_table(path: str | Path, what: str = "config") -> dict:
    """The top-level table of a TOML file (``.json``: a JSON object); ConfigError when the file is
    missing or unreadable."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("", f"{what} file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError("", f"{what} file {path} cannot be read ({e})") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as e:
        kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
        raise ConfigError("", f"{path}: not valid {kind} ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: expected a table of keys at the top, got {type(data).__name__}")
    return data


def build(cls: type[T], data: Any, where: str = "") -> T:
    """An instance of the dataclass ``cls`` from the table ``data``; keys missing from it keep
    their defaults. ``where`` prefixes the keys in messages (e.g. the file name)."""
    if not isinstance(data, Mapping):
        raise _bad(where, data, "must be a table of keys")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(_join(where, unknown[0]), f"{where or 'config'}: unknown key(s) {unknown}; known keys are "
                                                    f"{sorted(known)}")
    kwargs = {}
    for name, value in data.items():
        key = _join(where, name)
        kwargs[name] = convert(hints[name], value, key)
        _check_bounds(known[name], kwargs[name], key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        text = str(e)
        head = text.split(" ", 1)[0].split("[", 1)[0].split(".", 1)[0]
        if where and head in known:  # the dataclass named its own field: prefix the path to it
            raise ConfigError(_join(where, head), _join(where, text)) from None
        raise ConfigError(where, f"{where}: {text}" if where else text) from None


def load(cls: type[T], path: str | Path | None, what: str = "config", rename: Mapping[str, str] | None = None,
         defaults: Mapping[str, Any] | None = None, overrides: Mapping[str, Any] | None = None) -> T:
    """:func:`build` of ``cls`` from the file ``path`` (None: no file, the defaults); ``rename``
    maps the file's key names to field names (e.g. TOML's ``[[circle]]`` to ``circles``),
    ``defaults`` fills keys the file leaves out, ``overrides`` (e.g. command-line flags; None
    values keep the file's) replace them."""
    data = read_table(path, what) if path is not None else {}
    for src, dst in (rename or {}).items():
        if src in data:
            data[dst] = data.pop(src)
    for key, value in (defaults or {}).items():
        data.setdefault(key, value)
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build(cls, data, str(path) if path is not None else "")


# --------------------------------------------------------------- conversion
def convert(tp: Any, value: Any, key: str) -> Any:
    """``value`` checked against (and converted to) the type ``tp``; ConfigError naming ``key``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return convert(rest[0], value, key)
        for a in rest:
            try:
                return convert(a, value, key)
            except ConfigError:
                continue
        raise _bad(key, value, f"is none of {', '.join(_name(a) for a in rest)}")
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, key)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        choices = [m.value for m in tp]
        for m in tp:
            if value == m.value and type(value) is type(m.value):
                return m
        raise _bad(key, value, f"is not one of {', '.join(map(repr, choices))}")
    if tp is bool:
        if not isinstance(value, bool):
            raise _bad(key, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _bad(key, value, "must be an integer (e.g. 3, not \"3\" or 3.0)")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise _bad(key, value, "must be a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _bad(key, value, "must be a string")
        return value
    if tp is Path:
        if isinstance(value, Path):
            return value
        if not isinstance(value, str) or not value:
            raise _bad(key, value, "must be a path (a non-empty string)")
        return Path(value)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            if not isinstance(value, list | tuple):
                raise _bad(key, value, f"must be an array of {_name(args[0])}")
            return tuple(convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise _bad(key, value, f"must be an array of {len(args)} entries ({', '.join(_name(a) for a in args)})")
        return tuple(convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    raise ConfigError(key, f"{key} has a type this loader does not know ({tp!r})")  # pragma: no cover


def _check_bounds(f: dataclasses.Field, value: Any, key: str) -> None:
    bounds = f.metadata.get("bounds")
    if bounds is None or value is None:
        return
    ge, gt, le, lt = bounds
    values = value if isinstance(value, tuple) else (value,)
    for v in _numbers(values):
        if ((ge is not None and not v >= ge) or (gt is not None and not v > gt)
                or (le is not None and not v <= le) or (lt is not None and not v < lt)):
            raise _bad(key, value, f"must be {_range_text(ge, gt, le, lt)}")


def _numbers(values):
    for v in values:
        if isinstance(v, tuple):
            yield from _numbers(v)
        elif isinstance(v, int | float) and not isinstance(v, bool):
            yield v


def _range_text(ge, gt, le, lt) -> str:
    low = f">= {ge:g}" if ge is not None else f"> {gt:g}" if gt is not None else None
    high = f"<= {le:g}" if le is not None else f"< {lt:g}" if lt is not None else None
    return " and ".join(p for p in (low, high) if p)


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where and not where.endswith((".toml", ".json")) else \
        (f"{where}: {name}" if where else name)


def _name(tp: Any) -> str:
    if typing.get_origin(tp) is tuple:
        return "[" + ", ".join(_name(a) for a in typing.get_args(tp) if a is not Ellipsis) + "]"
    return getattr(tp, "__name__", str(tp))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
