"""``oasis-robot run --record DIR``: every control tick of an episode into a LeRobot v3 dataset, with what the
policy said behind it.

A tick becomes one frame (the writer of ``oasis-robot record``, so ``oasis-train --dataset`` reads a rollout as it
reads demonstrations): the camera images and measured state of the tick, and as ``action`` the absolute pose and
gripper sent (at a hold: where the arm was, since it stays there). The ``rollout.*`` columns say where the command
came from: the chunk (its seq, the step taken, its actions, camera-frame trajectory and absolute targets, its
latency and consistency figures) or the hold and its reason. Each episode's row in meta/episodes carries the
success label (the operator's, or the mock's judgement), how it stopped and its counts; info.json's
``oasis.recording`` names the checkpoint (sha256) and the robot config the rollouts ran with.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from oasis_client import se3, wire
from oasis_client.executor import ChunkArrival, Command
from oasis_client.lerobot_writer import DatasetSummary, DatasetWriter, Feature
from oasis_client.monitor import MonitorLimits
from oasis_client.report import EpisodeSummary
from oasis_client.robots.base import RobotConfig, RobotObservation
from oasis_client.runner import TickRecord

CONSISTENCY_NAMES = ["position_mean_m", "rotation_mean_rad", "previous_m"]
KEPT_CHUNKS = 16  # a command blends at most the last two or three chunks; older ones are never looked up again


def rollout_features(chunk_size: int, action_dim: int) -> dict[str, Feature]:
    """The per-tick columns of a recorded rollout, for the served model's chunk shape."""
    return {
        "rollout.commanded": Feature("bool", (1,)),  # False: the arm held this tick
        "rollout.hold_reason": Feature("string", (1,)),  # "" while commanding
        "rollout.chunk_seq": Feature("int64", (1,)),  # the newest chunk behind the command; -1 at a hold
        "rollout.chunk_step": Feature("int64", (1,)),  # its step taken; -1 at a hold
        "rollout.speed": Feature("float32", (1,)),  # share of the clamp's step (below 1: the monitor slowed it)
        "rollout.latency_ms": Feature("float32", (1,)),  # that chunk: frame capture -> arrival; NaN at a hold
        "rollout.chunk_age_ms": Feature("float32", (1,)),  # that chunk: frame capture -> this tick; NaN at a hold
        "rollout.chunk_actions": Feature("float32", (chunk_size, action_dim)),  # NaN at a hold
        "rollout.chunk_trajectory": Feature("float32", (chunk_size, 6)),  # camera-frame poses; NaN at a hold
        "rollout.chunk_targets": Feature("float32", (chunk_size, 7)),  # base-frame poses + gripper; NaN at a hold
        "rollout.consistency": Feature("float32", (3,), CONSISTENCY_NAMES),  # NaN where the server sent none
        "rollout.time_s": Feature("float32", (1,)),  # the tick's time since the episode's first tick
    }


def provenance(
    client: str, hello: wire.ServerHello, config: RobotConfig, mode: str, monitor: MonitorLimits | None
) -> dict[str, Any]:
    """info.json's ``oasis.recording``: what the rollouts ran with, so a result traces back to it."""
    return {
        "source": "oasis-robot run",
        "client": client,
        "server": hello.server,
        "model": {key: hello.model.get(key) for key in ("name", "sha256", "params")},
        "mode": mode,
        "robot_config": dataclasses.asdict(config),  # as loaded: cameras, safety, monitor, home
        "monitor": None if monitor is None else monitor.describe(),
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


class RolloutRecorder:
    """Collects an episode tick by tick (:meth:`on_tick`, the runner's callback) and saves or discards it."""

    def __init__(
        self,
        root: str | Path,
        config: RobotConfig,
        chunk_size: int,
        action_dim: int,
        recording: Mapping[str, Any],
    ) -> None:
        self.chunk_size, self.action_dim = chunk_size, action_dim
        self.writer = DatasetWriter(
            root,
            fps=max(1, round(config.control_hz)),
            cameras=config.cameras,
            robot_type=config.robot,
            robot_settings=config.adapter,
            recording=dict(recording),
            features=rollout_features(chunk_size, action_dim),
        )
        self._sizes = {cam.name: (cam.height, cam.width) for cam in config.cameras}
        self._chunks: dict[int, ChunkArrival] = {}
        self._first_tick_at: float | None = None
        self.ticks = 0  # of the episode being recorded

    def on_tick(self, record: TickRecord) -> None:
        """One tick: the frame and what was sent, with the chunk behind it."""
        obs = record.observation
        for chunk in record.accepted:
            self._chunks[chunk.seq] = chunk
        while len(self._chunks) > KEPT_CHUNKS:
            del self._chunks[next(iter(self._chunks))]
        if self._first_tick_at is None:
            self._first_tick_at = record.time
        self.writer.add_frame(
            {name: self._fit(name, image) for name, image in obs.images.items()},
            obs.state,
            self._action(record, obs),
            extra=self._extra(record, record.time - self._first_tick_at),
            task=record.instruction,
        )
        self.ticks += 1

    def _fit(self, name: str, image: np.ndarray) -> np.ndarray:
        """A camera's frame at its config's size (its intrinsics' size, the dataset's feature shape): a driver
        delivers what it delivers, and the server resizes what it is sent anyway."""
        size = self._sizes.get(name)
        if size is None or image.shape[:2] == size:
            return image
        from oasis_client.cameras import resize  # OpenCV: the record extra, as the writer's PNG encoding

        return resize(image, size[1], size[0])

    def _action(self, record: TickRecord, obs: RobotObservation) -> np.ndarray:
        if isinstance(record.outcome, Command):
            pose, gripper = record.outcome.pose, record.outcome.gripper
        else:
            pose, gripper = obs.pose, obs.gripper
        return np.concatenate([se3.matrix_to_pose(np.asarray(pose)), [gripper]]).astype(np.float32)

    def _extra(self, record: TickRecord, since_start_s: float) -> dict[str, Any]:
        nan = math.nan
        outcome = record.outcome
        commanded = isinstance(outcome, Command)
        arrival = self._chunks.get(outcome.seq) if commanded and outcome.contributions else None
        extra: dict[str, Any] = {
            "rollout.commanded": commanded,
            "rollout.hold_reason": "" if commanded else outcome.reason,
            "rollout.chunk_seq": outcome.seq if arrival is not None else -1,
            "rollout.chunk_step": outcome.contributions[-1].step if arrival is not None else -1,
            "rollout.speed": outcome.speed if commanded else 0.0,
            "rollout.latency_ms": nan,
            "rollout.chunk_age_ms": nan,
            "rollout.chunk_actions": np.full((self.chunk_size, self.action_dim), nan),
            "rollout.chunk_trajectory": np.full((self.chunk_size, 6), nan),
            "rollout.chunk_targets": np.full((self.chunk_size, 7), nan),
            "rollout.consistency": np.full(3, nan),
            "rollout.time_s": since_start_s,
        }
        if arrival is not None:
            chunk = arrival.chunk
            extra["rollout.latency_ms"] = (arrival.received_at - chunk.t) * 1e3
            extra["rollout.chunk_age_ms"] = (record.time - chunk.t) * 1e3
            for key, value in (
                ("actions", chunk.actions),
                ("trajectory", chunk.trajectory),
                ("targets", chunk.targets),
            ):
                if np.shape(value) == extra[f"rollout.chunk_{key}"].shape:
                    extra[f"rollout.chunk_{key}"] = value
            c = chunk.consistency
            if c is not None:
                previous = nan if c.previous_m is None else c.previous_m
                extra["rollout.consistency"] = np.array([c.position_mean_m, c.rotation_mean_rad, previous])
        return extra

    def save_episode(self, summary: EpisodeSummary) -> int | None:
        """Write the episode with its label and counts; None when it had no tick (nothing to keep)."""
        if self.ticks == 0:
            self._restart()
            return None
        index = self.writer.save_episode(
            summary.instruction,  # each frame names the instruction it ran under; this one is the last
            extra={
                "success": summary.success,  # None: nobody judged it
                "stopped": summary.stopped,
                "labelled": summary.stopped.startswith("operator"),
                "steps": summary.steps,
                "holds": summary.holds,
                "hold_ticks": summary.hold_ticks,
            },
        )
        self._restart()
        return index

    def discard_episode(self) -> None:
        """Drop the episode's ticks (the operator's retry)."""
        self.writer.discard_episode()
        self._restart()

    def _restart(self) -> None:
        self._chunks.clear()
        self._first_tick_at = None
        self.ticks = 0

    def finish(self) -> DatasetSummary | None:
        """Write the dataset's metadata; None when no episode was saved (the directory then holds no dataset)."""
        return self.writer.close()
