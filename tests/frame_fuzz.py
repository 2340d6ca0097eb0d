"""Seeded mutations of valid frames for the decoder fuzz tests: the same frames, in the same order, every run.

A frame's arrays are first spelled out as openpi array maps, so mutations reach their ``dtype``, ``shape`` and
``data`` too. Values msgpack cannot pack (containers nested 1,000 deep) are spliced in as raw bytes.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np

DEEP_DEPTH = 1000  # deeper than Python's repr recursion limit, shallower than msgpack's own stack (1024)


class Raw:
    """Bytes spliced into a packed frame in place of one value."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.marker = b"\x00raw-splice-" + id(self).to_bytes(8, "little")


def _nasty_values() -> list[Any]:
    deep_list = b"\x91" * DEEP_DEPTH + b"\xa3<f4"  # [[[... "<f4" ...]]]
    deep_map = b"\x81\xa1k" * DEEP_DEPTH + b"\x00"  # {"k": {"k": ... 0}}
    return [
        None,
        True,
        False,
        0,
        -1,
        2**64 - 1,
        -(2**63),
        1.5,
        float("nan"),
        float("inf"),
        "",
        "obs",
        "x" * 5000,
        b"",
        b"\xff\xd8\xff",
        b"\x00" * 3000,
        [],
        [1, 2, 3],
        [[[[1.0]]]],
        {},
        {"a": {"b": {"c": []}}},
        {"jpeg": b"\xff\xd8\x00"},
        {b"__ndarray__": True},
        {"__npgeneric__": True, "data": [1], "dtype": "<f4"},
        np.eye(4),
        np.zeros((2, 2, 2), np.uint8),
        np.zeros(8),
        np.array(["ab"]),
        np.zeros((0, 3), np.float32),
        np.float32(2.5),
        np.int64(-3),
        Raw(deep_list),
        Raw(deep_map),
    ]


def _spell_out(obj: Any, str_keys: bool) -> Any:
    """Arrays as explicit openpi array maps (binary keys, or str keys as some clients send)."""
    if isinstance(obj, np.ndarray):
        k = (lambda s: s) if str_keys else (lambda s: s.encode())
        array = np.ascontiguousarray(obj)
        return {
            k("__ndarray__"): True,
            k("data"): array.tobytes(),
            k("dtype"): array.dtype.str,
            k("shape"): list(array.shape),
        }
    if isinstance(obj, dict):
        return {key: _spell_out(value, str_keys) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_spell_out(value, str_keys) for value in obj]
    return obj


def _containers(obj: Any) -> list[dict | list]:
    found, stack = [], [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, (dict, list)):
            found.append(item)
            stack.extend(item.values() if isinstance(item, dict) else item)
    return found


def pack(obj: Any) -> bytes:
    """msgpack with numpy arrays and ``Raw`` splices."""
    raws: list[Raw] = []

    def default(value: Any) -> Any:
        if isinstance(value, Raw):
            raws.append(value)
            return value.marker
        if isinstance(value, np.ndarray):
            return _spell_out(value, str_keys=False)
        if isinstance(value, np.generic):
            return {b"__npgeneric__": True, b"data": value.item(), b"dtype": value.dtype.str}
        raise TypeError(type(value).__name__)

    data = msgpack.packb(obj, default=default, use_bin_type=True)
    for raw in raws:
        data = data.replace(msgpack.packb(raw.marker, use_bin_type=True), raw.data, 1)
    return data


def mutate(frame: dict, rng: np.random.Generator) -> bytes | str:
    """One mutation of ``frame``: a value replaced, a key dropped, added or renamed, or the packed bytes damaged."""
    tree = _spell_out(copy.deepcopy(frame), str_keys=bool(rng.integers(2)))
    nasty = _nasty_values()
    op = int(rng.integers(7))
    if op == 6:
        return pack(tree).hex()[: int(rng.integers(1, 40))]  # a text frame
    if op == 5:  # damage the bytes: truncate, overwrite or insert
        data = bytearray(pack(tree))
        at = int(rng.integers(len(data)))
        kind = int(rng.integers(3))
        if kind == 0:
            return bytes(data[:at])
        if kind == 1:
            data[at] = int(rng.integers(256))
            return bytes(data)
        return bytes(data[:at] + rng.bytes(int(rng.integers(1, 9))) + data[at:])
    containers = _containers(tree)
    node = containers[int(rng.integers(len(containers)))]
    value = nasty[int(rng.integers(len(nasty)))]
    if isinstance(node, list):
        if node:
            node[int(rng.integers(len(node)))] = value
        else:
            node.append(value)
        return pack(tree)
    keys = list(node)
    key = keys[int(rng.integers(len(keys)))] if keys else "type"
    if op in (0, 1, 2) or not keys:
        node[key] = value
    elif op == 3:
        del node[key]
    else:  # renamed, or its key given the other msgpack string type
        new_key = key.encode() if isinstance(key, str) else key.decode("utf-8", "replace")
        node[new_key if rng.integers(2) else "renamed"] = node.pop(key)
    return pack(tree)


def mutated_frames(frames: list[dict], count: int, seed: int) -> Iterator[bytes | str]:
    """``count`` mutations of the given valid frames, reproducibly from ``seed``."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield mutate(frames[int(rng.integers(len(frames)))], rng)
