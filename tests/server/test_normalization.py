"""Quantile normalisation of state and actions (oasis_server.checkpoint.normalization)."""

from __future__ import annotations

import numpy as np
import pytest

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.normalization import Normalization


def stats_entry() -> dict:
    return {
        "action": {
            "q01": [-0.5, -1.0, 0.0, -0.2, -0.2, -0.2, 0.0],
            "q99": [0.5, 1.0, 2.0, 0.2, 0.2, 0.2, 1.0],
            "mask": [True] * 6 + [False],
            "mean": [0.0] * 7,
        },
        "proprio": {"q01": [0.0] * 7, "q99": [2.0] * 7, "mean": [1.0] * 7},
        "num_transitions": 10,
    }


def test_normalization_formulas_match_reference() -> None:
    norm = Normalization.from_stats({"libero_spatial_no_noops": stats_entry()}, dataset="libero_spatial")
    state = np.array([1.0, 0.0, 2.0, 3.0, -1.0, 0.5, 1.5], np.float32)
    expected_state = np.clip(2 * (state - 0.0) / (2.0 + 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(norm.normalize_state(state), expected_state, rtol=1e-6)
    assert norm.normalize_state(state).max() == 1.0 and norm.normalize_state(state).min() == -1.0

    actions = np.array([[-1.0, 0.0, 1.0, 2.0, 0.5, -0.5, 0.7]], np.float32)
    out = norm.unnormalize_actions(actions)
    q01, q99 = norm.action_q01, norm.action_q99
    raw = 0.5 * (actions + 1) * (q99 - q01 + 1e-8) + q01
    np.testing.assert_allclose(out[0, :6], raw[0, :6], rtol=1e-6)
    assert out[0, 3] == pytest.approx(0.4)  # a = 2 lands beyond q99 = 0.2: no clip
    assert out[0, 6] == pytest.approx(0.7)  # unmasked gripper passes through untouched
    assert out.dtype == np.float32 and out.shape == actions.shape


def test_normalization_json_round_trip_and_identity() -> None:
    norm = Normalization.from_stats(stats_entry())
    again = Normalization.from_json(norm.to_json())
    for name in ("action_q01", "action_q99", "action_mask", "state_q01", "state_q99"):
        np.testing.assert_array_equal(getattr(again, name), getattr(norm, name))
    identity = Normalization.identity(7, 7)
    actions = np.linspace(-3, 3, 14, dtype=np.float32).reshape(2, 7)
    np.testing.assert_array_equal(identity.unnormalize_actions(actions), actions)
    np.testing.assert_allclose(identity.normalize_state(np.full(7, 0.25, np.float32)), 0.25, rtol=1e-6)


def test_normalization_rejects_bad_stats() -> None:
    with pytest.raises(CheckpointError, match="2 datasets"):
        Normalization.from_stats({"a": stats_entry(), "b": stats_entry()})
    with pytest.raises(CheckpointError, match="no entry 'c'"):
        Normalization.from_stats({"a": stats_entry(), "b": stats_entry()}, dataset="c")
    bad = stats_entry()
    bad["action"]["q99"] = bad["action"]["q99"][:5]
    with pytest.raises(CheckpointError, match="lengths differ"):
        Normalization.from_stats(bad)
