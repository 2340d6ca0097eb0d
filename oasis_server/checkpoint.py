"""The single-file OASIS checkpoint: one self-describing ``model.safetensors``.

Tensors are the model's whole state dict (LoRA merged, tied weights stored once). String metadata carries
everything else a server needs: ``oasis.format``, ``oasis.config``, ``oasis.normalization``,
``oasis.action_space``, ``oasis.cameras``, ``oasis.tokenizer`` and ``oasis.train`` (provenance).

Loading validates all of it and fails with a :class:`CheckpointError` that names the problem. No pickle is
read anywhere except the native Prismatic ``.pt`` during import, and that only with ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import safetensors.torch
import torch
from torch import nn
from tqdm import tqdm

from oasis_client import se3
from oasis_server.model.config import IMAGENET_MEAN, IMAGENET_STD, OasisConfig
from oasis_server.tokenizer import build_byte_tokenizer, tokenizer_from_json

if TYPE_CHECKING:
    from oasis_server.model.oasis import OASIS

FORMAT_VERSION = "1"

META_FORMAT = "oasis.format"
META_CONFIG = "oasis.config"
META_NORMALIZATION = "oasis.normalization"
META_ACTION_SPACE = "oasis.action_space"
META_CAMERAS = "oasis.cameras"
META_TOKENIZER = "oasis.tokenizer"
META_TRAIN = "oasis.train"
_JSON_FIELDS = (META_CONFIG, META_NORMALIZATION, META_ACTION_SPACE, META_CAMERAS, META_TRAIN)

# Files this large get progress bars (on a terminal only: tqdm turns itself off otherwise).
_PROGRESS_MIN_BYTES = 256 << 20
_CPU_ALIGNMENT = 64  # bytes; what PyTorch's CPU allocator guarantees
# A real header is a few hundred KiB; anything claiming more is not a safetensors file.
_MAX_HEADER_BYTES = 100 << 20


class CheckpointError(Exception):
    """A checkpoint (or an upstream file being imported) is unusable; the message says why."""


# --- normalisation ---------------------------------------------------------------------------------------

_NORM_EPS = 1e-8  # the epsilon of VLA-Adapter's formulas (REFERENCE §2); keeps constant dims finite


def model_state(state: np.ndarray) -> np.ndarray:
    """State (..., 7) [position, axis-angle, gripper] as the model sees it: the axis-angle folded at pi
    (:func:`oasis_client.se3.fold_rotvec`), so a downward gripper's small turns are small input changes.
    Other state widths pass through unchanged."""
    state = np.asarray(state)
    if state.shape[-1] != 7:
        return state
    return np.concatenate([state[..., :3], se3.fold_rotvec(state[..., 3:6]), state[..., 6:]], axis=-1)


@dataclass
class Normalization:
    """Quantile normalisation of state (in) and actions (out), as in OpenVLA / VLA-Adapter."""

    action_q01: np.ndarray
    action_q99: np.ndarray
    action_mask: np.ndarray  # bool; False dims (the gripper) pass through un-normalised
    state_q01: np.ndarray
    state_q99: np.ndarray

    def __post_init__(self) -> None:
        self.action_q01 = _float_vector(self.action_q01, "action q01")
        self.action_q99 = _float_vector(self.action_q99, "action q99")
        self.action_mask = np.asarray(self.action_mask, dtype=bool).reshape(-1)
        self.state_q01 = _float_vector(self.state_q01, "state q01")
        self.state_q99 = _float_vector(self.state_q99, "state q99")
        if not len(self.action_q01) == len(self.action_q99) == len(self.action_mask):
            raise CheckpointError(
                f"normalization: action q01/q99/mask lengths differ "
                f"({len(self.action_q01)}/{len(self.action_q99)}/{len(self.action_mask)})"
            )
        if len(self.state_q01) != len(self.state_q99):
            raise CheckpointError(
                f"normalization: state q01/q99 lengths differ ({len(self.state_q01)}/{len(self.state_q99)})"
            )

    @property
    def action_dim(self) -> int:
        return len(self.action_q01)

    @property
    def state_dim(self) -> int:
        return len(self.state_q01)

    @classmethod
    def identity(cls, action_dim: int = 7, state_dim: int = 7) -> Normalization:
        """Bounds [-1, 1] and no action mask: actions pass through exactly; state is only clipped to [-1, 1]."""
        return cls(
            action_q01=-np.ones(action_dim, np.float32),
            action_q99=np.ones(action_dim, np.float32),
            action_mask=np.zeros(action_dim, bool),
            state_q01=-np.ones(state_dim, np.float32),
            state_q99=np.ones(state_dim, np.float32),
        )

    @classmethod
    def from_stats(cls, stats: Mapping[str, Any], dataset: str | None = None) -> Normalization:
        """From a ``dataset_statistics.json`` mapping (``{name: {action, proprio}}``) or one entry of it.

        ``dataset`` picks the entry; without it the file must hold exactly one. ``<name>_no_noops`` is tried
        when ``<name>`` is absent, as upstream does.
        """
        entry: Mapping[str, Any]
        if "action" in stats:
            entry = stats
        else:
            names = sorted(stats)
            if dataset is None:
                if len(names) != 1:
                    raise CheckpointError(f"dataset statistics hold {len(names)} datasets {names}: pick one")
                dataset = names[0]
            key = dataset if dataset in stats else f"{dataset}_no_noops"
            if key not in stats:
                raise CheckpointError(f"dataset statistics have no entry {dataset!r}; available: {names}")
            entry = stats[key]
        try:
            action = entry["action"]
            state = entry["proprio"] if "proprio" in entry else entry["state"]
            mask = action.get("mask", [True] * len(action["q01"]))
            return cls(action["q01"], action["q99"], mask, state["q01"], state["q99"])
        except (KeyError, TypeError) as exc:
            raise CheckpointError(f"dataset statistics lack a field: {exc}") from None

    def to_json(self) -> str:
        return json.dumps(
            {
                "action": {
                    "q01": self.action_q01.tolist(),
                    "q99": self.action_q99.tolist(),
                    "mask": self.action_mask.tolist(),
                },
                "state": {"q01": self.state_q01.tolist(), "q99": self.state_q99.tolist()},
            }
        )

    @classmethod
    def from_json(cls, text: str) -> Normalization:
        return cls.from_stats(json.loads(text))

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        """Raw state (..., state_dim) -> [-1, 1], its rotation first made continuous (:func:`model_state`)."""
        scaled = 2.0 * (model_state(state) - self.state_q01) / (self.state_q99 - self.state_q01 + _NORM_EPS) - 1.0
        return np.clip(scaled, -1.0, 1.0).astype(np.float32)

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        """Model actions (..., action_dim) in [-1, 1] -> raw units where masked, passthrough elsewhere; no clip."""
        raw = 0.5 * (actions + 1.0) * (self.action_q99 - self.action_q01 + _NORM_EPS) + self.action_q01
        return np.where(self.action_mask, raw, actions).astype(np.float32)


def _float_vector(values: Any, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float32).reshape(-1)
    if not np.all(np.isfinite(array)):
        raise CheckpointError(f"normalization: {what} has non-finite values")
    return array


# --- action space and cameras ----------------------------------------------------------------------------


def default_action_space(frame: str = "ee") -> dict[str, Any]:
    """The action-space description: 6-DoF relative motion in ``frame`` + gripper command."""
    return {"frame": frame, "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}}


def _validate_action_space(space: Any) -> dict[str, Any]:
    if not isinstance(space, dict):
        raise CheckpointError(f"{META_ACTION_SPACE} must be a JSON object, found {type(space).__name__}")
    if space.get("frame") not in ("ee", "base"):
        raise CheckpointError(f"{META_ACTION_SPACE}.frame must be 'ee' or 'base', found {space.get('frame')!r}")
    if space.get("rotation") != "axis_angle":
        raise CheckpointError(f"{META_ACTION_SPACE}.rotation must be 'axis_angle', found {space.get('rotation')!r}")
    gripper = space.get("gripper")
    if not (isinstance(gripper, dict) and {"open", "close"} <= set(gripper)):
        raise CheckpointError(f"{META_ACTION_SPACE}.gripper must be {{open, close}}, found {gripper!r}")
    return space


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 base_from_camera for a camera at ``eye`` looking at ``target`` with the base's +z up in the image.

    OpenCV camera axes: x right, y down, z forward. ``target - eye`` must not be vertical.
    """
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def pinhole_intrinsics(height: int, width: int, horizontal_fov_deg: float = 60.0) -> np.ndarray:
    """3x3 K of a square-pixel pinhole camera centred on the image."""
    focal = 0.5 * width / math.tan(math.radians(horizontal_fov_deg) / 2)
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def default_cameras(config: OasisConfig) -> dict[str, Any]:
    """Cameras of ``config`` with plausible placements for a table-top arm (base at the origin, z up).

    The trajectory camera looks at the workspace from in front of the robot; any other camera (the wrist)
    gets a nominal pose above the workspace looking down, since a moving camera has no fixed extrinsic.
    """
    names = list(config.cameras)
    front = look_at(np.array([1.0, 0.0, 0.5]), np.array([0.45, 0.0, 0.1]))
    above = look_at(np.array([0.35, 0.0, 0.55]), np.array([0.5, 0.0, 0.0]))
    trajectory = config.trajectory_frame
    return {
        "names": names,
        "trajectory_frame": trajectory,
        "extrinsics": {name: (front if name == trajectory else above).tolist() for name in names},
        "intrinsics": {name: pinhole_intrinsics(config.image_size, config.image_size).tolist() for name in names},
    }


def _validate_cameras(cameras: Any, config: OasisConfig) -> dict[str, Any]:
    if not isinstance(cameras, dict):
        raise CheckpointError(f"{META_CAMERAS} must be a JSON object, found {type(cameras).__name__}")
    names = cameras.get("names")
    if names != list(config.cameras):
        raise CheckpointError(f"{META_CAMERAS}.names {names!r} disagree with the config's cameras {config.cameras!r}")
    frame = cameras.get("trajectory_frame")
    if frame not in names:
        raise CheckpointError(f"{META_CAMERAS}.trajectory_frame {frame!r} is not one of the cameras {names}")
    extrinsics, intrinsics = cameras.get("extrinsics", {}), cameras.get("intrinsics", {})
    if frame not in extrinsics:
        raise CheckpointError(f"{META_CAMERAS}.extrinsics has no pose for the trajectory camera {frame!r}")
    for name, pose in extrinsics.items():
        _check_rigid(np.asarray(pose, dtype=np.float64), f"{META_CAMERAS}.extrinsics[{name!r}]")
    for name, matrix in intrinsics.items():
        if np.asarray(matrix, dtype=np.float64).shape != (3, 3):
            raise CheckpointError(f"{META_CAMERAS}.intrinsics[{name!r}] must be 3x3")
    unknown = (set(extrinsics) | set(intrinsics)) - set(names)
    if unknown:
        raise CheckpointError(f"{META_CAMERAS} describes unknown cameras {sorted(unknown)}")
    return cameras


def _check_rigid(pose: np.ndarray, what: str) -> None:
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise CheckpointError(f"{what} must be a finite 4x4 matrix")
    rotation = pose[:3, :3]
    if not (np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) and np.allclose(pose[3], [0, 0, 0, 1])):
        raise CheckpointError(f"{what} is not a rigid transform (rotation not orthonormal or bad last row)")
    if np.linalg.det(rotation) < 0:
        raise CheckpointError(f"{what} is a reflection (det < 0), not a rotation")


# --- safetensors header ----------------------------------------------------------------------------------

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


# --- metadata --------------------------------------------------------------------------------------------


@dataclass
class CheckpointMeta:
    """The validated metadata of a checkpoint."""

    config: OasisConfig
    normalization: Normalization
    action_space: dict[str, Any]
    cameras: dict[str, Any]
    tokenizer_json: str
    train: dict[str, Any]
    tokenizer_vocab: int  # highest token id + 1


def _encode_metadata(
    config: OasisConfig,
    *,
    tokenizer_json: str,
    normalization: Normalization,
    action_space: Mapping[str, Any],
    cameras: Mapping[str, Any],
    train: Mapping[str, Any],
) -> dict[str, str]:
    return {
        META_FORMAT: FORMAT_VERSION,
        META_CONFIG: json.dumps(config.to_dict()),
        META_NORMALIZATION: normalization.to_json(),
        META_ACTION_SPACE: json.dumps(action_space),
        META_CAMERAS: json.dumps(cameras),
        META_TOKENIZER: tokenizer_json,
        META_TRAIN: json.dumps(train),
    }


def _parse_metadata(metadata: Mapping[str, str], where: str) -> CheckpointMeta:
    """Validate every metadata field of a checkpoint (everything short of the tensors)."""
    version = metadata.get(META_FORMAT)
    if version is None:
        raise CheckpointError(f"{where} is not an OASIS checkpoint: its metadata has no {META_FORMAT!r}")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{where} has checkpoint format {version!r}; this build reads {FORMAT_VERSION!r}")
    parsed: dict[str, Any] = {}
    for key in _JSON_FIELDS:
        if key not in metadata:
            raise CheckpointError(f"{where} lacks the metadata field {key!r}")
        try:
            parsed[key] = json.loads(metadata[key])
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{where}: metadata field {key!r} is not valid JSON ({exc})") from None
    try:
        config = OasisConfig.from_dict(parsed[META_CONFIG])
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{where}: {META_CONFIG} is not a valid OASIS config: {exc}") from None
    try:
        if not isinstance(parsed[META_NORMALIZATION], dict):
            raise CheckpointError("must be a JSON object")
        normalization = Normalization.from_stats(parsed[META_NORMALIZATION])
    except CheckpointError as exc:
        raise CheckpointError(f"{where}: {META_NORMALIZATION}: {exc}") from None
    action_dim, state_dim = (config.heads.action_dim, config.heads.state_dim)
    if (normalization.action_dim, normalization.state_dim) != (action_dim, state_dim):
        raise CheckpointError(
            f"{where}: {META_NORMALIZATION} covers {normalization.action_dim}-D actions and "
            f"{normalization.state_dim}-D state, the config has {action_dim} and {state_dim}"
        )
    tokenizer_json = metadata.get(META_TOKENIZER)
    if not tokenizer_json:
        raise CheckpointError(f"{where} has no tokenizer (metadata field {META_TOKENIZER!r})")
    try:
        tokenizer = tokenizer_from_json(tokenizer_json)
    except ValueError as exc:
        raise CheckpointError(f"{where}: {META_TOKENIZER}: {exc}") from None
    if not isinstance(parsed[META_TRAIN], dict):
        raise CheckpointError(f"{where}: {META_TRAIN} must be a JSON object")
    return CheckpointMeta(
        config=config,
        normalization=normalization,
        action_space=_validate_action_space(parsed[META_ACTION_SPACE]),
        cameras=_validate_cameras(parsed[META_CAMERAS], config),
        tokenizer_json=tokenizer_json,
        train=parsed[META_TRAIN],
        tokenizer_vocab=max(tokenizer.get_vocab(with_added_tokens=True).values()) + 1,
    )


# --- model state: empty builds, tied weights, strict checks ----------------------------------------------


@contextlib.contextmanager
def _parameters_on_meta() -> Iterator[None]:
    """Build modules with parameters on the meta device but buffers real.

    Loading with ``assign=True`` then replaces every parameter without a second copy in memory, while
    non-persistent buffers (RoPE frequencies), which no checkpoint holds, keep their computed values.
    Initialisers run on meta parameters as no-ops, so big models build in moments. The patch is
    process-wide while it lasts: no other thread should construct modules meanwhile.
    """
    original = nn.Module.register_parameter

    def register_on_meta(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        original(module, name, param)
        if param is not None and param.device.type != "meta":
            module._parameters[name] = nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)

    nn.Module.register_parameter = register_on_meta  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


def _model_class() -> type[OASIS]:
    # Imported on first use: the model stack (timm, transformers) costs seconds that inspect never needs.
    from oasis_server.model.oasis import OASIS

    return OASIS


def build_empty_model(config: OasisConfig) -> OASIS:
    """OASIS with meta parameters (no memory, no init cost): a shape template and a target for loading."""
    with _parameters_on_meta():
        return _model_class()(config)


def tied_aliases(model: nn.Module) -> dict[str, str]:
    """State-dict names that share a tensor with an earlier name: ``{alias: canonical}``."""
    keys = set(model.state_dict(keep_vars=True))
    first_name: dict[int, str] = {}
    aliases: dict[str, str] = {}
    named = list(model.named_parameters(remove_duplicate=False)) + list(model.named_buffers(remove_duplicate=False))
    for name, tensor in named:
        if name not in keys:
            continue  # a non-persistent buffer
        canonical = first_name.setdefault(id(tensor), name)
        if canonical != name:
            aliases[name] = canonical
    return aliases


def storable_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict safetensors accepts: tied tensors once (under their first name), contiguous, on CPU."""
    aliases = tied_aliases(model)
    return {
        name: tensor.detach().to("cpu").contiguous()
        for name, tensor in model.state_dict().items()
        if name not in aliases
    }


def _expected_tensors(model: nn.Module) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    aliases = tied_aliases(model)
    return {
        name: (tuple(tensor.shape), tensor.dtype)
        for name, tensor in model.state_dict(keep_vars=True).items()
        if name not in aliases
    }


def _few(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(sorted(names)[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def check_tensors(
    found: Mapping[str, TensorInfo], model: nn.Module, where: str, *, expected_by: str = "the config"
) -> None:
    """Fail unless ``found`` has exactly the model's tensors with its shapes (and a compatible dtype kind)."""
    expected = _expected_tensors(model)
    missing = [n for n in expected if n not in found]
    unexpected = [n for n in found if n not in expected]
    if missing:
        raise CheckpointError(
            f"{where} is missing {len(missing)} of the {len(expected)} tensors {expected_by} expects: {_few(missing)}"
        )
    if unexpected:
        raise CheckpointError(
            f"{where} has {len(unexpected)} unexpected tensors that {expected_by} does not define: {_few(unexpected)}"
        )
    misshaped = [n for n, (shape, _) in expected.items() if found[n].shape != shape]
    if misshaped:
        first = misshaped[0]
        raise CheckpointError(
            f"{where}: the weights disagree with {expected_by}: tensor {first!r} has shape "
            f"{list(found[first].shape)} in the file, {expected_by} expects {list(expected[first][0])}"
            + (f" ({len(misshaped) - 1} more mis-shaped: {_few(misshaped[1:])})" if len(misshaped) > 1 else "")
        )
    for name, (_, dtype) in expected.items():
        if dtype.is_floating_point != (found[name].dtype in _FLOAT_DTYPES):
            raise CheckpointError(f"{where}: tensor {name!r} is {found[name].dtype}, expected like {dtype}")


def assign_weights(model: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """Load ``tensors`` (tied names stored once) strictly by assignment, then restore the ties."""
    aliases = tied_aliases(model)
    full = dict(tensors)
    for alias, canonical in aliases.items():
        full[alias] = tensors[canonical]
    model.load_state_dict(full, strict=True, assign=True)
    for alias, canonical in aliases.items():
        owner_path, _, leaf = alias.rpartition(".")
        source_path, _, source_leaf = canonical.rpartition(".")
        shared = getattr(model.get_submodule(source_path), source_leaf)
        setattr(model.get_submodule(owner_path), leaf, shared)
    left_on_meta = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.device.type == "meta"]
    if left_on_meta:
        raise CheckpointError(f"tensors left without values after loading: {_few(left_on_meta)}")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --- save / load -----------------------------------------------------------------------------------------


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


# --- inspect ---------------------------------------------------------------------------------------------

# Top-level parts of OASIS, in forward order, with the names people know them by.
MODEL_PARTS = (
    ("film", "instruction FiLM (film)"),
    ("vlm.featurizer", "DINOv2 tower (vlm.featurizer)"),
    ("vlm.fused_featurizer", "SigLIP tower (vlm.fused_featurizer)"),
    ("vlm.projector", "fused projector (vlm.projector)"),
    ("vlm.llm", "Qwen2 LLM (vlm.llm)"),
    ("depth.backbone", "DA3 ViT (depth.backbone)"),
    ("depth.head", "DA3 DPT head (depth.head)"),
    ("depth_proj", "depth projection (depth_proj)"),
    ("lang_proj", "language projection (lang_proj)"),
    ("vis_proj", "visual projection (vis_proj)"),
    ("predictor", "trajectory predictor (predictor)"),
    ("decoder", "action decoder (decoder)"),
)


def _part_of(name: str) -> str:
    for prefix, label in MODEL_PARTS:
        if name == prefix or name.startswith(prefix + "."):
            return label
    return "other"


def inspect_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Describe a checkpoint from its header alone (no model is built, no tensor is read)."""
    path = Path(path)
    header = read_header(path)
    meta = _parse_metadata(header.metadata, str(path))
    parts: dict[str, int] = {}
    dtypes: dict[str, int] = {}
    for name, info in header.tensors.items():
        part = _part_of(name)
        parts[part] = parts.get(part, 0) + info.numel
        dtypes[info.dtype] = dtypes.get(info.dtype, 0) + info.numel
    order = [label for _, label in MODEL_PARTS] + ["other"]
    norm = meta.normalization
    return {
        "path": str(path),
        "file_size": header.file_size,
        "sha256": file_sha256(path),
        "format": FORMAT_VERSION,
        "model": meta.config.name,
        "num_tensors": len(header.tensors),
        "num_params": sum(parts.values()),
        "params_by_part": {label: parts[label] for label in order if label in parts},
        "dtypes": dtypes,
        "cameras": meta.cameras,
        "action_space": meta.action_space,
        "normalization": {
            "action": {
                "q01": norm.action_q01.tolist(),
                "q99": norm.action_q99.tolist(),
                "mask": norm.action_mask.tolist(),
            },
            "state": {"q01": norm.state_q01.tolist(), "q99": norm.state_q99.tolist()},
        },
        "tokenizer_vocab": meta.tokenizer_vocab,
        "train": meta.train,
    }


def format_inspection(info: Mapping[str, Any]) -> str:
    """A human-readable report of :func:`inspect_checkpoint`'s dictionary."""

    def vector(values: list[Any]) -> str:
        return "[" + ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in values) + "]"

    lines = [
        f"checkpoint   {info['path']}",
        f"model        {info['model']}  (format {info['format']})",
        f"size         {_human_bytes(info['file_size'])}, {info['num_tensors']} tensors, "
        f"{info['num_params'] / 1e6:.2f}M parameters  "
        + " ".join(f"{dtype}:{count / 1e6:.2f}M" for dtype, count in info["dtypes"].items()),
        f"sha256       {info['sha256']}",
        "parameters by part:",
        *(f"  {label:<40} {count / 1e6:>10.3f}M" for label, count in info["params_by_part"].items()),
    ]
    cams = info["cameras"]
    lines.append(f"cameras      {', '.join(cams['names'])}  (trajectory frame: {cams['trajectory_frame']})")
    for name, pose in cams["extrinsics"].items():
        position = [row[3] for row in pose[:3]]
        lines.append(f"  {name:<12} base_from_camera position {vector(position)} m")
    space = info["action_space"]
    lines.append(
        f"actions      frame={space['frame']} rotation={space['rotation']} "
        f"gripper open={space['gripper']['open']} close={space['gripper']['close']}"
    )
    norm = info["normalization"]
    lines += [
        "normalization:",
        f"  action q01  {vector(norm['action']['q01'])}",
        f"  action q99  {vector(norm['action']['q99'])}",
        f"  action mask {vector(norm['action']['mask'])}",
        f"  state q01   {vector(norm['state']['q01'])}",
        f"  state q99   {vector(norm['state']['q99'])}",
        f"tokenizer    {info['tokenizer_vocab']} token ids",
        f"provenance   {json.dumps(info['train'], sort_keys=True)}",
    ]
    return "\n".join(lines)


def _human_bytes(size: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{size} B"
        size /= 1024
    raise AssertionError("unreachable")


# --- random init -----------------------------------------------------------------------------------------


def build_random_model(config: OasisConfig, seed: int) -> OASIS:
    """OASIS with the library's own initialisation, deterministic per ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _model_class()(config).eval()


def init_checkpoint(config_path: str | os.PathLike[str], out: str | os.PathLike[str], seed: int = 0) -> Path:
    """Write a random-weight checkpoint for the model config at ``config_path`` (tests, demos, benchmarks)."""
    config = OasisConfig.from_yaml(config_path)
    model = build_random_model(config, seed)
    action_dim, state_dim = (config.heads.action_dim, config.heads.state_dim)
    return save_checkpoint(
        out,
        model,
        config,
        tokenizer_json=build_byte_tokenizer().to_str(),
        normalization=Normalization.identity(action_dim, state_dim),
        action_space=default_action_space(),
        cameras=default_cameras(config),
        train={"kind": "random-init", "seed": seed},
    )


# --- upstream import -------------------------------------------------------------------------------------

# OASIS prefixes that upstream weights fill; everything else (projections, predictor, decoder) is a "head".
VLM_PREFIXES = ("vlm.featurizer.", "vlm.fused_featurizer.", "vlm.projector.", "vlm.llm.")
DA3_PREFIXES = ("depth.backbone.", "depth.head.")
UPSTREAM_PREFIXES = VLM_PREFIXES + DA3_PREFIXES

# Upstream tensors OASIS deliberately has no place for (named, so nothing else can slip through).
_UNUSED_UPSTREAM = re.compile(
    r"^(language_model\.lm_head\.weight"  # tied to embed_tokens in Qwen2.5-0.5B; OASIS runs Qwen2Model only
    r"|llm\.lm_head\.weight"  # the same in the native layout
    r"|action_queries\.weight)$"  # VLA-Adapter's learned queries, not part of OASIS
)


@dataclass
class SourceReport:
    """What one upstream source contributed; ``missing`` / ``unexpected`` must end up empty."""

    source: str
    mapped: int = 0
    ignored: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)

    def raise_on_problems(self) -> None:
        problems = []
        if self.unexpected:
            problems.append(f"{len(self.unexpected)} unexpected keys: {_few(self.unexpected)}")
        if self.missing:
            problems.append(f"{len(self.missing)} missing OASIS tensors: {_few(self.missing)}")
        if problems:
            raise CheckpointError(f"{self.source}: " + "; ".join(problems))


@dataclass
class ImportReport:
    """The outcome of :func:`import_upstream` (returned only when every source mapped cleanly)."""

    out: Path
    sources: list[SourceReport]
    heads: str  # "random-init (seed N)" or the heads checkpoint's file name
    lora_merged: int = 0

    @property
    def missing(self) -> list[str]:
        return [name for s in self.sources for name in s.missing]

    @property
    def unexpected(self) -> list[str]:
        return [name for s in self.sources for name in s.unexpected]

    def summary(self) -> str:
        lines = [f"wrote {self.out}"]
        for s in self.sources:
            ignored = f", ignored {len(s.ignored)} unused ({_few(s.ignored, 3)})" if s.ignored else ""
            lines.append(f"  {s.source}: {s.mapped} tensors{ignored}")
        if self.lora_merged:
            lines.append(f"  LoRA merged into {self.lora_merged} weights")
        lines.append(f"  heads: {self.heads}")
        return "\n".join(lines)


def _strip(key: str, prefix: str) -> str | None:
    return key[len(prefix) :] if key.startswith(prefix) else None


def map_prismatic_key(key: str) -> str | None:
    """OASIS name of a Prismatic VLM key in either published layout; None when it is not a VLM weight.

    HF/OpenVLA: ``vision_backbone.{featurizer,fused_featurizer}.*``, ``projector.fc{1,2,3}.*``,
    ``language_model.model.*``. Native: ``vision_backbone.{dino,siglip}_featurizer.*``,
    ``projector.{0,2,4}.*`` (also ``projector.projector.N``), ``llm.model.*`` / ``llm_backbone.llm.model.*``.
    """
    towers = {
        "vision_backbone.featurizer.": "vlm.featurizer.",
        "vision_backbone.fused_featurizer.": "vlm.fused_featurizer.",
        "vision_backbone.dino_featurizer.": "vlm.featurizer.",
        "vision_backbone.siglip_featurizer.": "vlm.fused_featurizer.",
    }
    for prefix, target in towers.items():
        if (rest := _strip(key, prefix)) is not None:
            # Old transformers renamed every parameter containing "gamma" on save; timm calls it gamma.
            return target + re.sub(r"\.(ls[12])\.scale_factor$", r".\1.gamma", rest)
    if match := re.match(r"^projector\.(?:projector\.)?([024])\.(weight|bias)$", key):
        return f"vlm.projector.fc{int(match[1]) // 2 + 1}.{match[2]}"
    if match := re.match(r"^projector\.(fc[123]\.(?:weight|bias))$", key):
        return f"vlm.projector.{match[1]}"
    for prefix in ("language_model.model.", "llm.model.", "llm_backbone.llm.model."):
        if (rest := _strip(key, prefix)) is not None:
            return "vlm.llm." + rest
    return None


def map_da3_key(key: str) -> str | None:
    """OASIS name of a DA3METRIC-LARGE key (``model.backbone.pretrained.*`` / ``model.head.*``)."""
    if (rest := _strip(key, "model.backbone.pretrained.")) is not None:
        return "depth.backbone." + rest
    if (rest := _strip(key, "model.head.")) is not None:
        return "depth.head." + rest
    return None


def _map_source(
    source: str,
    tensors: Mapping[str, torch.Tensor],
    mapper: Callable[[str], str | None],
    covers: tuple[str, ...],
    expected: Mapping[str, Any],
    out: dict[str, torch.Tensor],
) -> SourceReport:
    """Rename ``tensors`` into ``out``; report unknown keys and the expected tensors under ``covers`` left out."""
    report = SourceReport(source)
    for key, tensor in tensors.items():
        if _UNUSED_UPSTREAM.match(key):
            report.ignored.append(key)
            continue
        name = mapper(key)
        if name is None or name not in expected or not name.startswith(covers):
            report.unexpected.append(key if name is None else f"{key} (-> {name})")
            continue
        out[name] = tensor
        report.mapped += 1
    report.missing = [n for n in expected if n.startswith(covers) and n not in out]
    return report


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file: {path}")
    return path


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(_require_file(path, what).read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path} is not valid JSON: {exc}") from None


def _load_safetensors(path: Path, what: str) -> dict[str, torch.Tensor]:
    read_header(_require_file(path, what))  # a clear message for a bad file before the library's own
    return safetensors.torch.load_file(path)


def _load_weights_only_pt(path: Path) -> dict[str, torch.Tensor]:
    """A native Prismatic ``.pt``: ``{"model": {"projector": {...}, "llm_backbone": {...}, ...}}``, flattened.

    Sub-dict keys are relative to their module (``projector.0.weight`` inside ``projector``); a vision
    backbone, present only when it was trained, becomes ``vision_backbone.<key>``.
    """
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError... for bad files
        raise CheckpointError(f"{path} is not a loadable weights-only torch checkpoint: {exc}") from None
    modules = blob.get("model") if isinstance(blob, dict) else None
    if not isinstance(modules, dict):
        raise CheckpointError(f"{path}: expected {{'model': {{module: state_dict}}}} (native Prismatic layout)")
    flat: dict[str, torch.Tensor] = {}
    for module, state in modules.items():
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: model[{module!r}] is not a state dict")
        for key, tensor in state.items():
            if not isinstance(tensor, torch.Tensor):
                raise CheckpointError(f"{path}: model[{module!r}][{key!r}] is not a tensor")
            flat[f"vision_backbone.{key}" if module == "vision_backbone" else key] = tensor
    return flat


def _load_timm_tower(path: Path, tower: nn.Module) -> dict[str, torch.Tensor]:
    """A timm ``.safetensors`` for one tower, converted for the built tower (pos_embed resampled to its grid)."""
    from timm.models.vision_transformer import checkpoint_filter_fn

    return checkpoint_filter_fn(_load_safetensors(path, "timm tower weights"), tower)


def _find_native_checkpoint(vlm_dir: Path) -> Path | None:
    """``checkpoints/latest-checkpoint.pt``, or the only ``.pt`` there (VLA-Adapter names it by step)."""
    folder = vlm_dir / "checkpoints"
    if not folder.is_dir():
        return None
    latest = folder / "latest-checkpoint.pt"
    if latest.is_file():
        return latest
    candidates = sorted(folder.glob("*.pt"))
    if len(candidates) > 1:
        raise CheckpointError(f"{folder} holds {len(candidates)} .pt files and no latest-checkpoint.pt: which one?")
    return candidates[0] if candidates else None


@dataclass
class _PrismaticVLM:
    """A Prismatic VLM directory, read: upstream-named tensors plus what the config and metadata need."""

    layout: str  # "hf" or "prismatic"
    tensors: dict[str, torch.Tensor]
    tower_normalization: dict[str, dict[str, list[float]]]  # config section -> {mean, std}
    tokenizer_json: str
    provenance: dict[str, Any]


def _read_prismatic(
    vlm_dir: Path,
    towers: tuple[nn.Module, nn.Module],
    *,
    dino: Path | None,
    siglip: Path | None,
    tokenizer: Path | None,
) -> _PrismaticVLM:
    """Read either published layout of ``prism-qwen25-extra-dinosiglip-224px+0_5b`` (REFERENCE §1.3)."""
    upstream_config = _read_json(vlm_dir / "config.json", "Prismatic config.json")
    tokenizer_path = tokenizer or vlm_dir / "tokenizer.json"
    tokenizer_json = _require_file(tokenizer_path, "tokenizer.json (pass --tokenizer)").read_text()
    provenance: dict[str, Any] = {
        "upstream_config": {
            k: upstream_config[k]
            for k in ("model", "timm_model_ids", "llm_backbone_id", "arch_specifier")
            if k in upstream_config
        }
    }
    native_pt = _find_native_checkpoint(vlm_dir)
    if native_pt is None:
        weights = vlm_dir / "model.safetensors"
        if dino or siglip:
            raise CheckpointError(f"{vlm_dir} is an HF-layout VLM with its own vision weights: drop --dino/--siglip")
        tensors = _load_safetensors(weights, "Prismatic HF-layout model.safetensors")
        processor = _read_json(vlm_dir / "preprocessor_config.json", "Prismatic preprocessor_config.json")
        try:
            # The processor re-applies these (bf16-rounded) values after init, so they are what the VLM saw.
            dino_norm, siglip_norm = processor["tvf_normalize_params"]
            normalization = {
                "featurizer": {"mean": list(dino_norm["mean"]), "std": list(dino_norm["std"])},
                "fused_featurizer": {"mean": list(siglip_norm["mean"]), "std": list(siglip_norm["std"])},
            }
        except (KeyError, ValueError, TypeError):
            raise CheckpointError(
                f"{vlm_dir / 'preprocessor_config.json'}: tvf_normalize_params must hold two {{mean, std}} entries"
            ) from None
        provenance.update(layout="hf", file=weights.name, sha256=file_sha256(weights))
        return _PrismaticVLM("hf", tensors, normalization, tokenizer_json, provenance)

    tensors = _load_weights_only_pt(native_pt)
    provenance.update(layout="prismatic", file=native_pt.name, sha256=file_sha256(native_pt))
    has_towers = any(k.startswith("vision_backbone.") for k in tensors)
    if has_towers and (dino or siglip):
        raise CheckpointError(f"{native_pt} already holds vision weights: drop --dino/--siglip")
    if not has_towers:
        if not (dino and siglip):
            raise CheckpointError(f"{native_pt} holds no vision weights: pass --dino and --siglip (timm files)")
        for tag, tower_file, tower in (("dino_featurizer", dino, towers[0]), ("siglip_featurizer", siglip, towers[1])):
            tensors.update({f"vision_backbone.{tag}.{k}": v for k, v in _load_timm_tower(tower_file, tower).items()})
            provenance[tag] = {"file": tower_file.name, "sha256": file_sha256(tower_file)}
    # Native Prismatic normalises DINO inputs with timm's exact ImageNet statistics.
    normalization = {"featurizer": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}}
    return _PrismaticVLM("prismatic", tensors, normalization, tokenizer_json, provenance)


def _merge_lora(
    adapter_dir: Path, tensors: dict[str, torch.Tensor], mapper: Callable[[str], str | None]
) -> tuple[int, dict[str, Any]]:
    """Merge a peft LoRA adapter (``adapter_config.json`` + ``adapter_model.safetensors``) into ``tensors``.

    W += (alpha / r) * B @ A for every adapted linear layer; module paths are mapped like the base weights.
    """
    adapter_config = _read_json(adapter_dir / "adapter_config.json", "LoRA adapter_config.json")
    if adapter_config.get("rank_pattern") or adapter_config.get("alpha_pattern"):
        raise CheckpointError(f"{adapter_dir}: per-module LoRA ranks (rank_pattern/alpha_pattern) are not supported")
    rank, alpha = int(adapter_config["r"]), float(adapter_config["lora_alpha"])
    scale = alpha / math.sqrt(rank) if adapter_config.get("use_rslora") else alpha / rank
    weights_path = adapter_dir / "adapter_model.safetensors"
    factors: dict[str, dict[str, torch.Tensor]] = {}
    for key, tensor in _load_safetensors(weights_path, "LoRA adapter_model.safetensors").items():
        match = re.match(r"^(?:base_model\.model\.)?(.+)\.lora_([AB])(?:\.[^.]+)?\.weight$", key)
        if match is None:
            raise CheckpointError(f"{weights_path}: {key!r} is not a LoRA A/B weight")
        factors.setdefault(match[1], {})[match[2]] = tensor
    for module_path, pair in factors.items():
        if set(pair) != {"A", "B"}:
            raise CheckpointError(f"{weights_path}: {module_path!r} has lora_{''.join(pair)} without its pair")
        target = mapper(module_path + ".weight")
        if target is None or target not in tensors:
            raise CheckpointError(f"{weights_path}: LoRA targets {module_path!r}, which has no base weight")
        base = tensors[target]
        delta = scale * (pair["B"].float() @ pair["A"].float())
        if delta.shape != base.shape:
            raise CheckpointError(
                f"{weights_path}: LoRA for {module_path!r} gives {list(delta.shape)}, the weight is {list(base.shape)}"
            )
        tensors[target] = (base.float() + delta).to(base.dtype)
    return len(factors), {"r": rank, "alpha": alpha, "modules": len(factors), "sha256": file_sha256(weights_path)}


def import_upstream(
    config_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    vlm: str | os.PathLike[str],
    da3: str | os.PathLike[str],
    dino: str | os.PathLike[str] | None = None,
    siglip: str | os.PathLike[str] | None = None,
    tokenizer: str | os.PathLike[str] | None = None,
    lora: str | os.PathLike[str] | None = None,
    heads: str | os.PathLike[str] | None = None,
    stats: str | os.PathLike[str] | None = None,
    dataset: str | None = None,
    seed: int = 0,
) -> ImportReport:
    """Assemble an OASIS checkpoint from local upstream files, strictly (any unknown or missing key fails).

    ``vlm`` is a Prismatic directory, HF/OpenVLA layout (``model.safetensors`` + ``preprocessor_config.json``
    + ``tokenizer.json``) or native (``checkpoints/latest-checkpoint.pt``; then ``dino`` and ``siglip`` name
    timm ``.safetensors`` files for the towers, and ``tokenizer`` a ``tokenizer.json``). ``da3`` is a
    DA3METRIC-LARGE directory or its ``model.safetensors``. ``lora`` names a peft adapter directory to merge.
    Heads come from ``heads`` (an OASIS checkpoint, whose normalisation, action space and cameras are kept
    too) or are random-initialised from ``seed``. ``stats`` (``dataset_statistics.json``) sets normalisation.
    """
    config = OasisConfig.from_yaml(config_path)
    # Fail on absent inputs before building the model (seconds and gigabytes at full size).
    if not Path(vlm).is_dir():
        raise FileNotFoundError(f"Prismatic VLM directory: no such directory: {vlm}")
    da3_path = Path(da3) / "model.safetensors" if Path(da3).is_dir() else Path(da3)
    _require_file(da3_path, "DA3METRIC-LARGE model.safetensors")
    template = build_random_model(config, seed) if heads is None else build_empty_model(config)
    expected = _expected_tensors(template)
    assembled: dict[str, torch.Tensor] = {}

    prismatic = _read_prismatic(
        Path(vlm),
        (template.vlm.featurizer, template.vlm.fused_featurizer),
        dino=Path(dino) if dino else None,
        siglip=Path(siglip) if siglip else None,
        tokenizer=Path(tokenizer) if tokenizer else None,
    )
    label = f"VLM ({prismatic.layout} layout, {Path(vlm).name})"
    sources = [_map_source(label, prismatic.tensors, map_prismatic_key, VLM_PREFIXES, expected, assembled)]
    provenance: dict[str, Any] = {"kind": "upstream-import", "vlm": prismatic.provenance}
    da3_tensors = _load_safetensors(da3_path, "DA3METRIC-LARGE model.safetensors")
    sources.append(_map_source(f"DA3 ({da3_path.name})", da3_tensors, map_da3_key, DA3_PREFIXES, expected, assembled))
    provenance["da3"] = {"file": da3_path.name, "sha256": file_sha256(da3_path)}
    for report in sources:
        report.raise_on_problems()
    lora_merged = 0
    if lora is not None:
        lora_merged, provenance["lora"] = _merge_lora(Path(lora), assembled, map_prismatic_key)

    head_names = [n for n in expected if not n.startswith(UPSTREAM_PREFIXES)]
    if heads is None:
        random_state = storable_state_dict(template)
        assembled.update({n: random_state[n] for n in head_names})
        heads_label = f"random-init (seed {seed})"
        provenance["heads"] = {"kind": "random-init", "seed": seed}
        normalization = Normalization.identity(config.heads.action_dim, config.heads.state_dim)
        action_space, cameras = default_action_space(), default_cameras(config)
    else:
        heads_path = Path(heads)
        heads_header = read_header(heads_path)
        heads_meta = _parse_metadata(heads_header.metadata, str(heads_path))
        absent = [n for n in head_names if n not in heads_header.tensors]
        if absent:
            raise CheckpointError(f"{heads_path} lacks {len(absent)} head tensors: {_few(absent)}")
        assembled.update(_read_tensors(heads_path, names=set(head_names)))
        heads_label = heads_path.name
        provenance["heads"] = {"file": heads_path.name, "sha256": file_sha256(heads_path), "train": heads_meta.train}
        normalization, action_space, cameras = heads_meta.normalization, heads_meta.action_space, heads_meta.cameras
    if stats is not None:
        normalization = Normalization.from_stats(_read_json(Path(stats), "dataset statistics"), dataset)
        provenance["stats"] = {"file": Path(stats).name, "dataset": dataset}

    config_dict = config.to_dict()
    for section, values in prismatic.tower_normalization.items():
        config_dict[section].update(values)
    metadata = _encode_metadata(
        OasisConfig.from_dict(config_dict),
        tokenizer_json=prismatic.tokenizer_json,
        normalization=normalization,
        action_space=action_space,
        cameras=cameras,
        train=provenance,
    )
    out_path = _write_checkpoint(out, assembled, metadata)
    return ImportReport(out=out_path, sources=sources, heads=heads_label, lora_merged=lora_merged)
