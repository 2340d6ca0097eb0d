"""oasis-serve --compile: the real server (subprocess, tiny random checkpoint, inductor on the CPU) warms every
shape bucket up before /readyz, so serving instructions of any length at any batch size compiles nothing more,
and its chunks equal an eager Policy's (unpadded: a prompt of its own length, a batch of one).

One prompt bucket: an inductor compile of the tiny model takes 40-80 s on a busy 2-core CPU, so 3 batch buckets
x 1 prompt bucket keep the test at 3.5 (inductor's cache warm) to 5 minutes (cold); choosing among prompt buckets
is test_policy's."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest
import websockets.sync.client
from conftest import metric, start_oasis_serve

from oasis_client import wire
from oasis_server.policy import Observation, Policy

COMPILE_TIMEOUT_S = 480.0  # three inductor compiles on a busy 2-core CPU take minutes (the log says how long)
BASE = "pick up the red block and put it in the bowl next to the cup"
PHASES = (1, 2, 3, 4)  # concurrent sessions; each sends FRAMES_PER_SESSION frames in lockstep with the others
FRAMES_PER_SESSION = 5  # 5 * (1 + 2 + 3 + 4) = 50 frames, each with an instruction of its own


def instruction(i: int) -> str:
    """The i-th of 50 instructions, 3 to 32 bytes long (the test's prompt bucket: 32 instruction tokens)."""
    return f"{i} {BASE}"[: 3 + (i * 29) // 49]


def frame(seq: int, cameras: list[str]) -> wire.Obs:
    rng = np.random.default_rng(seq)
    images = {c: rng.integers(0, 256, (56, 56, 3), dtype=np.uint8) for c in cameras}
    state = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-1, 1, 3), [rng.uniform()]]).astype(np.float32)
    return wire.Obs(seq=seq, t=float(seq), images=images, state=state, instruction=instruction(seq), sync=True)


@pytest.mark.timeout(600)
def test_compiled_server_compiles_nothing_after_ready_and_matches_eager(tiny_checkpoint) -> None:
    # Inductor's on-disk cache (shared by runs) makes a rerun's warm-up faster; dynamo still counts every frame.
    args = ("--compile", "default", "--max-batch", "4", "--prompt-buckets", "32")
    served = start_oasis_serve("--ckpt", str(tiny_checkpoint), *args)
    try:
        listening = served.wait_for_log(r"listening on http://([\d.]+):(\d+)", COMPILE_TIMEOUT_S)
        served.host, served.port = listening.group(1), int(listening.group(2))
        warmed = served.wait_for_log(r"warmed up \(compile default\) in ([\d.]+) s", COMPILE_TIMEOUT_S)
        served.wait_for_log(r"ready at ws://", COMPILE_TIMEOUT_S)
        print(f"warm-up of 3 batch x 1 prompt buckets: {warmed.group(1)} s")  # shown with pytest -s
        assert len(re.findall(r"warm-up: batch \d, prompt \d+ tokens", served.log())) == 3, served.log()
        assert served.get("/readyz")[0] == 200
        ready = served.get("/metrics")[1]
        assert metric(ready, "oasis_compiled_frames_total") >= 3  # a frame per bucket: the counter counts
        assert metric(ready, "oasis_compiles_after_ready_total") == 0

        sent: dict[int, wire.Obs] = {}
        chunks: dict[int, wire.Chunk] = {}
        lock = threading.Lock()
        seqs = iter(range(50))

        def session(barrier: threading.Barrier, errors: list[BaseException]) -> None:
            try:
                with websockets.sync.client.connect(served.stream_url, compression=None, open_timeout=30) as ws:
                    cameras = wire.decode_server_message(ws.recv(timeout=30)).cameras
                    for _ in range(FRAMES_PER_SESSION):
                        with lock:
                            obs = frame(next(seqs), cameras)
                            sent[obs.seq] = obs
                        barrier.wait(60)  # the phase's sessions send together, so the worker batches them
                        ws.send(wire.encode(obs))
                        chunk = wire.decode_server_message(ws.recv(timeout=120))
                        assert isinstance(chunk, wire.Chunk) and chunk.seq == obs.seq, chunk
                        with lock:
                            chunks[chunk.seq] = chunk
            except BaseException as e:  # reported by the test thread
                errors.append(e)
                barrier.abort()

        for sessions in PHASES:
            barrier, errors = threading.Barrier(sessions), []
            threads = [threading.Thread(target=session, args=(barrier, errors)) for _ in range(sessions)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(300)
            assert not errors and not any(t.is_alive() for t in threads), errors

        after = served.get("/metrics")[1]
        assert metric(after, "oasis_frames_inferred_total") == 50
        assert metric(after, "oasis_inference_seconds_count") < 50  # some forwards carried several sessions' frames
        assert metric(after, "oasis_compiles_after_ready_total") == 0, served.log()
        assert "beyond the warmed-up buckets" not in served.log()
    finally:
        served.stop()

    assert len({len(instruction(i)) for i in range(50)}) >= 20
    eager = Policy.from_checkpoint(tiny_checkpoint, device="cpu")
    for seq, obs in sorted(sent.items()):
        want = eager.infer([Observation(dict(obs.images), obs.state, obs.instruction)])[0]
        got = chunks[seq]
        np.testing.assert_allclose(got.actions, want.actions, rtol=1e-4, atol=1e-4, err_msg=f"seq {seq}")
        np.testing.assert_allclose(got.trajectory, want.trajectory, rtol=1e-4, atol=1e-4, err_msg=f"seq {seq}")
