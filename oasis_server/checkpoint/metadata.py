"""A checkpoint's string metadata: the ``oasis.*`` fields, their encoding, and the validation of each.

Everything a server needs besides the tensors: ``oasis.format``, ``oasis.config``, ``oasis.normalization``,
``oasis.action_space``, ``oasis.cameras``, ``oasis.tokenizer`` and ``oasis.train`` (provenance); optionally
``oasis.monitor``, the consistency monitor's thresholds (``oasis-ckpt calibrate-monitor``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.model.config import OasisConfig
from oasis_server.tokenizer import tokenizer_from_json

FORMAT_VERSION = "1"

META_FORMAT = "oasis.format"
META_CONFIG = "oasis.config"
META_NORMALIZATION = "oasis.normalization"
META_ACTION_SPACE = "oasis.action_space"
META_CAMERAS = "oasis.cameras"
META_TOKENIZER = "oasis.tokenizer"
META_TRAIN = "oasis.train"
META_MONITOR = "oasis.monitor"  # optional: absent in checkpoints nobody calibrated
MONITOR_SIGNALS = ("position_mean_m",)  # the wire.Consistency figures a threshold may be set on
_JSON_FIELDS = (META_CONFIG, META_NORMALIZATION, META_ACTION_SPACE, META_CAMERAS, META_TRAIN)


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


def _validate_monitor(monitor: Any) -> dict[str, Any]:
    """The consistency monitor's calibration: a signal, its thresholds and how they were found."""
    key_name = META_MONITOR
    if not isinstance(monitor, dict):
        raise CheckpointError(f"{key_name} must be a JSON object, found {type(monitor).__name__}")
    if monitor.get("signal") not in MONITOR_SIGNALS:
        raise CheckpointError(
            f"{key_name}.signal must be one of {list(MONITOR_SIGNALS)}, found {monitor.get('signal')!r}"
        )

    def number(key: str, low: float, high: float = math.inf) -> float:
        value = monitor.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
            raise CheckpointError(f"{key_name}.{key} must be a number in [{low}, {high}], found {value!r}")
        return float(value)

    slow, hold = number("slow_above", 0.0), number("hold_above", 0.0)
    if slow > hold:
        raise CheckpointError(f"{key_name}.slow_above {slow} must not exceed {key_name}.hold_above {hold}")
    number("slow_quantile", 0.0, 1.0)
    number("hold_quantile", 0.0, 1.0)
    if "jump_above" in monitor:  # absent in calibrations from before the jump check
        number("jump_above", 0.0)
        number("jump_quantile", 0.0, 1.0)
    number("right_within_m", 0.0)
    for key in ("frames", "frames_right"):
        value = monitor.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise CheckpointError(f"{key_name}.{key} must be a count (an integer >= 0), found {value!r}")
    if monitor["frames_right"] > monitor["frames"]:
        raise CheckpointError(f"{key_name}.frames_right {monitor['frames_right']} exceeds {key_name}.frames")
    episodes = monitor.get("episodes")
    if not (isinstance(episodes, list) and all(isinstance(e, int) and not isinstance(e, bool) for e in episodes)):
        raise CheckpointError(f"{key_name}.episodes must be a list of episode indices, found {episodes!r}")
    dataset = monitor.get("dataset")
    if not isinstance(dataset, str) or not dataset or "/" in dataset or "\\" in dataset:
        raise CheckpointError(f"{key_name}.dataset must be a dataset directory's name (no path), found {dataset!r}")
    return monitor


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
    monitor: dict[str, Any] = field(default_factory=dict)  # oasis.monitor; empty when not calibrated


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
    monitor: dict[str, Any] = {}
    if META_MONITOR in metadata:
        try:
            monitor = _validate_monitor(json.loads(metadata[META_MONITOR]))
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{where}: metadata field {META_MONITOR!r} is not valid JSON ({exc})") from None
        except CheckpointError as exc:
            raise CheckpointError(f"{where}: {exc}") from None
    return CheckpointMeta(
        config=config,
        normalization=normalization,
        action_space=_validate_action_space(parsed[META_ACTION_SPACE]),
        cameras=_validate_cameras(parsed[META_CAMERAS], config),
        tokenizer_json=tokenizer_json,
        train=parsed[META_TRAIN],
        tokenizer_vocab=max(tokenizer.get_vocab(with_added_tokens=True).values()) + 1,
        monitor=monitor,
    )
