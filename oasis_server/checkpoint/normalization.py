"""Quantile normalisation of state (in) and actions (out), stored as ``oasis.normalization``."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from oasis_client import se3
from oasis_server.checkpoint.errors import CheckpointError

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
