"""The server's configs as strict pydantic models, and the one translation of their mistakes into a line.

Every config (model, training, record) derives from :class:`StrictModel`: unknown keys are refused, values are
not coerced (``"224"`` is not an integer; an integer is a number), and a mistake reads
``featurizer.embed_dim: expected an integer, got '32'`` or ``heads: unknown keys ['heads.mlp_ratoi'] (known: ...)``:
the key's path, what its annotation wants and what the file has. Callers prefix the file.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from oasis_client.config_types import describe, yaml_error_line, yaml_hint

__all__ = ["StrictModel", "error_line", "yaml_error_line"]  # yaml_error_line: the client's, the one wording

_Model = TypeVar("_Model", bound="StrictModel")


class StrictModel(BaseModel):
    """A config: strict, closed (unknown keys refused), frozen. ``load`` and ``replace`` raise one-line ValueErrors;
    the constructor, for code, raises pydantic's ValidationError (a ValueError too, quoting the same checks)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, populate_by_name=True, protected_namespaces=())
    config_name: ClassVar[str] = "config"  # what the top level is called in messages ("model config")

    @classmethod
    def load(cls: type[_Model], data: Any, where: str = "") -> _Model:
        """Build from a YAML / JSON mapping; ``where`` is the key path of ``data`` in its file (``record``)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where or cls.config_name}: expected a mapping, got {data!r}")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ValueError(error_line(exc, cls, data, where)) from None

    def replace(self: _Model, **changes: Any) -> _Model:
        """A copy with ``changes``, checked like a new config (pydantic's ``model_copy`` checks nothing)."""
        return self.load({**dict(self), **changes})

    def to_dict(self) -> dict[str, Any]:
        """The config as its file spells it (nested mappings, the keys' file names)."""
        return self.model_dump(by_alias=True)


def error_line(exc: ValidationError, cls: type[StrictModel], data: Any, where: str = "") -> str:
    """The first mistake of ``exc`` in one line: unknown keys first (all of one mapping), then missing ones."""
    errors = exc.errors(include_url=False)
    for kinds in (("extra_forbidden", "invalid_key"), ("missing",)):
        picked = [e for e in errors if e["type"] in kinds]
        if picked:
            parent = picked[0]["loc"][:-1]
            at = _path(parent, where)
            names = [f"{at}.{e['loc'][-1]}" if at else str(e["loc"][-1]) for e in picked if e["loc"][:-1] == parent]
            at = at or cls.config_name
            if kinds == ("missing",):
                return f"{at}: missing key {names[0]!r}" if len(names) == 1 else f"{at}: missing keys {names}"
            model, _, value = _follow(cls, parent, data)
            model = _unless_none(model, value)
            known = sorted(field.alias or name for name, field in model.model_fields.items())
            return f"{at}: unknown keys {sorted(names)} (known: {known})"
    first = errors[0]
    if first["type"] in ("value_error", "assertion_error"):  # a config's own check: its message says it all
        return str(first["ctx"]["error"])
    hint, loc, value = _follow(cls, first["loc"], data)
    expected = describe(hint)
    return f"{_path(loc, where) or cls.config_name}: expected {expected}, got {value!r}{yaml_hint(expected, value)}"


def _follow(cls: type[StrictModel], loc: tuple[Any, ...], data: Any) -> tuple[Any, tuple[Any, ...], Any]:
    """The annotation and the value at ``loc`` (as far as the annotations lead: a union's member names stop it)."""
    hint: Any = cls
    for depth, step in enumerate(loc):
        hint = _unless_none(hint, data)
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if isinstance(hint, type) and issubclass(hint, BaseModel) and isinstance(data, Mapping):
            fields = {field.alias or name: field for name, field in hint.model_fields.items()}
            if step not in fields or step not in data:
                return hint, loc[:depth], data
            hint, data = fields[step].annotation, data[step]
        elif origin is list and isinstance(step, int) and isinstance(data, list) and step < len(data):
            hint, data = (args[0] if args else Any), data[step]
        elif origin is dict and isinstance(data, Mapping) and step in data:
            hint, data = (args[1] if args else Any), data[step]
        else:
            return hint, loc[:depth], data
    return hint, loc, data


def _unless_none(hint: Any, value: Any) -> Any:
    """``X | None`` -> ``X`` for a value that is not None (its mistake is inside X)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and value is not None:
        members = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(members) == 1:
            return members[0]
    return hint


def _path(loc: tuple[Any, ...], where: str = "") -> str:
    """``('cameras', 0, 'width')`` -> ``cameras[0].width`` (after ``where``, when given)."""
    path = where
    for step in loc:
        path = f"{path}[{step}]" if isinstance(step, int) else f"{path}.{step}" if path else str(step)
    return path
