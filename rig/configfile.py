"""The rig-file loader: YAML → any typed config dataclass, with one-line errors naming the key.

Generic over dataclasses: every field's type annotation says what the YAML may hold, and a
field's ``metadata`` may add a range check (:func:`setting`, e.g. ``fps: float =
setting(30.0, POSITIVE)``), so an error names the full key path (``cameras.center.fps: expected
a positive number, got 'thirty'``). Each component owns its config dataclass; a file that
composes several (the rig file) just nests them, and this loader builds each from its own type
hints — a field added to a component's config is a rig-file key at once.

Values are merged onto the field's default *instance* (so a composing config may give a
section other defaults than its class, e.g. fine-tuning's ``freeze_bn: true``). A
``ConfigError`` raised by a dataclass's own ``__post_init__`` is prefixed with the section's
key path unless it already names it.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

from rig.errors import ConfigError

#: (predicate, what was expected) — a range check for :func:`setting`.
Check = tuple[Callable[[Any], bool], str]
POSITIVE: Check = (lambda v: v > 0, "a positive number")
NON_NEGATIVE: Check = (lambda v: v >= 0, "a number ≥ 0")


def setting(default: Any = dataclasses.MISSING, check: Check | None = None, *,
            factory: Callable[[], Any] | Any = dataclasses.MISSING, derived: str | None = None,
            fixed: dict[str, str] | None = None) -> Any:
    """A dataclass field with loader metadata.

    check: (predicate, expectation) run on the converted value.
    derived: the field is not a file key; the text says where its value comes from.
    fixed: for a nested config field, its sub-keys that the composing file sets elsewhere
        (sub-key → where), refused in this section.
    """
    meta = {"check": check, "derived": derived, "fixed": fixed or {}}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _describe(value: Any) -> str:
    return repr(value) if not isinstance(value, (dict, list)) else type(value).__name__


def _hint(word: str, choices) -> str:
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _expected(tp: Any) -> str:
    simple = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if tp in simple:
        return simple[tp]
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (list, tuple):
        return f"a list of {_expected(get_args(tp)[0]).removeprefix('a ').removeprefix('an ')}s"
    if origin is dict or dataclasses.is_dataclass(tp):
        return "a mapping"
    return str(tp)


def _convert(tp: Any, value: Any, path: str, base: Any = None) -> Any:
    """Convert a YAML value to the annotated type, or raise ConfigError naming ``path``."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path, base)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}"
                              f"{_hint(value, get_args(tp))}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {_describe(value)}")
        return value
    if tp in (int, float):
        ok = isinstance(value, int) if tp is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok:
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}")
        return tp(value)
    if tp is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # e.g. a camera index ``source: 0``
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {_describe(value)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected {_expected(tp)}, got {_describe(value)}")
        item_tp = get_args(tp)[0]
        items = [_convert(item_tp, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {_describe(value)}")
        _, val_tp = get_args(tp)
        return {str(k): _convert(val_tp, v, f"{path}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path, base=base if isinstance(base, tp) else None)
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # programming error


def _base_type(tp: Any) -> Any:
    """``int`` for ``int`` and ``int | None``; the type itself otherwise."""
    if get_origin(tp) in (Union, types.UnionType):
        inner = [a for a in get_args(tp) if a is not type(None)]
        return inner[0] if len(inner) == 1 else tp
    return tp


def file_keys(cls: type) -> dict[str, dataclasses.Field]:
    """The fields of ``cls`` that a file may set (all but ``derived`` ones)."""
    return {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("derived")}


def build(cls: type, data: Any, path: str = "", *, base: Any = None) -> Any:
    """Build ``cls`` from parsed YAML ``data`` (a mapping or None), merged onto ``base`` (default:
    ``cls()``); ``path`` is the key path of this section, for messages."""
    prefix = f"{path}." if path else ""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'file'}: expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    keys = file_keys(cls)
    for key in data:
        if key not in keys:
            hint = _hint(key, keys) or f"; known keys: {', '.join(keys)}"
            derived = {f.name: f.metadata["derived"] for f in dataclasses.fields(cls)
                       if f.metadata.get("derived")}
            if key in derived:
                hint = f" here: {derived[key]}"
            raise ConfigError(f"{prefix}{key}: unknown key{hint}")
    base = cls() if base is None else base
    kwargs = {}
    for name, f in keys.items():
        sub = data.get(name)
        fixed = f.metadata.get("fixed") or {}
        for key in (sub if isinstance(sub, dict) else {}):
            if key in fixed:
                raise ConfigError(f"{prefix}{name}.{key}: unknown key here: set {fixed[key]}")
        if name not in data:
            continue
        check = f.metadata.get("check")
        if check is not None and _base_type(hints[name]) is int:
            check = (check[0], check[1].replace("number", "integer"))  # "a positive integer"
        try:
            value = _convert(hints[name], sub, f"{prefix}{name}", getattr(base, name))
        except ConfigError:
            if check is None or isinstance(sub, (dict, list, tuple)):
                raise  # a section or a list: the inner message names the bad key or entry
            # A wrong type where a range is also known: say the whole expectation at once.
            raise ConfigError(f"{prefix}{name}: expected {check[1]}, got {_describe(sub)}") from None
        if check is not None and value is not None and not check[0](value):
            raise ConfigError(f"{prefix}{name}: expected {check[1]}, got {_describe(sub)}")
        kwargs[name] = value
    try:
        return dataclasses.replace(base, **kwargs)
    except ConfigError as e:  # the dataclass's own cross-field checks
        if not path or str(e).startswith(prefix):
            raise
        raise ConfigError(f"{path}: {e}") from None


def read_yaml(path: str | Path, what: str = "rig file") -> Any:
    """Parse a YAML file, or raise ConfigError naming the file (and the line of a syntax error)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{what} {str(p)!r} not found")
    if not p.is_file():
        raise ConfigError(f"{what} {str(p)!r} is not a file")
    try:
        return yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{what} {str(p)!r}:{where}: malformed YAML ({problem})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {str(p)!r}: not UTF-8 text") from None
