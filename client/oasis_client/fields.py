"""Messages as frozen dataclasses, encoded to and decoded from msgpack maps field by field.

A message derives :class:`Message` (they are in :mod:`oasis_client.wire`): its fields, in order, are its map's
keys, and each field's :class:`Kind` (from its annotation, or given with :func:`wire_field`) checks, decodes and
encodes its value. :func:`encode_fields` and :func:`decode_fields` are the one encoder and the one decoder of every
message; the msgpack and numpy layer under them is :mod:`oasis_client.codec`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from oasis_client.codec import ErrorCode, ProtocolError, brief

MAX_TEXT_CHARS = 4096  # a text field's length unless its field says otherwise


class Decoding:
    """One message's decode so far: its type (named in errors), its ``seq`` once read, array dimensions seen."""

    __slots__ = ("tag", "seq", "dims")

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.seq: int | None = None
        self.dims: dict[str, int] = {}  # a named array dimension -> the length its first array gave it


class Kind:
    """How one field's value is checked and decoded from a frame's map, and encoded into it.

    ``decode`` gets the received value, the field's name for error messages and the message's :class:`Decoding`;
    it returns the value the message holds or raises ``ProtocolError(code, ...)``. ``encode`` gives what goes
    into the map (msgpack values, numpy arrays); the base class sends the value as it is.
    """

    what = "value"  # how a missing field's expected value is described
    code = ErrorCode.BAD_MESSAGE

    def decode(self, value: Any, name: str, at: Decoding) -> Any:
        raise NotImplementedError

    def encode(self, value: Any) -> Any:
        return value


class Int(Kind):
    what = "int"

    def decode(self, value: Any, name: str, at: Decoding) -> int:
        if type(value) is int:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ProtocolError(self.code, f"'{name}' must be an int, got {type(value).__name__}", at.seq)
        return int(value)

    encode = staticmethod(int)  # the builtin itself: an encode is a call per field


class Float(Kind):
    """A finite number (ints accepted), held as a Python float."""

    what = "float"

    def decode(self, value: Any, name: str, at: Decoding) -> float:
        if type(value) is not float:
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ProtocolError(self.code, f"'{name}' must be a number, got {type(value).__name__}", at.seq)
            value = float(value)
        if not math.isfinite(value):
            raise ProtocolError(self.code, f"'{name}' must be finite, got {value}", at.seq)
        return value

    encode = staticmethod(float)


class Bool(Kind):
    what = "bool"

    def decode(self, value: Any, name: str, at: Decoding) -> bool:
        if not isinstance(value, bool):
            raise ProtocolError(self.code, f"'{name}' must be a bool, got {type(value).__name__}", at.seq)
        return value


class Text(Kind):
    what = "str"

    def __init__(self, max_chars: int = MAX_TEXT_CHARS) -> None:
        self.max_chars = max_chars

    def decode(self, value: Any, name: str, at: Decoding) -> str:
        if not isinstance(value, str):
            raise ProtocolError(self.code, f"'{name}' must be a string, got {type(value).__name__}", at.seq)
        if len(value) > self.max_chars:
            raise ProtocolError(self.code, f"'{name}' has {len(value)} characters, at most {self.max_chars}", at.seq)
        return value


class Map(Kind):
    """A map whose contents the protocol leaves open (``dict[str, Any]``); held as a copy."""

    what = "map"

    def decode(self, value: Any, name: str, at: Decoding) -> dict:
        if not isinstance(value, dict):
            raise ProtocolError(self.code, f"'{name}' must be a map, got {brief(value)}", at.seq)
        return dict(value)


class ListOf(Kind):
    what = "list"

    def __init__(self, item: Kind) -> None:
        self.item = item

    def decode(self, value: Any, name: str, at: Decoding) -> list:
        if not isinstance(value, list):
            raise ProtocolError(self.code, f"'{name}' must be a list, got {brief(value)}", at.seq)
        return [self.item.decode(v, f"{name}[{i}]", at) for i, v in enumerate(value)]

    def encode(self, value: Any) -> list:
        return [self.item.encode(v) for v in value]


class MapOf(Kind):
    """Names (strings of at most 256 characters) to values of one kind; ``keys`` and ``values`` say what for errors."""

    what = "map"

    def __init__(self, value: Kind, keys: str, values: str) -> None:
        self.value, self.keys, self.values = value, keys, values

    def decode(self, value: Any, name: str, at: Decoding) -> dict:
        if not isinstance(value, dict):
            what = f"{self.keys} to {self.values}"
            raise ProtocolError(self.code, f"'{name}' must map {what}, got {brief(value)}", at.seq)
        out = {}
        for key, item in value.items():
            if not isinstance(key, str) or len(key) > 256:
                what = f"{self.keys} must be strings of at most 256 characters"
                raise ProtocolError(self.code, f"'{name}': {what}, got {brief(key)}", at.seq)
            out[key] = self.value.decode(item, f"{name}.{key}", at)
        return out

    def encode(self, value: Any) -> dict:
        return {key: self.value.encode(item) for key, item in value.items()}


class FloatArray(Kind):
    """A finite float array (from an array or nested lists), converted to ``dtype``.

    ``shape`` holds a length per dimension, or a name: the first array of a message with that name sets its
    length, later ones must match it (a chunk's actions, trajectory and targets share their horizon ``H``).
    """

    def __init__(
        self,
        shape: tuple[int | str, ...],
        dtype: type = np.float32,
        code: ErrorCode = ErrorCode.BAD_MESSAGE,
        what: str | None = None,
    ) -> None:
        self.shape, self.dtype, self.code = shape, np.dtype(dtype), code
        self.what = what or f"{self.dtype.name} {'x'.join(str(n) for n in shape)}"

    def decode(self, value: Any, name: str, at: Decoding) -> np.ndarray:
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "iuf":
                raise ProtocolError(self.code, f"'{name}' must be numeric, got dtype {value.dtype.str}", at.seq)
            with np.errstate(over="ignore"):  # overflow becomes inf, refused below
                array = value.astype(self.dtype)
        elif isinstance(value, list):
            try:
                array = np.asarray(value, dtype=self.dtype)
            except (TypeError, ValueError, OverflowError):
                raise ProtocolError(self.code, f"'{name}' must be a numeric array", at.seq) from None
        else:
            raise ProtocolError(self.code, f"'{name}' must be an array, got {type(value).__name__}", at.seq)
        if array.ndim != len(self.shape):
            raise self._wrong_shape(array, name, at)
        dims = at.dims
        for got, want in zip(array.shape, self.shape, strict=True):
            if type(want) is int:
                if got != want:
                    raise self._wrong_shape(array, name, at)
            elif dims.setdefault(want, got) != got:  # the first array with this dimension sets its length
                raise self._wrong_shape(array, name, at)
        if not np.isfinite(array).all():
            raise ProtocolError(self.code, f"'{name}' holds NaN or inf", at.seq)
        return array

    def _wrong_shape(self, array: np.ndarray, name: str, at: Decoding) -> ProtocolError:
        want = "x".join(str(at.dims.get(n, n)) if isinstance(n, str) else str(n) for n in self.shape)
        return ProtocolError(self.code, f"'{name}' must have shape {want}, got {list(array.shape)}", at.seq)

    def encode(self, value: Any) -> np.ndarray:
        return np.asarray(value, dtype=self.dtype)


class Nested(Kind):
    """A message inside a message (a chunk's ``timing``): a map without a type, its errors named ``outer.inner``."""

    what = "map"

    def __init__(self, message: type[Message]) -> None:
        self.message = message

    def decode(self, value: Any, name: str, at: Decoding) -> Message:
        if not isinstance(value, dict):
            raise ProtocolError(self.code, f"'{name}' must be a map, got {brief(value)}", at.seq)
        return decode_fields(self.message, value, at, prefix=f"{name}.")

    def encode(self, value: Any) -> dict[str, Any]:
        return encode_fields(value)


_M = TypeVar("_M", bound="Message")


class Message:
    """A wire message: a frozen dataclass whose fields, in order, are its msgpack map's keys.

    A field's kind comes from its annotation (``int``, ``float``, ``bool``, ``str``, ``dict[str, Any]``, a
    ``list`` of those, a nested message; ``X | None``) or from :func:`wire_field`. A field with a default may
    be absent from a frame; one whose default is None or an empty container may also be nil. ``init=False``
    fields (the ``type`` tag) are constants: always sent, never read back. A ``seq`` field, once read, is named
    in the errors of the fields read after it.
    """

    def to_dict(self) -> dict[str, Any]:
        """The message as the map that goes on the wire (numpy arrays still arrays)."""
        return encode_fields(self)

    @classmethod
    def from_dict(cls: type[_M], d: dict[str, Any]) -> _M:
        """The message from a received map; raises ``ProtocolError`` naming the first field that is wrong."""
        return decode_fields(cls, d)


_WIRE = "oasis_wire"  # the dataclass field metadata key of wire_field's options


@dataclasses.dataclass(frozen=True)
class _Options:
    kind: Kind | None
    what: str | None
    first: bool
    required: bool
    omit_default: bool


_NO_OPTIONS = _Options(None, None, False, False, False)


def wire_field(
    kind: Kind | None = None,
    *,
    default: Any = dataclasses.MISSING,
    default_factory: Any = dataclasses.MISSING,
    what: str | None = None,
    first: bool = False,
    required: bool = False,
    omit_default: bool = False,
) -> Any:
    """A message field with wire options.

    ``kind``: the field's kind when its annotation does not say enough (arrays, images, limits). ``what``: how a
    missing value is described. ``first``: read before the other fields (a message's ``seq``, which then names
    every later error, and the hello's protocol version). ``required``: a frame must carry it though the
    constructor has a default. ``omit_default``: left out of the frame while it holds its default.
    """
    options = _Options(kind, what, first, required, omit_default)
    return dataclasses.field(default=default, default_factory=default_factory, metadata={_WIRE: options})


class _Fields:
    """One message class's fields as the codec walks them, worked out once per class from its dataclass fields."""

    def __init__(self, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        self.tag = "message"  # the type tag named in errors ("message" for a nested one)
        # (name, kind.encode or None to send the value as it is, omitted at this default or _ABSENT): in the
        # map's key order
        self.on_wire: list[tuple[str, Callable[[Any], Any] | None, Any]] = []
        # (name, kind.decode, kind, what, required, nil_is_default, factory): the fields a decode reads, first
        # ones first (tuples, bound methods: a small message's decode is mostly this loop)
        reads, firsts = [], []
        for f in dataclasses.fields(cls):
            options = f.metadata.get(_WIRE, _NO_OPTIONS)
            kind = options.kind or _kind_of(hints[f.name], f"{cls.__name__}.{f.name}")
            factory = None if f.default_factory is dataclasses.MISSING else f.default_factory
            if not f.init:
                self.on_wire.append((f.name, None, _ABSENT))  # a constant
                if f.name == "type":
                    self.tag = f.default
                continue
            default = factory() if factory is not None else f.default
            encode = None if type(kind).encode is Kind.encode else kind.encode
            if encode is not None and f.default is None:
                encode = _or_nil(encode)  # X | None: the kind encodes an X; None goes out as nil
            self.on_wire.append((f.name, encode, default if options.omit_default else _ABSENT))
            required = options.required or (f.default is dataclasses.MISSING and factory is None)
            nil_is_default = f.default is None or factory is not None
            read = (f.name, kind.decode, kind, options.what or kind.what, required, nil_is_default, factory)
            (firsts if options.first else reads).append(read)
        self.reads = tuple(firsts + reads)
        # the plain defaults and the constants: where a decoded message starts from
        fields = dataclasses.fields(cls)
        self.defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
        self.post_init = getattr(cls, "__post_init__", None)


_ABSENT = object()
_COMPILED: dict[type, _Fields] = {}


def _or_nil(encode: Callable[[Any], Any]) -> Callable[[Any], Any]:
    return lambda value: None if value is None else encode(value)


def _kind_of(hint: Any, where: str) -> Kind:
    """The kind an annotation says."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        present = [a for a in args if a is not type(None)]
        if len(present) == 1:  # X | None: nil is allowed by the field's None default
            return _kind_of(present[0], where)
    simple: dict[Any, Callable[[], Kind]] = {int: Int, float: Float, bool: Bool, str: Text}
    if hint in simple:
        return simple[hint]()
    if origin is dict and args == (str, Any):
        return Map()
    if origin is list and len(args) == 1:
        return ListOf(_kind_of(args[0], where))
    if isinstance(hint, type) and issubclass(hint, Message):
        return Nested(hint)
    raise TypeError(f"{where}: no wire kind for {hint}; give one with wire_field(kind)")


def _fields(cls: type) -> _Fields:
    compiled = _COMPILED.get(cls)
    if compiled is None:
        compiled = _COMPILED[cls] = _Fields(cls)
    return compiled


def encode_fields(msg: Message) -> dict[str, Any]:
    """The message's map: its fields in order, each encoded by its kind (an ``omit_default`` one left out while it
    holds its default)."""
    d: dict[str, Any] = {}
    for name, encode, omitted_at in _fields(type(msg)).on_wire:
        value = getattr(msg, name)
        if omitted_at is _ABSENT or value != omitted_at:
            d[name] = value if encode is None else encode(value)
    return d


def decode_fields(cls: type[_M], d: dict[str, Any], at: Decoding | None = None, prefix: str = "") -> _M:
    """A message of ``cls`` from a received map: every field present (or defaulted) and of its kind.

    Keys the message does not know are ignored (newer peers may send more). Raises ``ProtocolError``.
    """
    fields = _COMPILED.get(cls) or _fields(cls)
    if at is None:
        at = Decoding(fields.tag)
    # The fields are set straight into the new message's __dict__ (the frozen __init__ would spend a call to
    # object.__setattr__ on each, a third of a small message's decode); it is only returned once all are checked.
    msg = object.__new__(cls)
    values = msg.__dict__
    values.update(fields.defaults)  # the constants (the type tag) and plain defaults
    for name, decode, kind, what, required, nil_is_default, factory in fields.reads:
        raw = d.get(name, _ABSENT)
        if raw is _ABSENT or (raw is None and nil_is_default):
            if required:
                raise ProtocolError(kind.code, f"{at.tag} is missing '{prefix}{name}' ({what})", at.seq)
            if factory is not None:
                values[name] = factory()
            continue
        values[name] = value = decode(raw, prefix + name if prefix else name, at)
        if name == "seq":
            at.seq = value
    if fields.post_init is not None:
        fields.post_init(msg)
    return msg
