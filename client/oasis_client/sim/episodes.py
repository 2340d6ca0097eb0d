"""Episodes on the mock in simulated time, through the loop ``oasis-robot run`` uses (:class:`EpisodeRunner`).

A policy runs in-process behind the stream interface the runner talks to (:class:`InProcessStream`): a frame is
answered at once, in no simulated time, and its chunk goes through the same :class:`ChunkExecutor` and safety layer
as a served policy's. The closed-loop evaluation, the two baselines (:mod:`~oasis_client.sim.scoring`) and the
demonstration recorder (:mod:`~oasis_client.sim.demonstrations`) all run here, so a fix to the loop is made once.

The scripted expert is such a policy too (:class:`ExpertPolicy`): it answers each frame with a one-step chunk, its
target for this tick, run in ``stream`` mode without a cross-fade, so each command is the expert's target clamped
by :class:`Safety`, as it was before this loop drove it. The zero-action policy never answers: the arm holds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from oasis_client import se3, wire
from oasis_client.clock import SimulatedClock
from oasis_client.executor import MODES, ChunkArrival, ChunkExecutor, Mode
from oasis_client.monitor import MonitorLimits
from oasis_client.report import EpisodeSummary
from oasis_client.runner import EpisodeRunner, TickRecord
from oasis_client.safety import Safety
from oasis_client.sim.robot import GRIPPER_HALF_CLOSED, MockRobot
from oasis_client.sim.scene import BLOCK_SIZE

__all__ = ["MODES", "ExpertPolicy", "ExpertStepper", "InProcessStream", "Mode", "Plan", "run_simulated", "zero_action"]

PUSH_HEIGHT_MAX = 2 * BLOCK_SIZE  # a closing or closed gripper below this is pushing
NO_TIME = wire.Timing(queue_ms=0.0, preprocess_ms=0.0, model_ms=0.0, postprocess_ms=0.0, server_ms=0.0)


class Plan(Protocol):
    """What a policy answers a frame with (``oasis_server.policy.PolicyOutput`` is one)."""

    targets: np.ndarray  # (H, 7) absolute base-frame poses + gripper
    actions: np.ndarray  # (H, 7)
    trajectory: np.ndarray  # (H, 6)


# (images by the policy's camera names, state, instruction) -> the chunk, or None for no answer
InProcessPolicy = Callable[[Mapping[str, Any], np.ndarray, str], Plan | None]


class InProcessStream:
    """A :class:`~oasis_client.runner.PolicyStream` over a policy in this process: each frame sent is answered at
    once, stamped as received at its capture time (inference takes no simulated time)."""

    connected = True

    def __init__(self, policy: InProcessPolicy) -> None:
        self.policy = policy
        self._episode = 0
        self._instruction = ""
        self._seq = 0
        self._answer: ChunkArrival | None = None

    def reset(self, instruction: str, episode: str | None = None, timeout_s: float = 5.0) -> int:
        self._episode += 1
        self._instruction = instruction
        self._answer = None
        return self._episode

    def send(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> int:
        seq, self._seq = self._seq, self._seq + 1
        if instruction is not None:
            self._instruction = instruction
        plan = self.policy(images, np.asarray(state), self._instruction)
        if plan is not None:
            captured = 0.0 if t is None else t
            chunk = wire.Chunk(
                seq=seq,
                t=captured,
                epoch=self._episode,
                actions=plan.actions,
                trajectory=plan.trajectory,
                targets=plan.targets,
                timing=NO_TIME,
                dropped=0,
                # a plan may carry the server's figures, as a served chunk does (the evaluation's do)
                consistency=getattr(plan, "consistency", None),
            )
            self._answer = ChunkArrival(chunk, received_at=captured, episode=self._episode)
        return seq

    def get_chunk(self, timeout_s: float | None = None) -> ChunkArrival | None:
        answer, self._answer = self._answer, None
        return answer


def zero_action(images: Mapping[str, Any], state: np.ndarray, instruction: str) -> None:
    """The floor any real policy must beat: it never answers, so the executor holds the arm at home."""
    return None


class _OneStep:
    def __init__(self, target: np.ndarray, gripper: float) -> None:
        self.targets = np.concatenate([se3.matrix_to_pose(target), [gripper]])[None, :]
        self.actions = np.zeros((1, 7))
        self.trajectory = np.zeros((1, 6))


class ExpertPolicy:
    """The mock's scripted expert as a policy: a one-step chunk, its target for this tick (run it with
    ``chunk_size=1``, no cross-fade). It reads the robot's privileged scene, not the frame.

    With a ``perturbation`` or ``hover`` offset (the recorder's, see :mod:`~oasis_client.sim.demonstrations`) the arm
    is sent the expert's target plus those offsets. ``recording``: every frame answered is kept in :attr:`ticks` as
    (images, state, the expert's own command as ``[x, y, z, rx, ry, rz, gripper]``, before offsets and safety).
    """

    def __init__(
        self,
        robot: MockRobot,
        perturbation: Any | None = None,
        hover: Any | None = None,
        recording: bool = False,
    ) -> None:
        self.robot = robot
        self.perturbation = perturbation
        self.hover = hover
        self.recording = recording
        self.ticks: list[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]] = []
        self._previous: np.ndarray | None = None  # the expert's previous command position

    def __call__(self, images: Mapping[str, Any], state: np.ndarray, instruction: str) -> Plan:
        robot = self.robot
        target, gripper = robot.expert_target(robot.get_observation(render=False))
        if self.recording:
            action = np.concatenate([se3.matrix_to_pose(target), [gripper]]).astype(np.float32)
            self.ticks.append((dict(images), state, action))
        moved = np.zeros(3) if self._previous is None else target[:3, 3] - self._previous
        self._previous = target[:3, 3].copy()
        target = target.copy()
        if self.perturbation is not None:
            # Not while pushing (closed fingers at block height): the expert never re-aims a push, so an
            # offset there only spoils the episode.
            travelling = float(np.linalg.norm(moved)) > 1e-3
            travelling = travelling and not (gripper >= GRIPPER_HALF_CLOSED and target[2, 3] < PUSH_HEIGHT_MAX)
            target[:3, 3] += self.perturbation.step(travelling)
        if self.hover is not None:
            descending = moved[2] < -1e-6
            pushing = gripper >= GRIPPER_HALF_CLOSED and robot.scene.held is None  # pushes run along y
            keep = np.array([descending, descending and not pushing, False])
            target[:3, 3] += self.hover.step(robot.expert_hovering, keep)
        return _OneStep(target, gripper)


class ExpertStepper:
    """The scripted expert one clamped command at a time, outside an episode: for the research tools that stop it
    at a state of their own (``train/mock_recipe``). Episodes go through :func:`run_expert`."""

    def __init__(self, robot: MockRobot) -> None:
        self.robot = robot
        self.safety = Safety(robot.config.safety)

    def step(self) -> None:
        """Send the expert's target for the robot's current state, clamped (the mock advances one period)."""
        obs = self.robot.get_observation(render=False)
        target, gripper = self.robot.expert_target(obs)
        pose, safe_gripper, _ = self.safety.clamp(target, gripper, obs.pose, obs.gripper)
        self.robot.send_target(pose, safe_gripper)


def run_simulated(
    robot: MockRobot,
    policy: InProcessPolicy,
    instruction: str,
    *,
    mode: Mode = "stream",
    chunk_size: int = 8,
    cameras: Sequence[str] = (),
    crossfade_steps: int = 2,
    success_ticks: int = 1,
    monitor: MonitorLimits | None = None,
    on_tick: Callable[[TickRecord], None] | None = None,
) -> EpisodeSummary:
    """One episode of ``policy`` on ``robot`` (already reset to ``instruction``'s task) in simulated time.

    ``cameras``: the robot cameras the policy is sent (none: the frame carries the state only and nothing is
    rendered). The episode ends once the task has been seen done on ``success_ticks`` ticks, or at the mock's
    ``episode_steps``. ``monitor``: the consistency monitor's limits (None: off), read from the plans' figures.
    ``on_tick``: called with each tick's record, as the runner's.
    """
    clock = SimulatedClock(robot.config.control_hz)
    safety = Safety(robot.config.safety, chunk_size=chunk_size)
    executor = ChunkExecutor(
        clock.hz, mode=mode, safety=safety, chunk_size=chunk_size, crossfade_steps=crossfade_steps, monitor=monitor
    )
    observation_clock, robot.clock = robot.clock, clock.now
    try:
        runner = EpisodeRunner(
            robot,
            InProcessStream(policy),
            executor,
            instruction,
            cameras={name: name for name in cameras},
            simulated=True,
            clock=clock,
            success_ticks=success_ticks,
            on_tick=on_tick,
        )
        return runner.run()
    finally:
        robot.clock = observation_clock


def run_expert(
    robot: MockRobot,
    instruction: str,
    expert: ExpertPolicy | None = None,
    cameras: Sequence[str] = (),
    success_ticks: int = 1,
) -> EpisodeSummary:
    """The scripted expert's episode (``expert``: one with offsets or recording; default a plain one)."""
    return run_simulated(
        robot,
        expert or ExpertPolicy(robot),
        instruction,
        chunk_size=1,
        cameras=cameras,
        crossfade_steps=0,
        success_ticks=success_ticks,
    )
