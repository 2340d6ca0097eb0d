"""ChunkExecutor on a fake clock: indexing, skipping, cross-fade, sync, ensemble, holds, rejected chunks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from oasis_client import se3, wire
from oasis_client.executor import ChunkArrival, ChunkExecutor, Command, Contribution, Hold
from oasis_client.robots.base import RobotConfig
from oasis_client.safety import Safety, SafetyConfig
from oasis_client.sim.robot import MockRobot

HZ = 20.0
DT = 1.0 / HZ
DOWN = np.array([math.pi, 0.0, 0.0])  # EE z axis pointing down
START = np.array([0.5, 0.0, 0.3])
HOME = se3.pose_to_matrix(np.concatenate([START, DOWN]))
CONFIG = SafetyConfig(
    max_step_translation_m=0.02,
    max_step_rotation_rad=0.15,
    workspace_min=[0.0, -0.5, 0.0],
    workspace_max=[1.0, 0.5, 1.0],
    gripper_debounce_ticks=1,
    watchdog_s=0.5,
)


def arrival(seq: int, episode: int, t: float, targets, actions, trajectory, received_at: float) -> ChunkArrival:
    """A chunk message as the stream client hands it over: arrived at ``received_at`` in client episode ``episode``."""
    timing = wire.Timing(queue_ms=0.0, preprocess_ms=0.0, model_ms=0.0, postprocess_ms=0.0, server_ms=0.0)
    message = wire.Chunk(seq, t, episode, np.asarray(actions), np.asarray(trajectory), np.asarray(targets), timing, 0)
    return ChunkArrival(message, received_at, episode)


def make_chunk(
    seq: int,
    t: float,
    *,
    origin=START,
    velocity=(0.01, 0.0, 0.0),
    start_step: int = 1,
    epoch: int = 0,
    gripper: float = 0.0,
    yaw_per_step: float = 0.0,
) -> ChunkArrival:
    """Targets on a straight line: step k is at origin + (start_step + k) * velocity, yawing about EE z."""
    targets = np.zeros((8, 7), np.float32)
    for k in range(8):
        n = start_step + k
        targets[k, :3] = np.asarray(origin) + n * np.asarray(velocity)
        rotation = se3.so3_exp(DOWN) @ se3.so3_exp(np.array([0.0, 0.0, n * yaw_per_step]))
        targets[k, 3:6] = se3.so3_log(rotation)
    targets[:, 6] = gripper
    return arrival(seq, epoch, t, targets, np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), received_at=t)


def executor(mode: str = "stream", config: SafetyConfig = CONFIG, **kwargs) -> ChunkExecutor:
    return ChunkExecutor(HZ, mode=mode, safety=Safety(config), **kwargs)


def target_pose(chunk: ChunkArrival, step: int) -> np.ndarray:
    return se3.pose_to_matrix(chunk.targets[step, :6].astype(np.float64))


def run(ex: ChunkExecutor, times, pose=HOME) -> list[Command | Hold]:
    return [ex.tick(now, pose) for now in times]


# --- timing and indexing ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("tick_before_add", [False, True])
def test_step_k_serves_the_k_plus_1th_tick_after_capture(tick_before_add):
    ex = executor()
    chunk = make_chunk(1, t=0.0)
    if tick_before_add:  # the frame was captured in the same loop iteration as this tick
        assert isinstance(ex.tick(0.0, HOME), Hold)
    assert ex.add_chunk(chunk, now=0.01) is None
    outputs = run(ex, [(k + 1) * DT for k in range(8)])
    for k, out in enumerate(outputs):
        assert isinstance(out, Command), out
        assert out.contributions[-1].step == k and out.seq == 1
        np.testing.assert_allclose(out.pose, target_pose(chunk, k), atol=1e-6)
        assert out.events == ()
    after = ex.tick(9 * DT, HOME)
    assert isinstance(after, Hold) and after.reason.startswith("chunk past horizon")


def test_elapsed_steps_are_skipped_on_arrival():
    ex = executor()
    run(ex, [0.0, DT, 2 * DT])  # holding while the server infers
    chunk = make_chunk(1, t=0.0, velocity=(0.005, 0.0, 0.0))
    ex.add_chunk(chunk, now=2 * DT + 0.01)  # two ticks have run since the capture
    first = ex.tick(3 * DT, HOME)
    assert isinstance(first, Command) and first.contributions[-1].step == 2
    np.testing.assert_allclose(first.pose, target_pose(chunk, 2), atol=1e-6)


def test_jittery_ticks_neither_skip_nor_repeat_steps():
    rng = np.random.default_rng(1)
    ex = executor()
    ex.add_chunk(make_chunk(1, t=0.0), now=0.001)
    # Ticks up to 40 % of a period late or early: a clock-derived index would skip or repeat some steps.
    times = [(k + 1) * DT + rng.uniform(-0.4, 0.4) * DT for k in range(8)]
    steps = [out.contributions[-1].step for out in run(ex, times)]
    assert steps == list(range(8))


def test_chunk_arriving_past_its_horizon_is_dropped():
    ex = executor()
    run(ex, [k * DT for k in range(10)])
    reason = ex.add_chunk(make_chunk(1, t=0.0), now=9 * DT + 0.01)
    assert reason is not None and "past its horizon" in reason


def test_stalled_loop_holds_on_the_time_horizon():
    ex = executor()
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    assert isinstance(ex.tick(DT, HOME), Command)
    stalled = ex.tick(0.47, HOME)  # the loop froze for 8 periods: the plan is stale in time
    assert isinstance(stalled, Hold) and stalled.reason.startswith("chunk past horizon")


# --- stream: newest wins with a cross-fade -------------------------------------------------------------------


def test_stream_crossfade_blends_absolute_targets_then_follows_the_new_chunk():
    ex = executor(crossfade_steps=2)
    old = make_chunk(1, t=0.0)
    ex.add_chunk(old, now=0.01)
    run(ex, [DT, 2 * DT])
    # The new chunk disagrees: 15 mm to the side and yawed.
    new = make_chunk(2, t=2 * DT, origin=START + [0.02, 0.015, 0.0], yaw_per_step=0.03)
    ex.add_chunk(new, now=2 * DT + 0.01)
    fade1, fade2, pure = run(ex, [3 * DT, 4 * DT, 5 * DT])
    np.testing.assert_allclose(fade1.pose, se3.interpolate(target_pose(old, 2), target_pose(new, 0), 1 / 3), atol=1e-6)
    np.testing.assert_allclose(fade2.pose, se3.interpolate(target_pose(old, 3), target_pose(new, 1), 2 / 3), atol=1e-6)
    np.testing.assert_allclose(pure.pose, target_pose(new, 2), atol=1e-6)
    assert [p.weight for p in fade1.contributions] == pytest.approx([2 / 3, 1 / 3])
    assert fade1.note == "crossfade 1/2" and pure.note == "" and pure.contributions == (pure.contributions[0],)


def drive(crossfade_steps: int) -> tuple[float, int]:
    """Largest per-tick jump and count of step-limit clamps across a chunk switch."""
    ex = executor(crossfade_steps=crossfade_steps)
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    poses = [out.pose for out in run(ex, [DT, 2 * DT, 3 * DT])]
    ex.add_chunk(make_chunk(2, t=3 * DT, origin=START + [0.03, 0.018, 0.0]), now=3 * DT + 0.01)
    outs = run(ex, [(4 + k) * DT for k in range(5)])
    poses += [out.pose for out in outs]
    jumps = [np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(poses, poses[1:])]
    clamps = sum(e.rule == "step_translation" for out in outs for e in out.events)
    return max(jumps), clamps


def test_crossfade_keeps_every_step_under_the_limit_where_a_hard_switch_does_not():
    faded_jump, faded_clamps = drive(crossfade_steps=2)
    hard_jump, hard_clamps = drive(crossfade_steps=0)
    assert faded_jump < CONFIG.max_step_translation_m and faded_clamps == 0
    assert hard_clamps > 0 and hard_jump == pytest.approx(CONFIG.max_step_translation_m)


@pytest.mark.parametrize("stalled", [False, True], ids=["steps-run-out", "time-runs-out"])
def test_a_fade_whose_source_is_past_its_horizon_goes_straight_to_the_new_chunk(stalled):
    ex = executor(crossfade_steps=2)
    if stalled:  # the old chunk has steps left, but the loop stalled past its time
        old = make_chunk(1, t=0.0)
        ex.add_chunk(old, now=0.01)
        run(ex, [DT])
        new = make_chunk(2, t=DT, origin=START + [0.0, 0.005, 0.0])
        ex.add_chunk(new, now=DT + 0.01)
        assert [p.seq for p in ex.tick(2 * DT, HOME).contributions] == [1, 2]  # fading: old step 1, new step 0
        now, step = 9.5 * DT, 1  # past the old chunk's horizon (9 ticks after its capture), not the new one's
    else:  # the old chunk arrived with 6 of its 8 steps elapsed and serves its last step just before the new one
        run(ex, [k * DT for k in range(7)])
        old = make_chunk(1, t=0.0, velocity=(0.001, 0.0, 0.0))
        ex.add_chunk(old, now=6 * DT + 0.01)
        assert [out.contributions[-1].step for out in run(ex, [7 * DT, 8 * DT])] == [6, 7]
        new = make_chunk(2, t=5 * DT, origin=START + [0.004, 0.0, 0.0], velocity=(0.001, 0.0, 0.0))
        ex.add_chunk(new, now=8 * DT + 0.01)
        now, step = 9 * DT, 3
    out = ex.tick(now, HOME)
    assert isinstance(out, Command), out
    # Not the old chunk's last target at 2/3: only the new chunk, at the step its capture time schedules.
    assert out.contributions == (Contribution(2, step, 1.0),) and out.note == ""
    np.testing.assert_allclose(out.pose, target_pose(new, step), atol=1e-6)


def arrival_schedule(seed: int, ticks: int = 400) -> tuple[list[float], list[tuple[float, ChunkArrival]]]:
    """Tick times (jittered, now and then a stall of several periods) and chunks (arrival time, chunk) answering
    frames captured at some ticks after 0.2-12 periods: some late, some past their horizon, some overtaken."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.choice([1.0, 0.6, 1.4, 2.5, 6.0], size=ticks, p=[0.55, 0.15, 0.15, 0.1, 0.05]) * DT)
    arrivals = []
    for i, t in enumerate(times):
        if rng.random() < 0.6:
            origin = START + [0.0, 0.05 * math.sin(t), 0.0]
            arrivals.append((t + rng.uniform(0.2, 12.0) * DT, make_chunk(i, t=float(t), origin=origin)))
    return times.tolist(), sorted(arrivals, key=lambda a: a[0])


def drive_schedule(ex: ChunkExecutor, times, arrivals) -> list[tuple[float, Command | Hold, int]]:
    """Feeds each chunk at the first tick after its arrival, as the runner does: (tick time, outcome, index)."""
    outputs, pending = [], list(arrivals)
    for index, now in enumerate(times):
        while pending and pending[0][0] <= now:
            ex.add_chunk(pending.pop(0)[1], now)
        outputs.append((now, ex.tick(now, HOME), index))
    return outputs


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("mode,crossfade_steps", [("stream", 2), ("stream", 3), ("stream", 0), ("ensemble", 2)])
def test_no_command_takes_a_step_from_a_chunk_past_its_horizon(mode, crossfade_steps, seed):
    times, arrivals = arrival_schedule(seed)
    chunks = {chunk.seq: chunk for _, chunk in arrivals}
    served = set()
    outputs = drive_schedule(executor(mode, crossfade_steps=crossfade_steps), times, arrivals)
    commands = [(now, out, index) for now, out, index in outputs if isinstance(out, Command)]
    blends = sum(len(out.contributions) > 1 for _, out, _ in commands)
    assert len(commands) > 100 and (blends > 10 or crossfade_steps == 0)  # it exercised fades or the ensemble
    for now, out, index in commands:
        assert sum(p.weight for p in out.contributions) == pytest.approx(1.0)
        for part in out.contributions:
            chunk = chunks[part.seq]
            assert part.weight > 0 and part.step < 8, (now, out.contributions)
            assert now <= chunk.t + 9 * DT, f"seq {part.seq} used {now - chunk.t:.3f} s after its capture"
            # Exactly the step its capture schedules for this tick: one per tick run since, none served twice.
            assert part.step == sum(1 for tick in times[:index] if tick > chunk.t + 0.5 * DT)
            assert (part.seq, part.step) not in served
            served.add((part.seq, part.step))


@pytest.mark.parametrize("seed", range(4))
def test_sync_serves_each_step_once_and_only_settles_on_the_last(seed):
    rng = np.random.default_rng(seed)
    ex = executor("sync")
    in_flight: list[tuple[float, ChunkArrival]] = []
    served: dict[int, list[int]] = {}
    settled_since: float | None = None
    now, seq = 0.0, 0
    for _ in range(400):
        now += DT * float(rng.choice([1.0, 0.6, 1.4, 3.0], p=[0.6, 0.15, 0.15, 0.1]))
        for arrival in [a for a in in_flight if a[0] <= now]:
            in_flight.remove(arrival)
            ex.add_chunk(arrival[1], now)
        out = ex.tick(now, HOME)
        if isinstance(out, Command):
            (part,) = out.contributions
            steps = served.setdefault(part.seq, [])
            if out.note == "settling":
                assert steps == list(range(8)) and part.step == 7  # the finished chunk's final target, no more
                settled_since = now if settled_since is None else settled_since
                assert now - settled_since <= CONFIG.watchdog_s
            else:
                assert part.step == len(steps) < 8
                steps.append(part.step)
                settled_since = None
        if ex.wants_observation(now):
            seq += 1
            ex.observation_sent(seq, now)
            if rng.random() < 0.9:  # else unanswered: asked again after the watchdog window
                in_flight.append((now + rng.uniform(0.2, 14.0) * DT, make_chunk(seq, t=now)))
    assert sum(len(steps) == 8 for steps in served.values()) > 10


def test_stream_chunk_arriving_mid_fade_fades_from_the_current_blend():
    ex = executor(crossfade_steps=2)
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    run(ex, [DT])
    ex.add_chunk(make_chunk(2, t=DT, origin=START + [0.0, 0.01, 0.0]), now=DT + 0.01)
    run(ex, [2 * DT])
    ex.add_chunk(make_chunk(3, t=2 * DT, origin=START + [0.0, 0.02, 0.0]), now=2 * DT + 0.01)
    out = ex.tick(3 * DT, HOME)
    assert {p.seq for p in out.contributions} == {1, 2, 3}
    assert sum(p.weight for p in out.contributions) == pytest.approx(1.0)
    assert out.seq == 3


def test_out_of_order_and_old_epoch_chunks_are_dropped():
    ex = executor()
    ex.start_episode(3)
    assert "epoch 2" in ex.add_chunk(make_chunk(1, t=0.0, epoch=2), now=0.01)
    assert ex.add_chunk(make_chunk(2, t=0.1, epoch=3), now=0.11) is None
    assert "older than the newest" in ex.add_chunk(make_chunk(1, t=0.05, epoch=3), now=0.12)
    # A newer epoch (the server reset) replaces the plan and becomes the episode's epoch.
    assert ex.add_chunk(make_chunk(3, t=0.12, epoch=4, origin=START + [0, 0.01, 0]), now=0.13) is None
    assert ex.epoch == 4
    assert [p.seq for p in ex.tick(0.15, HOME).contributions] == [3]
    assert "epoch 3" in ex.add_chunk(make_chunk(4, t=0.2, epoch=3), now=0.21)


# --- sync ------------------------------------------------------------------------------------------------------


def test_sync_runs_all_eight_steps_then_asks():
    ex = executor("sync")
    assert ex.wants_observation(0.0)
    ex.observation_sent(seq=1, now=0.0)
    assert not ex.wants_observation(0.0)
    holds = run(ex, [k * DT for k in range(4)])
    assert all(isinstance(h, Hold) for h in holds)
    chunk = make_chunk(1, t=0.0)
    ex.add_chunk(chunk, now=3 * DT + 0.01)  # three ticks late: nothing is skipped in sync
    steps = []
    for k in range(8):
        out = ex.tick((4 + k) * DT, HOME)
        steps.append(out.contributions[-1].step)
        np.testing.assert_allclose(out.pose, target_pose(chunk, k), atol=1e-6)
        assert not ex.wants_observation((4 + k) * DT)
    assert steps == list(range(8))
    settle = ex.tick(12 * DT, HOME)
    assert isinstance(settle, Command) and settle.note == "settling"
    np.testing.assert_allclose(settle.pose, target_pose(chunk, 7), atol=1e-6)


def test_sync_refuses_chunks_while_running_and_asks_exactly_once():
    ex = executor("sync")
    ex.observation_sent(seq=5, now=0.0)
    ex.add_chunk(make_chunk(5, t=0.0), now=0.01)
    run(ex, [DT])
    assert "still running" in ex.add_chunk(make_chunk(6, t=DT), now=DT + 0.01)
    run(ex, [(2 + k) * DT for k in range(8)])  # 7 more steps, then the settling tick
    assert ex.wants_observation(10 * DT)
    ex.observation_sent(seq=7, now=10 * DT)
    assert not ex.wants_observation(10 * DT + 0.01)
    assert "older frame" in ex.add_chunk(make_chunk(6, t=9 * DT), now=10 * DT + 0.02)
    # No answer within the watchdog window: the frame is asked for again, and the arm holds meanwhile.
    late = 10 * DT + CONFIG.watchdog_s + 0.01
    assert isinstance(ex.tick(late, HOME), Hold)
    assert ex.wants_observation(late)


# --- ensemble --------------------------------------------------------------------------------------------------


def test_ensemble_weights_favour_the_oldest_with_exp_minus_m_i():
    m = 0.5
    ex = executor("ensemble", ensemble_m=m)
    offsets = [0.0, 0.006, 0.012]
    chunks = [make_chunk(i + 1, t=i * DT, origin=START + [0, offsets[i], 0], velocity=(0, 0, 0)) for i in range(3)]
    for i, chunk in enumerate(chunks):
        ex.add_chunk(chunk, now=i * DT + 0.01)
        if i < 2:
            ex.tick((i + 1) * DT, HOME)
    out = ex.tick(3 * DT, HOME)
    w = np.exp(-m * np.arange(3))
    w /= w.sum()
    assert [p.seq for p in out.contributions] == [1, 2, 3]
    assert [p.step for p in out.contributions] == [2, 1, 0]  # each chunk indexed from its own capture time
    assert [p.weight for p in out.contributions] == pytest.approx(w.tolist())
    assert out.pose[1, 3] == pytest.approx(float(w @ offsets), abs=1e-7)


def test_ensemble_rotation_mean_is_the_weighted_angle_about_a_shared_axis():
    ex = executor("ensemble", ensemble_m=0.01)
    yaws = [0.0, 0.09]
    for i, yaw in enumerate(yaws):
        chunk = make_chunk(i + 1, t=i * DT, velocity=(0, 0, 0), start_step=0)
        rotated = chunk.targets.copy()
        rotated[:, 3:6] = se3.so3_log(se3.so3_exp(DOWN) @ se3.so3_exp(np.array([0, 0, yaw])))
        ex.add_chunk(
            arrival(chunk.seq, 0, chunk.t, rotated, chunk.actions, chunk.trajectory, chunk.t), now=i * DT + 0.01
        )
        if i == 0:
            ex.tick(DT, HOME)
    out = ex.tick(2 * DT, HOME)
    w = np.exp(-0.01 * np.arange(2))
    w /= w.sum()
    yaw = se3.so3_log(se3.so3_exp(DOWN).T @ out.pose[:3, :3])
    np.testing.assert_allclose(yaw, [0, 0, w @ yaws], atol=1e-6)


def test_ensemble_drops_chunks_past_their_horizon():
    ex = executor("ensemble")
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    run(ex, [k * DT for k in range(1, 4)])
    ex.add_chunk(make_chunk(2, t=3 * DT), now=3 * DT + 0.01)
    outs = run(ex, [k * DT for k in range(4, 12)])
    assert [len(o.contributions) for o in outs] == [2] * 5 + [1] * 3


# --- holds -----------------------------------------------------------------------------------------------------


def test_hold_before_the_first_chunk():
    out = executor().tick(0.0, HOME)
    assert isinstance(out, Hold) and out.reason == "waiting for the first chunk"


def test_watchdog_expiry_holds():
    config = SafetyConfig(watchdog_s=0.2, workspace_min=[0, -1, 0], workspace_max=[1, 1, 1])
    ex = executor(config=config)
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    outs = run(ex, [k * DT for k in range(1, 6)])
    assert all(isinstance(o, Command) for o in outs[:4])
    assert isinstance(outs[4], Hold) and outs[4].reason.startswith("watchdog: no fresh chunk")


def test_link_loss_holds_and_the_old_plan_is_not_resumed():
    ex = executor()
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    assert isinstance(ex.tick(DT, HOME), Command)
    ex.link_lost("server closed the connection")
    lost = ex.tick(2 * DT, HOME)
    assert isinstance(lost, Hold) and lost.reason == "link lost: server closed the connection"
    ex.link_restored()
    after = ex.tick(3 * DT, HOME)
    assert isinstance(after, Hold) and "no fresh chunk since" in after.reason
    ex.add_chunk(make_chunk(2, t=3 * DT), now=3 * DT + 0.01)
    assert isinstance(ex.tick(4 * DT, HOME), Command)


@pytest.mark.parametrize("mode", ["stream", "sync", "ensemble"])
def test_a_stale_camera_frame_holds_naming_the_camera_and_only_a_fresh_frame_resumes(mode):
    ex = executor(mode)  # max_frame_age_s 0.1: two ticks at 20 Hz
    assert ex.add_chunk(make_chunk(1, t=0.0), now=0.01) is None
    ex.observation_sent(1, 0.0)

    def frames(now: float) -> dict[str, float]:  # the wrist camera keeps delivering; cam_high stopped at 0.06 s
        return {"cam_high": min(now, 0.06), "cam_wrist": now}

    moving = [ex.tick(k * DT, HOME, frames_captured_at=frames(k * DT)) for k in (1, 2, 3)]
    assert all(isinstance(out, Command) for out in moving)  # at 3 * DT its frame is 0.09 s old
    assert ex.stale_frames(frames(3 * DT), 3 * DT) is None
    held = ex.tick(4 * DT, HOME, frames_captured_at=frames(4 * DT))
    assert isinstance(held, Hold) and held.reason == "camera cam_high: no frame for 0.14 s (limit 0.10 s)"
    assert ex.stale_frames(frames(4 * DT), 4 * DT) == held.reason  # the runner sends no such frame
    assert ex.wants_observation(4 * DT)  # sync too: the frame it asked with is answered too late to run
    # The camera is back: still no command from the plan made before the hold, nor from a frame sent before it.
    back = {"cam_high": 5 * DT, "cam_wrist": 5 * DT}
    after = ex.tick(5 * DT, HOME, frames_captured_at=back)
    assert isinstance(after, Hold) and after.reason == f"{held.reason} (no fresh chunk since)"
    refused = ex.add_chunk(make_chunk(2, t=3 * DT), now=5 * DT + 0.01)
    assert refused is not None and "before the camera hold" in refused
    assert ex.add_chunk(make_chunk(3, t=5 * DT), now=5 * DT + 0.02) is None
    assert isinstance(ex.tick(6 * DT, HOME, frames_captured_at={"cam_high": 6 * DT, "cam_wrist": 6 * DT}), Command)


def test_nan_chunk_is_rejected_and_the_robot_holds_until_a_good_one():
    ex = executor()
    ex.add_chunk(make_chunk(1, t=0.0), now=0.01)
    assert isinstance(ex.tick(DT, HOME), Command)
    bad = make_chunk(2, t=DT)
    bad.targets[4, 1] = np.nan
    reason = ex.add_chunk(bad, now=DT + 0.01)
    assert reason is not None and "NaN" in reason and "seq 2" in reason
    holds = run(ex, [2 * DT, 3 * DT])
    assert all(isinstance(h, Hold) and "NaN" in h.reason for h in holds)  # the older good chunk is not resumed
    moved = se3.pose_to_matrix(np.concatenate([START + [0.005, 0, 0], DOWN]))  # where the arm stopped
    ex.add_chunk(make_chunk(3, t=3 * DT, origin=START + [0.1, 0, 0]), now=3 * DT + 0.01)
    resumed = ex.tick(4 * DT, moved)
    assert isinstance(resumed, Command)
    # Limited relative to the measured pose, not to the command before the hold.
    assert np.linalg.norm(resumed.pose[:3, 3] - moved[:3, 3]) == pytest.approx(CONFIG.max_step_translation_m)


def test_every_command_passes_the_clamp():
    ex = executor()
    ex.add_chunk(make_chunk(1, t=0.0, origin=START + [0.3, 0, 0.9]), now=0.01)  # far and above the workspace
    out = ex.tick(DT, HOME)
    assert {e.rule for e in out.events} >= {"workspace", "step_translation"}
    assert np.linalg.norm(out.pose[:3, 3] - START) == pytest.approx(CONFIG.max_step_translation_m)


def test_gripper_is_debounced_through_the_executor():
    config = SafetyConfig(gripper_debounce_ticks=3, workspace_min=[0, -1, 0], workspace_max=[1, 1, 1])
    ex = executor(config=config)
    ex.add_chunk(make_chunk(1, t=0.0, gripper=1.0, velocity=(0, 0, 0)), now=0.01)
    grippers = [ex.tick(k * DT, HOME, current_gripper=0.0).gripper for k in range(1, 5)]
    assert grippers == [0.0, 0.0, 1.0, 1.0]


def test_stream_gripper_is_the_vote_of_every_live_chunk():
    """A policy standing at its grasp point that says "close next tick" at every re-plan: the newest chunk's first
    step never closes, but the chunks before it planned the close for this tick, and their vote makes it."""
    ex = executor()
    grippers = []
    for k in range(6):
        chunk = make_chunk(k, t=k * DT, velocity=(0, 0, 0))
        chunk.targets[1:, 6] = 1.0  # step 0 open, then closed
        assert ex.add_chunk(chunk, now=k * DT + 0.01) is None
        out = ex.tick((k + 1) * DT, HOME, current_gripper=0.0)
        assert isinstance(out, Command) and out.contributions[-1].seq == k
        grippers.append(out.gripper)
    # Tick k+1 hears chunk k (open) and chunks 0..k-1 (closed): the mean reaches the close threshold (0.5) on the
    # second tick. Under the newest chunk alone it would stay open for good.
    assert grippers == [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # A chunk that turns the plan round outvotes nothing on its own: the two before it still plan closed.
    ex = executor()
    for k, gripper in enumerate([1.0, 1.0, 0.0]):
        ex.add_chunk(make_chunk(k, t=k * DT, velocity=(0, 0, 0), gripper=gripper), now=k * DT + 0.01)
        out = ex.tick((k + 1) * DT, HOME, current_gripper=0.0)
    assert out.gripper == 1.0


def test_invalid_settings_are_refused_naming_the_setting():
    with pytest.raises(ValueError, match="mode"):
        ChunkExecutor(HZ, mode="coast")
    with pytest.raises(ValueError, match="control_hz"):
        ChunkExecutor(0.0)
    with pytest.raises(ValueError, match="crossfade_steps"):
        ChunkExecutor(HZ, crossfade_steps=-1)
    with pytest.raises(ValueError, match="max_frame_age_s must be positive"):
        ChunkExecutor(HZ, safety=Safety(SafetyConfig(max_frame_age_s=0.0)))


# --- with the mock robot ---------------------------------------------------------------------------------------


def test_stream_executor_drives_the_mock_robot_along_the_planned_path():
    config = RobotConfig.from_yaml(Path(__file__).resolve().parents[2] / "configs" / "robot" / "mock.yaml")
    clock = [0.0]
    robot = MockRobot(config, seed=0, clock=lambda: clock[0])
    ex = ChunkExecutor(config.control_hz, mode="stream", safety=Safety(config.safety))
    home = robot.get_observation(render=False).pose
    dt = 1.0 / config.control_hz

    def planned(t: float) -> np.ndarray:  # 6 cm/s to the left, from home
        return home[:3, 3] + [0.0, 0.06 * t, 0.0]

    in_flight: list[tuple[int, ChunkArrival]] = []  # (tick it arrives at, chunk): ~3 ticks of inference latency
    errors, holds = [], []
    for tick in range(60):
        now = tick * dt
        clock[0] = now
        obs = robot.get_observation(render=False)
        for chunk in [c for at, c in in_flight if at == tick]:
            assert ex.add_chunk(chunk, now - 0.01) is None
        out = ex.tick(now, obs.pose, obs.gripper)
        if isinstance(out, Command):
            assert out.events == ()
            robot.send_target(out.pose, out.gripper)
            errors.append(np.linalg.norm(out.pose[:3, 3] - planned(now)))
        else:
            holds.append(tick)
            robot.hold(out.reason)
        if tick % 2 == 0:  # the server answers every other frame
            targets = np.zeros((8, 7), np.float32)
            targets[:, :3] = [planned(obs.timestamp + (k + 1) * dt) for k in range(8)]
            targets[:, 3:6] = se3.so3_log(home[:3, :3])
            chunk = arrival(tick, 0, obs.timestamp, targets, np.zeros((8, 7)), np.zeros((8, 6)), now)
            in_flight.append((tick + 3, chunk))
    assert holds == [0, 1, 2]  # only until the first chunk lands
    assert max(errors) < 1e-6  # every command is the plan at its own tick: no latency drift, no off-by-one
    final = robot.get_observation(render=False).pose[:3, 3]
    assert np.linalg.norm(final - planned(59 * dt)) < 0.005
