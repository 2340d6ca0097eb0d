"""The one strict loader of the client's configs: a YAML / JSON mapping into its dataclass, checked on the way.

Driven by the dataclasses' own fields and type hints, so a field added to a config is loaded and checked without
more code. A mistake reads ``cameras[0].width: expected an integer, got '224'``, ``adapter: unknown keys
['dynamic_factor'] (known: [...])`` or ``adapter: missing key 'host'``. (The server's configs are pydantic models,
oasis_server/config_models.py: the client installs with numpy, websockets, msgpack and pyyaml only.)
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

_Config = TypeVar("_Config")


def load_strict(cls: type[_Config], data: Any, where: str = "") -> _Config:
    """Build dataclass ``cls`` from ``data``, raising a one-line ValueError at the first thing that does not fit.

    Keys that are not fields are refused by name, required fields that are absent too, and every value is checked
    against its annotation. A field annotated with a dataclass, a list of them, or a dataclass or None (an optional
    block), is built the same way, so a mistake inside names its path (``cameras[0]: unknown keys ['widht']``);
    any other union with a dataclass member is only checked (the config's own code reads such a value). ``where``
    is the key path of ``data`` in its file.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{where or 'config'}: expected a mapping, got {data!r}")
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    known = [field.name for field in fields]
    at = f"{where}: " if where else ""
    unknown = sorted(str(key) for key in data if key not in known)
    if unknown:
        raise ValueError(f"{at}unknown keys {unknown} (known: {sorted(known)})")
    required = dataclasses.MISSING
    missing = [f.name for f in fields if f.default is required and f.default_factory is required and f.name not in data]
    if missing:
        raise ValueError(f"{at}missing key {missing[0]!r}" if len(missing) == 1 else f"{at}missing keys {missing}")
    hints = typing.get_type_hints(cls)
    values = {f.name: _load(data[f.name], hints[f.name], _join(where, f.name)) for f in fields if f.name in data}
    return cls(**values)


def _load(value: Any, hint: Any, key: str) -> Any:
    """``value`` checked against ``hint``; dataclasses (lists of them, optional ones) built by :func:`load_strict`."""
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        return load_strict(hint, value, key)
    args = typing.get_args(hint)
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args
    if optional:
        (member,) = (arg for arg in args if arg is not type(None))
        if dataclasses.is_dataclass(member) and isinstance(member, type):
            return None if value is None else load_strict(member, value, key)
    if typing.get_origin(hint) is list and args and dataclasses.is_dataclass(args[0]):
        if not isinstance(value, list):
            _raise((key, describe(hint), value))
        return [load_strict(args[0], item, f"{key}[{i}]") for i, item in enumerate(value)]
    _raise(_mismatch(value, hint, key))
    return value


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _raise(problem: tuple[str, str, Any] | None) -> None:
    if problem is not None:
        key, expected, got = problem
        raise ValueError(f"{key}: expected {expected}, got {got!r}{yaml_hint(expected, got)}")


def yaml_hint(expected: str, got: Any) -> str:
    """YAML 1.1 (PyYAML) reads ``3e-4`` as a string, which looks like a number to whoever wrote it."""
    match = re.fullmatch(r"([-+]?\d+)(\.\d*)?e([-+]?)(\d+)", got, re.I) if isinstance(got, str) else None
    if "a number" not in expected or match is None:
        return ""
    whole, fraction, sign, exponent = match.groups()
    return f" (YAML reads {got} as text: write {whole}{fraction or '.0'}e{sign or '+'}{exponent})"


def _field_mismatch(cls: type, data: Mapping[str, Any], where: str) -> tuple[str, str, Any] | None:
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if field.name in data:
            problem = _mismatch(data[field.name], hints[field.name], f"{where}.{field.name}" if where else field.name)
            if problem is not None:
                return problem
    return None


def _mismatch(value: Any, hint: Any, key: str) -> tuple[str, str, Any] | None:
    """(key, what was expected, the value) of the first mismatch inside ``value``, or None when it fits."""
    if hint is Any:
        return None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if any(_mismatch(value, arg, key) is None for arg in args):
            return None
        # One wrong element inside a list of the only non-None member is worth naming precisely.
        members = [arg for arg in args if arg is not type(None)]
        if len(members) == 1 and value is not None:
            inner = _mismatch(value, members[0], key)
            if inner is not None and inner[0] != key:
                return inner
        return key, describe(hint), value
    if origin is typing.Literal:
        return None if value in args else (key, describe(hint), value)
    if dataclasses.is_dataclass(hint):
        return _field_mismatch(hint, value, key) if isinstance(value, Mapping) else (key, describe(hint), value)
    if origin is list:
        if not isinstance(value, list):
            return key, describe(hint), value
        for i, item in enumerate(value):
            inner = _mismatch(item, args[0], f"{key}[{i}]") if args else None
            if inner is not None:
                return inner
        return None
    if origin is dict:
        if not isinstance(value, Mapping):
            return key, describe(hint), value
        for name, item in value.items():
            if args:
                inner = _mismatch(name, args[0], f"{key} key") or _mismatch(item, args[1], f"{key}.{name}")
                if inner is not None:
                    return inner
        return None
    if hint is float:
        fits = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif hint is int:
        fits = isinstance(value, int) and not isinstance(value, bool)
    elif hint is type(None):
        fits = value is None
    else:
        fits = isinstance(value, hint)
    return None if fits else (key, describe(hint), value)


def describe(hint: Any) -> str:
    """An annotation in words: ``int | None`` -> ``an integer or null``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(describe(arg) for arg in args)
    if origin is typing.Literal:
        return f"one of {list(args)}"
    if origin is list:
        return f"a list of {_plural(args[0])}" if args else "a list"
    if origin is dict or dataclasses.is_dataclass(hint) or hasattr(hint, "model_fields"):  # the last: the server's
        return "a mapping"  # pydantic configs, named without importing pydantic here
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string", type(None): "null"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def _plural(hint: Any) -> str:
    words = {int: "integers", float: "numbers", bool: "booleans (true or false)", str: "strings"}
    if hint in words:
        return words[hint]
    return f"({describe(hint)})"


def yaml_error_line(error: Exception) -> str:
    """A YAML parse error in one line: ``FILE: not valid YAML: <problem> (line L, column C)``."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None) or " ".join(str(error).split())
    if mark is None:
        return f"not valid YAML: {problem}"
    return f"{mark.name}: not valid YAML: {problem} (line {mark.line + 1}, column {mark.column + 1})"
