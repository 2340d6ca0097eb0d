"""The safetensors header, parsed and checked without reading tensor data; a file's SHA-256."""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from oasis_server.checkpoint.errors import CheckpointError

# Files this large get progress bars (on a terminal only: tqdm turns itself off otherwise).
_PROGRESS_MIN_BYTES = 256 << 20
# A real header is a few hundred KiB; anything claiming more is not a safetensors file.
_MAX_HEADER_BYTES = 100 << 20

_DTYPE_BYTES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E4M3": 1,
    "F8_E5M2": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
_FLOAT_DTYPES = {"F16", "BF16", "F32", "F64", "F8_E4M3", "F8_E5M2"}


@dataclass(frozen=True)
class TensorInfo:
    """One tensor as the header describes it."""

    dtype: str
    shape: tuple[int, ...]

    @property
    def numel(self) -> int:
        return math.prod(self.shape)


@dataclass
class SafetensorsHeader:
    """The parsed header of a safetensors file: metadata strings and tensor descriptions."""

    metadata: dict[str, str]
    tensors: dict[str, TensorInfo]
    file_size: int


def read_header(path: str | os.PathLike[str]) -> SafetensorsHeader:
    """Parse and sanity-check a safetensors header without reading tensor data."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    file_size = path.stat().st_size
    with path.open("rb") as f:
        prefix = f.read(8)
        if len(prefix) < 8:
            raise CheckpointError(f"{path} is not a safetensors file: only {file_size} bytes long")
        (header_len,) = struct.unpack("<Q", prefix)
        if header_len == 0 or header_len > _MAX_HEADER_BYTES:
            raise CheckpointError(f"{path} is not a safetensors file: implausible header length {header_len}")
        raw = f.read(header_len)
    if len(raw) < header_len:
        raise CheckpointError(f"{path} is truncated: its header needs {header_len} bytes, the file ends first")
    try:
        header = json.loads(raw.decode("utf-8"))
        if not isinstance(header, dict):
            raise ValueError("header is not a JSON object")
        metadata = header.pop("__metadata__", None) or {}
        tensors: dict[str, TensorInfo] = {}
        data_end = 0
        for name, entry in header.items():
            dtype, shape, (start, end) = entry["dtype"], tuple(int(n) for n in entry["shape"]), entry["data_offsets"]
            if end - start != math.prod(shape) * _DTYPE_BYTES[dtype]:
                raise ValueError(f"tensor {name!r}: offsets do not match its dtype and shape")
            tensors[name] = TensorInfo(dtype, shape)
            data_end = max(data_end, end)
    except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path} is not a safetensors file: {exc}") from None
    expected = 8 + header_len + data_end
    if file_size < expected:
        raise CheckpointError(f"{path} is truncated: {file_size} bytes, the header describes {expected}")
    if file_size > expected:
        raise CheckpointError(f"{path} is corrupt: {file_size - expected} bytes after the last tensor")
    if not all(isinstance(v, str) for v in metadata.values()):
        raise CheckpointError(f"{path} is not a safetensors file: metadata values must be strings")
    return SafetensorsHeader(metadata=metadata, tensors=tensors, file_size=file_size)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file, streamed in 4 MiB blocks (with a progress bar for big files on a terminal)."""
    path = Path(path)
    digest = hashlib.sha256()
    size = path.stat().st_size
    with path.open("rb") as f, _progress(size, f"sha256 {path.name}") as bar:
        while block := f.read(4 << 20):
            digest.update(block)
            bar.update(len(block))
    return digest.hexdigest()


def _progress(total_bytes: int, label: str) -> tqdm:
    return tqdm(
        total=total_bytes,
        desc=label,
        unit="B",
        unit_scale=True,
        leave=False,
        disable=None if total_bytes >= _PROGRESS_MIN_BYTES else True,
    )
