"""``oasis-fleet`` with ``autoscaling:`` on a local Ray cluster (CPU, loopback, the tiny model): replicas follow the
open sessions. Twice the target's sessions on one replica bring a second, which takes new sessions while the first
ones stay; when most sessions end, one replica goes, and its session reconnects to the other and goes on with its
episode. A module of its own: its Ray cluster must not run beside test_fleet's."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from test_fleet import (
    RESUME_WITHIN_S,
    close_sessions,
    live_replicas,
    needs_ray,
    open_sessions,
    running_fleet,
    wait_for,
)

AUTOSCALING = {
    "min_replicas": 1,
    "max_replicas": 2,
    "target_sessions": 2,
    "upscale_delay_s": 1.0,
    "downscale_delay_s": 5.0,
    "look_back_period_s": 2.0,
}
REPLICA_START_S = 180.0  # Serve's decision, a Ray worker, the checkpoint loaded and warmed, on 2 busy cores


@needs_ray
@pytest.mark.timeout(900)
def test_replicas_follow_the_sessions_up_and_down_and_no_episode_ends(tiny_checkpoint: Path, tmp_path: Path) -> None:
    with running_fleet(tmp_path, checkpoint=str(tiny_checkpoint), autoscaling=AUTOSCALING) as fleet:
        first, first_threads = open_sessions(fleet, 4)
        later, later_threads = [], []
        try:
            (old,) = {s.replica for s in first}  # min_replicas: one replica, all four sessions on it
            upscale_from = time.monotonic()
            live_replicas(fleet, 2, timeout_s=REPLICA_START_S)  # four sessions, a target of two: a second replica
            upscaled_in = time.monotonic() - upscale_from
            later, later_threads = open_sessions(fleet, 2)
            # HAProxy reloads when a replica comes, and the new process counts only the connections it opened: the
            # two replicas tie at none, so of two new sessions one goes to each (not both to the empty replica).
            (new,) = {s.replica for s in later} - {old}
            wait_for(lambda: all(len(s.chunks) >= 3 for s in first + later), 60, "every session streams chunks")
            assert all(s.client.stats().connects == 1 for s in first)  # scaling up moved no session

            # Down to one session on each replica: two sessions, a target of two, so one replica is enough.
            on_new = next(i for i, s in enumerate(later) if s.replica == new)
            kept = [first[0], later[on_new]]
            close_sessions(first[1:], first_threads[1:])
            close_sessions(
                [s for s in later if s is not kept[1]], [t for i, t in enumerate(later_threads) if i != on_new]
            )
            episodes = [s.chunks[-1][2] for s in kept]
            downscale_from = time.monotonic()
            wait_for(
                lambda: (
                    len({s.replica for s in kept}) == 1 and all(s.chunks_after(time.monotonic() - 0.5) for s in kept)
                ),
                REPLICA_START_S,
                "both sessions stream from the one replica left",
            )
            downscaled_in = time.monotonic() - downscale_from
            moved = [s for s in kept if s.client.stats().connects > 1]
            stayed = [s for s in kept if s.client.stats().connects == 1]
            assert len(moved) == 1 and len(stayed) == 1, [s.client.stats() for s in kept]
            drain = 5.0  # running_fleet's drain_timeout_s
            gap = max(np.diff([t for t, _, _ in moved[0].chunks if t > downscale_from - 1.0]))
            assert gap <= drain + RESUME_WITHIN_S, gap
            stayed_gaps = np.diff([t for t, _, _ in stayed[0].chunks if t > downscale_from - 1.0])
            assert max(stayed_gaps) < 1.0, stayed_gaps  # the replica kept never stopped serving it
            for s, episode in zip(kept, episodes, strict=True):  # the episode goes on: the client re-sent its reset
                assert {e for t, _, e in s.chunks if t > downscale_from} == {episode}
        finally:
            close_sessions(first, first_threads)
            close_sessions(later, later_threads)
    print(f"scaled up in {upscaled_in:.1f} s, down in {downscaled_in:.1f} s; the moved session's gap {gap:.2f} s")
