"""The single-file OASIS checkpoint: one self-describing ``model.safetensors``, saved and loaded.

Tensors are the model's whole state dict (LoRA merged, tied weights stored once). String metadata carries
everything else a server needs (:mod:`oasis_server.checkpoint.metadata`).

Loading validates all of it and fails with a :class:`CheckpointError` that names the problem. No pickle is
read anywhere except the native Prismatic ``.pt`` during import, and that only with ``weights_only=True``.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import safetensors.torch
import torch
from torch import nn
from tqdm import tqdm

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.header import _PROGRESS_MIN_BYTES, TensorInfo, file_sha256, read_header
from oasis_server.checkpoint.metadata import (
    META_CONFIG,
    META_MONITOR,
    CheckpointMeta,
    _encode_metadata,
    _parse_metadata,
)
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.tensors import (
    assign_weights,
    build_empty_model,
    check_tensors,
    count_parameters,
    storable_state_dict,
)
from oasis_server.model.config import OasisConfig

if TYPE_CHECKING:
    from oasis_server.model.oasis import OASIS

_CPU_ALIGNMENT = 64  # bytes; what PyTorch's CPU allocator guarantees


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    config: OasisConfig,
    *,
    tokenizer_json: str,
    normalization: Normalization,
    action_space: Mapping[str, Any],
    cameras: Mapping[str, Any],
    train: Mapping[str, Any],
) -> Path:
    """Write ``model`` and its description as one safetensors file (atomically: a reader never sees half)."""
    return _write_checkpoint(
        path,
        storable_state_dict(model),
        _encode_metadata(
            config,
            tokenizer_json=tokenizer_json,
            normalization=normalization,
            action_space=action_space,
            cameras=cameras,
            train=train,
        ),
    )


def _write_checkpoint(path: str | os.PathLike[str], tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> Path:
    # Everything a load checks is checked first, so an unloadable file never reaches disk.
    meta = _parse_metadata(metadata, "the checkpoint being saved")
    found = {name: TensorInfo(_SAFETENSORS_DTYPES[t.dtype], tuple(t.shape)) for name, t in tensors.items()}
    _empty_model_matching(meta, found, "the checkpoint being saved")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(lambda partial: safetensors.torch.save_file(tensors, partial, metadata=metadata), path)
    return path


def write_monitor(
    path: str | os.PathLike[str], monitor: Mapping[str, Any], out: str | os.PathLike[str] | None = None
) -> Path:
    """``path`` with its ``oasis.monitor`` set to ``monitor``, written to ``out`` (default: over ``path``).

    Only the header is rewritten; the tensor bytes are copied as they are, so every tensor stays byte-identical
    (the file's SHA-256 changes with its header). The new metadata is validated first and the file written
    atomically, so a failure leaves ``path`` as it was.
    """
    path = Path(path)
    out = path if out is None else Path(out)
    header = read_header(path)
    metadata = {**header.metadata, META_MONITOR: json.dumps(dict(monitor), sort_keys=True)}
    _parse_metadata(metadata, str(out))
    with path.open("rb") as f:
        (length,) = struct.unpack("<Q", f.read(8))
        entries = json.loads(f.read(length))
    entries["__metadata__"] = metadata
    raw = json.dumps(entries, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # the data stays 8-byte aligned, as safetensors writes it

    def write(partial: Path) -> None:
        with path.open("rb") as source, partial.open("wb") as target:
            source.seek(8 + length)
            target.write(struct.pack("<Q", len(raw)) + raw)
            shutil.copyfileobj(source, target, 4 << 20)
        read_header(partial)  # the sizes and offsets check out before it replaces anything

    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(write, out)
    return out


def write_atomically(write: Callable[[Path], object], path: Path) -> None:
    """``write`` a file beside ``path``, then rename it there: a reader never sees half a file.

    The file gets the permissions the umask gives a new file: safetensors creates its files owner-only, and a
    checkpoint a server running as another user (a container) cannot read is no use.
    """
    partial = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        write(partial)
        mask = os.umask(0o022)  # os.umask is the only portable way to read it
        os.umask(mask)
        os.chmod(partial, 0o666 & ~mask)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


_SAFETENSORS_DTYPES = {
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.float64: "F64",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}


@dataclass
class LoadedCheckpoint:
    """A validated checkpoint with its model ready for inference."""

    model: OASIS
    config: OasisConfig
    tokenizer_json: str
    normalization: Normalization
    action_space: dict[str, Any]
    cameras: dict[str, Any]
    train: dict[str, Any]
    sha256: str
    path: Path
    num_params: int
    monitor: dict[str, Any] = field(default_factory=dict)  # oasis.monitor's thresholds; empty when not calibrated

    @property
    def name(self) -> str:
        return self.config.name


def _empty_model_matching(meta: CheckpointMeta, tensors: Mapping[str, TensorInfo], where: str) -> OASIS:
    """An empty model built from the metadata's config, once the tensors and tokenizer are known to fit it."""
    try:
        model = build_empty_model(meta.config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: cannot build a model from {META_CONFIG}: {exc}") from None
    check_tensors(tensors, model, where, expected_by=f"the config in {META_CONFIG}")
    model_vocab = model.vlm.llm.embed_tokens.weight.shape[0]
    if meta.tokenizer_vocab > model_vocab:
        raise CheckpointError(
            f"{where}: the tokenizer has {meta.tokenizer_vocab} token ids but the model embeds only {model_vocab}"
        )
    return model


def load_checkpoint(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Validate ``path`` fully, then load its weights strictly into an OASIS in eval mode on ``device``."""
    path = Path(path)
    header = read_header(path)
    meta = _parse_metadata(header.metadata, str(path))
    model = _empty_model_matching(meta, header.tensors, str(path))
    sha256 = file_sha256(path)
    tensors = _read_tensors(path, device)
    assign_weights(model, tensors)
    model = model.to(device).eval()
    return LoadedCheckpoint(
        model=model,
        config=meta.config,
        tokenizer_json=meta.tokenizer_json,
        normalization=meta.normalization,
        action_space=meta.action_space,
        cameras=meta.cameras,
        train=meta.train,
        sha256=sha256,
        path=path,
        num_params=count_parameters(model),
        monitor=meta.monitor,
    )


def _read_tensors(
    path: Path, device: str | torch.device = "cpu", names: set[str] | None = None
) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file (optionally only ``names``), with a progress bar for big files."""
    tensors: dict[str, torch.Tensor] = {}
    with safetensors.safe_open(path, framework="pt", device=str(device)) as f:
        keys = [k for k in f.keys() if names is None or k in names]  # noqa: SIM118 (safe_open is no dict)
        big = path.stat().st_size >= _PROGRESS_MIN_BYTES
        for key in tqdm(keys, desc=f"load {path.name}", unit="tensor", leave=False, disable=None if big else True):
            tensor = f.get_tensor(key)
            # A tensor read from the file lies wherever its offset puts it, and CPU kernels choose their path by
            # alignment (AVX-512 ones by 64 bytes): an unaligned weight gives results a rounding off those of the
            # same weight in fresh memory. Copied into aligned memory, a loaded model computes what the saved one did.
            if tensor.device.type == "cpu" and tensor.data_ptr() % _CPU_ALIGNMENT:
                tensor = tensor.clone()
            tensors[key] = tensor
    return tensors
