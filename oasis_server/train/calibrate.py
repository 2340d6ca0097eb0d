"""``oasis-ckpt calibrate-monitor``: the consistency monitor's thresholds, from held-out demonstrations.

Split-conformal: the policy runs on every frame of held-out episodes; the frames it was right on (its targets'
mean position error against the demonstration's within ``right_within_m``) give the scores, the chunk's
``position_mean_m`` gap between the trajectory head and the actions (:mod:`oasis_server.consistency`), and each
threshold is the finite-sample-corrected quantile of those scores: the ``ceil((n + 1) q)``-th smallest of n. On a
new frame like those, a policy that is right passes ``slow_above`` with probability at most 1 - q (frames of one
episode are not independent, so read that as a guide, not a guarantee).

``jump_above`` is a quantile (``jump_quantile``, 0.999: the jump is the backstop for what the heads miss, and the
policy re-plans in closed loop more often than on demonstrations) of every held-out frame's jump: how far its
chunk's targets lie from the previous frame's chunk over the steps both cover (``consistency.previous_gap``, as the
server reports ``previous_m``). All frames, not the right ones: the scenes are unchanged, and on them the policy
changes its mind by this much whether or not it is right; a jump past it says that what the policy sees changed
under it.

A frame's demonstrated targets are the trainer's (:mod:`oasis_server.train.dataset`): its relative actions, built
from the checkpoint's ``pose_source``, composed with the frame's state in the checkpoint's action frame exactly as
the Policy composes its own; step h is the pose h ticks on (clamped at the episode's end).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from oasis_client import se3
from oasis_server.checkpoint.format import write_monitor
from oasis_server.checkpoint.header import read_header
from oasis_server.checkpoint.metadata import _parse_metadata
from oasis_server.consistency import consistency, previous_gap
from oasis_server.policy import Observation, Policy
from oasis_server.train.dataset import DemonstrationDataset

SIGNAL = "position_mean_m"
_EPS = 1e-9  # (n + 1) q computed in floats can land a hair above an integer it equals


def parse_episodes(text: str) -> list[int]:
    """ "0-9,15,20-24" -> [0, .., 9, 15, 20, .., 24]; ValueError naming what is wrong."""
    episodes: set[int] = set()
    for part in text.split(","):
        low, _, high = part.strip().partition("-")
        try:
            first, last = int(low), int(high or low)
        except ValueError:
            raise ValueError(f"--episodes takes indices and ranges like 0-9,15, got {text!r}") from None
        if first < 0 or last < first:
            raise ValueError(f"--episodes: {part.strip()!r} is not an ascending range of indices >= 0")
        episodes.update(range(first, last + 1))
    return sorted(episodes)


def minimum_frames(quantile: float) -> int:
    """The fewest scores whose corrected ``quantile`` exists: n with ceil((n + 1) q) <= n, i.e. n >= q / (1 - q)."""
    return max(1, math.ceil(quantile / (1.0 - quantile) - _EPS))


def conformal_quantile(scores: np.ndarray, quantile: float) -> float:
    """The ceil((n + 1) q)-th smallest of the n scores; ValueError when n is too small for it."""
    n = len(scores)
    rank = math.ceil((n + 1) * quantile - _EPS)
    if rank > n:
        raise ValueError(f"the {quantile:g} quantile needs at least {minimum_frames(quantile)} scores, got {n}")
    return float(np.sort(scores)[max(rank, 1) - 1])


@dataclass
class Calibration:
    """What a calibration found: the ``oasis.monitor`` record and the per-frame figures behind it."""

    monitor: dict[str, Any]
    errors_m: np.ndarray  # (N,) mean position error of the policy's targets against the demonstration's
    scores: np.ndarray  # (N,) position_mean_m of each frame's chunk
    right: np.ndarray  # (N,) bool: errors_m <= right_within_m
    jumps: np.ndarray  # (N,) each frame's chunk against the previous frame's (previous_m); NaN on first frames
    note: str  # which episodes were used and why

    def summary(self) -> str:
        m = self.monitor
        right = self.scores[self.right]
        return "\n".join(
            [
                self.note,
                f"frames {m['frames']}: right within {m['right_within_m']:g} m on {m['frames_right']} "
                f"({m['frames_right'] / m['frames']:.1%}); target error mean {self.errors_m.mean():.4f} m, "
                f"median {np.median(self.errors_m):.4f} m",
                f"{SIGNAL} on the right frames: median {np.median(right):.4f} m, max {right.max():.4f} m; "
                f"on all frames: median {np.median(self.scores):.4f} m, max {self.scores.max():.4f} m",
                f"slow_above {m['slow_above']:.4f} m (quantile {m['slow_quantile']:g}), "
                f"hold_above {m['hold_above']:.4f} m (quantile {m['hold_quantile']:g}); "
                f"{np.mean(self.scores > m['slow_above']):.1%} of all frames above slow, "
                f"{np.mean(self.scores > m['hold_above']):.1%} above hold",
                f"jump_above {m['jump_above']:.4f} m (quantile {m['jump_quantile']:g} of the jumps from the previous "
                f"frame's chunk, {int(np.isfinite(self.jumps).sum())} frames; median {np.nanmedian(self.jumps):.4f} m)",
            ]
        )


def chunk_jumps(targets: np.ndarray, episode: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(N,) how far each frame's chunk (``targets`` (N, H, 3)) lies from the previous frame's of its episode over the
    steps both cover (a frame one control step on); NaN where there is none to compare."""
    jumps = np.full(len(targets), np.nan)
    for i in range(1, len(targets)):
        if episode[i] == episode[i - 1]:
            gap, _ = previous_gap(targets[i - 1], targets[i], int(frame[i] - frame[i - 1]))
            jumps[i] = np.nan if gap is None else gap
    return jumps


def demonstrated_positions(data: DemonstrationDataset, rows: np.ndarray, frame: se3.Frame) -> np.ndarray:
    """(B, H, 3) target positions the trainer taught at ``rows``: their relative actions composed with their states
    in ``frame``, as the Policy composes its own (step h: the pose h ticks on, per the dataset's pose_source)."""
    start = se3.pose_to_matrix(data.states[rows, :6])
    return se3.apply_actions(start, data.actions[rows, :, :6].astype(np.float64), frame=frame)[..., :3, 3]


def held_out_episodes(
    episodes: Sequence[Mapping[str, Any]], train: Mapping[str, Any], selected: Sequence[int] | None, where: str
) -> tuple[list[int], str]:
    """The episode indices to calibrate on, and a line saying which and why.

    Default: those whose scene seed lies outside the seeds the checkpoint trained on (``oasis.train``'s
    ``dataset_seeds``, [lowest, highest]); where either side records no seeds, ``selected`` must say.
    """
    seeds = {int(e["episode_index"]): e.get("seed") for e in episodes}
    trained = train.get("dataset_seeds")
    trained_range = (int(trained[0]), int(trained[1])) if isinstance(trained, list) and len(trained) == 2 else None

    def seen(index: int) -> bool:
        seed = seeds[index]
        return trained_range is not None and seed is not None and trained_range[0] <= seed <= trained_range[1]

    if selected is not None:
        missing = sorted(set(selected) - set(seeds))
        if missing:
            raise ValueError(f"{where}: --episodes names episodes it does not have: {_few(missing)}")
        chosen = sorted(set(selected))
        note = f"episodes {_few(chosen)} of {Path(where).name} (--episodes)"
        overlap = [i for i in chosen if seen(i)]
        if overlap and trained_range is not None:
            print(
                f"warning: episodes {_few(overlap)} have scene seeds the checkpoint trained on "
                f"({trained_range[0]}..{trained_range[1]}): thresholds from them come out lower than "
                "unseen scenes give",
                file=sys.stderr,
            )
        return chosen, note
    if trained_range is None:
        raise ValueError(
            "the checkpoint's oasis.train records no dataset_seeds, so which episodes it did not train on is "
            "unknown: pass --episodes"
        )
    if any(seed is None for seed in seeds.values()):
        raise ValueError(
            f"{where}: its episodes record no scene seed, so none is known to be held out: pass --episodes"
        )
    chosen = sorted(i for i in seeds if not seen(i))
    if not chosen:
        raise ValueError(
            f"{where}: every episode's scene seed is one the checkpoint trained on ({trained_range[0]}.."
            f"{trained_range[1]}): record held-out demonstrations on other seeds, or pass --episodes"
        )
    used = [seeds[i] for i in chosen]
    note = (
        f"held-out episodes {_few(chosen)} of {Path(where).name} ({len(chosen)} of {len(seeds)}; scene seeds "
        f"{min(used)}..{max(used)}, outside the training's {trained_range[0]}..{trained_range[1]})"
    )
    return chosen, note


def _few(indices: Sequence[int]) -> str:
    from oasis_server.checkpoint.inspect import _ranges

    return _ranges(list(indices))


def calibrate(
    ckpt: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    *,
    episodes: Sequence[int] | None = None,
    right_within_m: float = 0.02,
    slow_quantile: float = 0.95,
    hold_quantile: float = 0.995,
    jump_quantile: float = 0.999,
    camera_map: Mapping[str, str] | None = None,
    device: str = "auto",
    dtype: str = "auto",
    batch_size: int = 32,
    progress: bool = True,
) -> Calibration:
    """Thresholds for ``ckpt``'s consistency monitor from ``dataset``'s held-out episodes (see the module)."""
    if not 0.0 < slow_quantile <= hold_quantile < 1.0:
        raise ValueError(
            f"quantiles must satisfy 0 < --slow-quantile <= --hold-quantile < 1, got {slow_quantile}, {hold_quantile}"
        )
    if not 0.0 < jump_quantile < 1.0:
        raise ValueError(f"--jump-quantile must lie in (0, 1), got {jump_quantile}")
    if not right_within_m > 0.0:
        raise ValueError(f"--right-within-m must be positive, got {right_within_m}")
    if batch_size < 1:
        raise ValueError(f"--batch-size must be at least 1, got {batch_size}")
    meta = _parse_metadata(read_header(ckpt).metadata, str(ckpt))
    config, cameras = meta.config, meta.cameras
    camera_map = dict(camera_map or {})
    strangers = sorted(set(camera_map) - set(config.cameras))
    if strangers:
        raise ValueError(f"--camera-map names {strangers}, which are not cameras of the model ({config.cameras})")
    dataset_cameras = [camera_map.get(name, name) for name in config.cameras]
    base_from_camera = np.asarray(cameras["extrinsics"][config.trajectory_frame], dtype=np.float64)
    options: dict[str, Any] = {
        "cameras": dataset_cameras,
        "trajectory_camera": camera_map.get(config.trajectory_frame, config.trajectory_frame),
        "extrinsic": base_from_camera,  # the checkpoint's: the dataset need not record one
        "action_frame": meta.action_space["frame"],
        "chunk_size": config.heads.chunk_size,
        "pose_source": meta.train.get("pose_source", "state"),
    }
    numbers = DemonstrationDataset(dataset, load_images=False, **options)
    chosen, note = held_out_episodes(numbers.episodes, meta.train, episodes, str(dataset))
    data = DemonstrationDataset(dataset, episodes=chosen, **options)

    policy = Policy.from_checkpoint(ckpt, device=device, dtype=dtype, max_batch=batch_size)
    frame = policy.action_space["frame"]
    n = len(data)
    errors, scores = np.empty(n), np.empty(n)
    targets = np.empty((n, config.heads.chunk_size, 3))
    with tqdm(total=n, desc="calibrate", unit="frame", leave=False, disable=None if progress else True) as bar:
        for start in range(0, n, batch_size):
            rows = range(start, min(start + batch_size, n))
            batch = [
                Observation(
                    images={m: data.images[d][i] for m, d in zip(config.cameras, dataset_cameras)},
                    state=data.states[i].astype(np.float32),
                    instruction=data.instruction(i),
                )
                for i in rows
            ]
            outputs = policy.infer(batch)
            demonstrated = demonstrated_positions(data, np.asarray(rows), frame)
            for j, (i, out) in enumerate(zip(rows, outputs)):
                errors[i] = np.linalg.norm(out.targets[:, :3] - demonstrated[j], axis=-1).mean()
                scores[i] = getattr(consistency(out.trajectory, out.targets, base_from_camera), SIGNAL)
                targets[i] = out.targets[:, :3]
            bar.update(len(batch))
    jumps = chunk_jumps(targets, data.episode_index, data.frame_index)

    right = errors <= right_within_m
    right_scores = scores[right]
    need = minimum_frames(hold_quantile)
    if len(right_scores) < need:
        raise ValueError(
            f"only {len(right_scores)} of {n} frames ({note}) were right within {right_within_m:g} m; the "
            f"{hold_quantile:g} quantile needs at least {need}: use more held-out episodes, a larger "
            "--right-within-m or a lower --hold-quantile"
        )
    compared = jumps[np.isfinite(jumps)]
    if len(compared) < minimum_frames(jump_quantile):
        raise ValueError(
            f"only {len(compared)} frames ({note}) follow another of their episode; the {jump_quantile:g} quantile of "
            f"the jumps needs at least {minimum_frames(jump_quantile)}: use more held-out episodes"
        )
    monitor = {
        "signal": SIGNAL,
        "slow_above": conformal_quantile(right_scores, slow_quantile),
        "hold_above": conformal_quantile(right_scores, hold_quantile),
        "slow_quantile": slow_quantile,
        "hold_quantile": hold_quantile,
        "jump_above": conformal_quantile(compared, jump_quantile),
        "jump_quantile": jump_quantile,
        "right_within_m": right_within_m,
        "frames": n,
        "frames_right": int(right.sum()),
        "episodes": chosen,
        "dataset": Path(dataset).resolve().name,  # a name, never a path of this machine
    }
    return Calibration(monitor=monitor, errors_m=errors, scores=scores, right=right, jumps=jumps, note=note)


def calibrate_monitor(
    ckpt: str | os.PathLike[str], dataset: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, **kw: Any
) -> tuple[Path, Calibration]:
    """:func:`calibrate`, then the thresholds written into the checkpoint (``out``, default in place)."""
    calibration = calibrate(ckpt, dataset, **kw)
    return write_monitor(ckpt, calibration.monitor, out), calibration
