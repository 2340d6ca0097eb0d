"""oasis-serve end to end: the real server (subprocess, tiny random checkpoint) and, where scheduling must be
controlled, the same app in-process serving a stand-in policy."""

from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest
import websockets.sync.client
from conftest import metric, poll_until
from websockets.exceptions import ConnectionClosed, InvalidStatus

from oasis_client import wire
from oasis_server.consistency import heads_gap

TOKEN = "s3cret-token"


def image(height: int = 56, width: int = 56, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)


def jpeg(array: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", array[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return data.tobytes()


def obs(seq: int, cameras: list[str], state: Any = None, **kwargs: Any) -> wire.Obs:
    state = np.array([seq, 0, 0.5, 0, 0, 0, 0], np.float32) if state is None else state
    return wire.Obs(seq=seq, t=100.0 + seq, images={c: image() for c in cameras}, state=state, **kwargs)


def obs_map(cameras: list[str], **overrides: Any) -> dict:
    d = obs(1, cameras).to_dict()
    d.update(overrides)
    return d


def ndarray_map(data: bytes, dtype: str, shape: list[int]) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def closed_code(ws: websockets.sync.client.ClientConnection, timeout_s: float = 30.0) -> int:
    """Read until the server closes; the close code it sent."""
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(100):
            ws.recv(timeout=timeout_s)
    assert info.value.rcvd is not None
    return info.value.rcvd.code


# --- the real server --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint):
    with served(tiny_checkpoint) as running:
        yield running


@pytest.fixture(scope="module")
def secured(served, tiny_checkpoint):
    """Token from the environment, a 1 MiB frame limit, two session slots; stopped with SIGINT."""
    with served(tiny_checkpoint, "--max-frame-mb", "1", "--max-sessions", "2", env={"OASIS_TOKEN": TOKEN}) as running:
        yield running
        assert running.stop(signal.SIGINT) == 0


@pytest.fixture(scope="module")
def bystander(server, peer):
    """A connection opened first and checked last: other sessions' bad frames must not disturb it."""
    with peer(server.stream_url) as other:
        yield other


def test_health_ready_metadata_and_hello_agree(server, bystander) -> None:
    assert server.get("/healthz") == (200, "ok\n")
    status, body = server.get("/readyz")
    assert status == 200 and json.loads(body)["status"] == "ready"
    hello = bystander.hello
    assert isinstance(hello, wire.ServerHello)
    status, body = server.get("/metadata")
    assert status == 200 and json.loads(body) == json.loads(json.dumps(hello.to_dict()))
    assert (hello.protocol, hello.chunk_size, hello.state_dim, hello.action_dim) == (1, 8, 7, 7)
    assert hello.cameras == ["third_person", "wrist"] and hello.trajectory_frame == "third_person"
    assert hello.model["name"] == "oasis-tiny" and re.fullmatch("[0-9a-f]{64}", hello.model["sha256"])
    assert hello.rate_hz == 20.0 and hello.max_frame_bytes == 8 << 20
    assert "sec-websocket-extensions" not in {k.lower() for k in bystander.ws.response.headers}  # no deflate


def test_ready_line_names_url_model_device_and_dtype(server) -> None:
    line = server.wait_for_log("ready at", 1.0).string
    assert f"ws://127.0.0.1:{server.port}/v1/stream" in line
    assert "model oasis-tiny" in line and "device cpu" in line and "dtype float32" in line


def test_reset_then_sync_obs_gets_its_chunk_with_timing(server, peer) -> None:
    with peer(server.stream_url) as p:
        cameras = p.hello.cameras
        assert p.request(wire.Reset("pick up the red block")) == wire.ResetAck(1, "pick up the red block")
        frame = obs(7, cameras, sync=True)
        frame.images[cameras[1]] = wire.Jpeg(jpeg(image(120, 160)))  # any size; JPEG decoded by the server
        chunk = p.request(frame)
    assert isinstance(chunk, wire.Chunk)
    assert (chunk.seq, chunk.t, chunk.epoch, chunk.dropped) == (7, 107.0, 1, 0)
    assert chunk.actions.shape == (8, 7) and chunk.trajectory.shape == (8, 6) and chunk.targets.shape == (8, 7)
    assert np.isfinite(chunk.actions).all() and np.isfinite(chunk.targets).all()
    timing = chunk.timing
    assert min(timing.queue_ms, timing.preprocess_ms, timing.model_ms, timing.postprocess_ms) >= 0
    assert timing.model_ms > 0
    assert timing.server_ms >= timing.queue_ms + timing.preprocess_ms + timing.model_ms + timing.postprocess_ms


def test_every_chunk_says_how_far_its_heads_and_the_previous_chunk_disagree(server, peer) -> None:
    before = metric(server.get("/metrics")[1], "oasis_consistency_position_meters_count")
    with peer(server.stream_url) as p:
        cameras, hello = p.hello.cameras, p.hello
        p.send(wire.ClientHello("test", "mock", 10.0))  # 10 Hz control: frames 0.2 s apart share 6 of 8 steps
        p.request(wire.Reset("pick up the red block"))
        first = p.request(replace(obs(1, cameras, sync=True), t=200.0))
        second = p.request(replace(obs(2, cameras, sync=True), t=200.2))
        p.request(wire.Reset("push the block left"))
        third = p.request(replace(obs(3, cameras, sync=True), t=200.4))
    extrinsic = np.asarray(hello.extrinsics[hello.trajectory_frame])
    for chunk in (first, second, third):
        assert isinstance(chunk, wire.Chunk) and chunk.consistency is not None
        position, rotation = heads_gap(chunk.trajectory, chunk.targets, extrinsic)
        np.testing.assert_allclose(chunk.consistency.position_m, position, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(chunk.consistency.rotation_rad, rotation, rtol=1e-5, atol=1e-6)
        assert chunk.consistency.position_mean_m == pytest.approx(float(position.mean()), rel=1e-5)
    assert first.consistency.previous_m is None and third.consistency.previous_m is None  # new episode: none
    assert second.consistency.shared_steps == 6
    want = np.linalg.norm(first.targets[2:, :3] - second.targets[:6, :3], axis=-1).mean()
    assert second.consistency.previous_m == pytest.approx(float(want), rel=1e-5)
    after = metric(server.get("/metrics")[1], "oasis_consistency_position_meters_count")
    assert after - before == 3


def test_streaming_drops_add_up_exactly(server, peer) -> None:
    before = server.get("/metrics")[1]
    sent = 12
    with peer(server.stream_url) as p:
        p.request(wire.Reset("stack the cups"))
        for seq in range(sent):
            p.send(obs(seq, p.hello.cameras))
        chunks: list[wire.Chunk] = []
        while sum(c.dropped for c in chunks) + len(chunks) < sent:
            msg = p.recv(timeout_s=60)
            assert isinstance(msg, wire.Chunk), msg
            chunks.append(msg)
    assert sum(c.dropped for c in chunks) + len(chunks) == sent
    assert [c.seq for c in chunks] == sorted(c.seq for c in chunks) and chunks[-1].seq == sent - 1
    after = server.get("/metrics")[1]
    delta = {
        n: metric(after, n) - metric(before, n)
        for n in ("oasis_frames_received_total", "oasis_frames_dropped_total", "oasis_frames_inferred_total")
    }
    assert delta == {
        "oasis_frames_received_total": sent,
        "oasis_frames_dropped_total": sum(c.dropped for c in chunks),
        "oasis_frames_inferred_total": len(chunks),
    }


def _jpeg_claiming(height: int, width: int) -> bytes:
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\xff\xd9"


BAD_FRAMES: dict[str, tuple[Callable[[list[str]], bytes | str], str, str]] = {
    "not msgpack": (lambda c: b"\xc1\xc1\xc1", "bad_message", "not valid msgpack"),
    "text frame": (lambda c: "hello?", "bad_message", "text frames are not part of the protocol"),
    "not a map": (lambda c: msgpack.packb([1, 2, 3]), "bad_message", "must hold a msgpack map, got list"),
    "unknown type": (lambda c: msgpack.packb({"type": "dance"}), "bad_message", "unknown message type 'dance'"),
    "missing camera": (
        lambda c: wire.packb(obs_map(c, images={c[0]: image()})),
        "bad_observation",
        "missing camera(s) ['wrist']",
    ),
    "unknown camera": (
        lambda c: wire.packb(obs_map(c, images={**{n: image() for n in c}, "thermal": image()})),
        "bad_observation",
        "unknown camera(s) ['thermal']",
    ),
    "image shape": (
        lambda c: wire.packb(obs_map(c, images={n: np.zeros((56, 56, 4), np.uint8) for n in c})),
        "bad_observation",
        "must be HxWx3, got shape [56, 56, 4]",
    ),
    "image dtype": (
        lambda c: wire.packb(obs_map(c, images={n: np.zeros((56, 56, 3), np.float32) for n in c})),
        "bad_observation",
        "must be uint8, got dtype <f4",
    ),
    "corrupt jpeg": (
        lambda c: wire.packb(obs_map(c, images={n: {"jpeg": b"\xff\xd8garbage"} for n in c})),
        "bad_observation",
        "corrupt JPEG",
    ),
    "truncated jpeg": (
        lambda c: wire.packb(obs_map(c, images={n: {"jpeg": jpeg(image())[:-200]} for n in c})),
        "bad_observation",
        "truncated",
    ),
    "jpeg bomb": (
        lambda c: wire.packb(obs_map(c, images={n: {"jpeg": _jpeg_claiming(60000, 60000)} for n in c})),
        "bad_observation",
        "JPEG claims 60000x60000 pixels",
    ),
    "state length": (
        lambda c: wire.packb(obs_map(c, state=np.zeros(6, np.float32))),
        "bad_observation",
        "state must have 7 values",
    ),
    "state nan": (
        lambda c: wire.packb(obs_map(c, state=np.array([0, 0, np.nan, 0, 0, 0, 0], np.float32))),
        "bad_observation",
        "'state' holds NaN or inf",
    ),
    "ndarray length": (
        lambda c: wire.packb(obs_map(c, state=ndarray_map(b"\x00" * 27, "<f4", [7]))),
        "bad_message",
        "needs 28 bytes, data has 27",
    ),
    "object dtype": (
        lambda c: wire.packb(obs_map(c, state=ndarray_map(b"\x00" * 8, "|O", [1]))),
        "bad_message",
        "'|O' is not allowed",
    ),
    "structured dtype": (
        lambda c: wire.packb(obs_map(c, state=ndarray_map(b"\x00" * 8, "<f4,<i4", [1]))),
        "bad_message",
        "is not allowed",
    ),
    "gigabyte shape": (
        lambda c: wire.packb(obs_map(c, state=ndarray_map(b"\x00" * 28, "<f4", [1 << 20, 1 << 20]))),
        "bad_message",
        "needs 4398046511104 bytes",
    ),
    "deep nesting": (
        lambda c: b"\x82\xa4type\xa4ping\xa1n" + b"\x81\xa1a" * 200 + b"\x01",
        "bad_message",
        "deeper than 16 levels",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FRAMES))
def test_malformed_frame_gets_an_error_and_the_connection_keeps_serving(server, peer, case: str) -> None:
    build, code, needle = BAD_FRAMES[case]
    with peer(server.stream_url) as p:
        p.request(wire.Reset("pick"))
        error = p.request(build(p.hello.cameras))
        assert isinstance(error, wire.Error), error
        assert (error.code, error.fatal) == (code, False) and needle in error.message, error.message
        assert p.request(wire.Ping(1.5)).t == 1.5  # still serving this connection


def test_obs_before_any_instruction_is_refused(server, peer) -> None:
    with peer(server.stream_url) as p:
        error = p.request(obs(3, p.hello.cameras))
        assert isinstance(error, wire.Error) and (error.code, error.seq) == ("no_instruction", 3)
        chunk = p.request(obs(4, p.hello.cameras, instruction="open the drawer", sync=True), timeout_s=60)
        assert isinstance(chunk, wire.Chunk) and chunk.seq == 4


def test_other_sessions_were_undisturbed(server, bystander) -> None:
    pong = bystander.request(wire.Ping(9.0))
    assert isinstance(pong, wire.Pong) and pong.t == 9.0
    status, text = server.get("/metrics")
    assert status == 200 and metric(text, 'oasis_errors_total{code="bad_observation"}') >= 9
    assert metric(text, "oasis_sessions") == 1  # only the bystander is left


# --- auth, limits, slots ----------------------------------------------------------------------------------


def test_upgrade_without_the_right_token_is_refused_with_401(secured) -> None:
    for headers in (None, {"Authorization": "Bearer wrong"}, {"Authorization": f"Api-Key {TOKEN}"}):
        with pytest.raises(InvalidStatus) as info:
            websockets.sync.client.connect(secured.stream_url, additional_headers=headers, open_timeout=30).close()
        assert info.value.response.status_code == 401
    with websockets.sync.client.connect(
        secured.stream_url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, open_timeout=30
    ) as ws:
        assert isinstance(wire.decode_server_message(ws.recv(timeout=30)), wire.ServerHello)


def test_frame_over_the_limit_closes_with_1009_and_others_keep_serving(secured, peer) -> None:
    # the close must reach the client every time, also when the frame is larger than the sockets' buffers
    sizes_mib = [1.5, 16, 64] * 2
    codes: list[int | None] = []
    with peer(secured.stream_url, TOKEN) as other:
        for size_mib in sizes_mib:
            with peer(secured.stream_url, TOKEN) as p:
                try:
                    p.send(bytes(int(size_mib * (1 << 20))))
                    p.ws.recv(timeout=30)
                except ConnectionClosed as closed:  # while sending (refused at the frame's header) or after
                    codes.append(closed.rcvd.code if closed.rcvd is not None else None)
        assert isinstance(other.request(wire.Ping(2.0)), wire.Pong)
    assert codes == [1009] * len(sizes_mib)
    poll_until(lambda: metric(secured.get("/metrics")[1], 'oasis_errors_total{code="too_large"}') == len(sizes_mib))


def test_busy_when_no_slot_is_free_and_a_vanished_client_frees_its_slot(secured, peer) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with peer(secured.stream_url, TOKEN), peer(secured.stream_url, TOKEN) as second:
        with websockets.sync.client.connect(secured.stream_url, additional_headers=headers, open_timeout=30) as third:
            error = wire.decode_server_message(third.recv(timeout=30))
            assert isinstance(error, wire.Error) and (error.code, error.fatal) == ("busy", True)
            assert closed_code(third) == 4409
        # the second client vanishes without a close handshake
        second.ws.socket.shutdown(socket.SHUT_RDWR)
        second.ws.socket.close()
        poll_until(lambda: metric(secured.get("/metrics")[1], "oasis_sessions") == 1)
        with peer(secured.stream_url, TOKEN) as replacement:
            assert isinstance(replacement.hello, wire.ServerHello)


# --- CLI refusals (no model is loaded) --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--ckpt", "missing.safetensors"], "no such file"),
        (["--ckpt", __file__, "--host", "0.0.0.0"], "refusing to bind 0.0.0.0 without a token"),
        (["--ckpt", __file__, "--rerun", "save", "x.txt"], "--rerun save: 'x.txt' must end in .rrd"),
        (["--ckpt", __file__, "--rerun", "sideways"], "--rerun: unknown mode 'sideways'"),
        (["--ckpt", __file__, "--prompt-buckets", "32,16"], "expected ascending positive integers like 16,32,64"),
        (["--ckpt", __file__, "--compile", "fast"], "argument --compile: invalid choice: 'fast'"),
        (["--ckpt", __file__, "--max-batch", "0"], "max_batch must be at least 1, got 0"),
    ],
)
def test_cli_refuses_with_a_clear_message(launch_serve, args: list[str], needle: str) -> None:
    served = launch_serve(*args)
    assert served.proc.wait(60) == 2
    served.wait_for_log(re.escape(needle), 10)


def test_a_checkpoint_that_fails_to_load_exits_1_with_the_reason(launch_serve) -> None:
    served = launch_serve("--ckpt", __file__)  # a Python file, not a checkpoint
    assert served.proc.wait(120) == 1
    served.wait_for_log("could not load the model: ", 10)


# --- lifecycle --------------------------------------------------------------------------------------------


def _signal_while_in_flight(running, p, sig: int) -> int:
    """Send sync frames until /metrics shows one in inference, then signal the server; returns that seq."""
    for seq in range(20):
        p.send(obs(seq, p.hello.cameras, sync=True))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if metric(running.get("/metrics")[1], "oasis_inference_in_flight") == 1:
                running.proc.send_signal(sig)
                return seq
            try:
                assert isinstance(wire.decode_server_message(p.ws.recv(timeout=0.01)), wire.Chunk)
                break  # finished before we looked: try the next frame
            except TimeoutError:
                pass
    pytest.fail("never caught an inference in flight")


def test_sigterm_finishes_the_inference_in_flight_closes_with_1001_and_exits_0(served, tiny_checkpoint, peer) -> None:
    with served(tiny_checkpoint) as running, peer(running.stream_url) as p:
        p.request(wire.Reset("wipe the table"))
        attempt = _signal_while_in_flight(running, p, signal.SIGTERM)
        chunk = p.recv(60)
        assert isinstance(chunk, wire.Chunk) and chunk.seq == attempt
        assert closed_code(p.ws) == 1001
        assert running.proc.wait(60) == 0


# --- scheduling, with the stand-in policy in-process ------------------------------------------------------

STANDIN_CAMERAS = ["front", "wrist"]


def small_obs(seq: int, **kwargs: Any) -> wire.Obs:
    tiny = np.zeros((8, 8, 3), np.uint8)
    state = np.array([seq, 0, 0, 0, 0, 0, 0], np.float32)
    return wire.Obs(seq=seq, t=float(seq), images={c: tiny for c in STANDIN_CAMERAS}, state=state, **kwargs)


def test_readyz_is_503_until_the_model_is_warm_and_the_hello_waits(standin_server) -> None:
    loaded = threading.Event()
    with standin_server(load_gate=loaded) as srv:
        assert srv.get("/healthz") == (200, "ok\n")
        assert srv.get("/readyz") == (503, json.dumps({"status": "loading"}, separators=(",", ":")))
        assert srv.get("/metadata")[0] == 503
        with websockets.sync.client.connect(srv.stream_url, open_timeout=30) as ws:  # upgraded, no hello yet
            with pytest.raises(TimeoutError):
                ws.recv(timeout=0.2)
            loaded.set()
            assert isinstance(wire.decode_server_message(ws.recv(timeout=30)), wire.ServerHello)
        assert srv.get("/readyz")[0] == 200


def test_the_thread_that_loaded_the_policy_runs_every_inference(standin_server, peer) -> None:
    # torch.compile's CUDA graphs (reduce-overhead) belong to the thread that recorded them in the warm-up
    with standin_server() as srv, peer(srv.stream_url) as p, peer(srv.stream_url) as q:
        for session in (p, q):
            session.request(wire.Reset("pick"))
        for seq in range(3):
            for session in (p, q):
                assert isinstance(session.request(small_obs(seq, sync=True)), wire.Chunk)
    assert srv.policy.loaded_on is not None and srv.policy.threads == {srv.policy.loaded_on}
    assert srv.policy.loaded_on != threading.get_ident()


def test_latest_frame_wins_while_the_model_is_busy(standin_server, peer) -> None:
    with standin_server() as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        srv.policy.gate.clear()
        p.send(small_obs(0))
        srv.policy.wait_calls(1)  # frame 0 is in inference
        for seq in range(1, 10):
            p.send(small_obs(seq))
        poll_until(lambda: srv.ctx.counters.frames_received == 10)
        srv.policy.gate.set()
        first, second = p.recv(), p.recv()
    assert isinstance(first, wire.Chunk) and (first.seq, first.dropped) == (0, 0)
    assert isinstance(second, wire.Chunk) and (second.seq, second.dropped) == (9, 8)
    assert second.actions[0, 0] == 9.0  # the policy saw frame 9's state
    assert srv.ctx.counters.frames_dropped == 8


def test_streaming_is_limited_to_rate_hz_per_session(standin_server, peer) -> None:
    rate_hz = 10.0
    with standin_server(rate_hz=rate_hz) as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        chunks: list[wire.Chunk] = []
        sent = 0
        while len(chunks) < 6:  # keep the mailbox full: a frame every few ms
            p.send(small_obs(sent))
            sent += 1
            assert sent < 5000, "too few chunks"
            with contextlib.suppress(TimeoutError):
                chunks.append(wire.decode_server_message(p.ws.recv(timeout=0.003)))
        while sum(c.dropped for c in chunks) + len(chunks) < sent:
            chunks.append(p.recv())
    starts = np.array([t for t, _ in srv.policy.calls])
    # the k-th start is never before the k-th point of the session's grid (a late start may be made up by the
    # next one, so two starts can be closer than a period)
    assert (starts - starts[0] >= np.arange(len(starts)) / rate_hz - 0.002).all(), np.diff(starts)
    assert sum(c.dropped for c in chunks) + len(chunks) == sent
    assert all(c.timing.queue_ms < 1e3 / rate_hz + 50 for c in chunks)  # never older than a period (+ slack)


def test_sync_frames_are_answered_one_by_one_without_the_rate_limit(standin_server, peer) -> None:
    with standin_server(rate_hz=0.5) as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        started = time.monotonic()
        for seq in range(5):
            p.send(small_obs(seq, sync=True))
        chunks = [p.recv() for _ in range(5)]
        elapsed = time.monotonic() - started
    assert [(c.seq, c.dropped, c.actions[0, 0]) for c in chunks] == [(s, 0, float(s)) for s in range(5)]
    assert elapsed < 2.0  # five streaming frames at 0.5 Hz would take 8 s


def test_ready_sessions_are_batched(standin_server, peer) -> None:
    with standin_server() as srv, peer(srv.stream_url) as a, peer(srv.stream_url) as b, peer(srv.stream_url) as c:
        for p in (a, b, c):
            p.request(wire.Reset("pick"))
        srv.policy.gate.clear()
        a.send(small_obs(1, sync=True))
        srv.policy.wait_calls(1)
        b.send(small_obs(2, sync=True))
        c.send(small_obs(3, sync=True))
        poll_until(lambda: srv.ctx.counters.frames_received == 3)
        srv.policy.gate.set()
        replies = [a.recv().seq, b.recv().seq, c.recv().seq]
    assert replies == [1, 2, 3]
    assert [len(states) for _, states in srv.policy.wait_calls(2)] == [1, 2]


def test_reset_bumps_the_epoch_and_drops_the_stale_pending_frame(standin_server, peer) -> None:
    with standin_server() as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        srv.policy.gate.clear()
        p.send(small_obs(0))
        srv.policy.wait_calls(1)
        p.send(small_obs(1))  # pending, then made stale by the reset
        ack = p.request(wire.Reset("place"))
        assert ack == wire.ResetAck(2, "place")
        srv.policy.gate.set()
        old = p.recv()
        new = p.request(small_obs(2))
    assert isinstance(old, wire.Chunk) and (old.seq, old.epoch) == (0, 1)
    assert isinstance(new, wire.Chunk) and (new.seq, new.epoch, new.dropped) == (2, 2, 1)


def test_inference_failure_is_an_internal_error_and_the_session_goes_on(standin_server, peer) -> None:
    with standin_server() as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        srv.policy.fail_next = RuntimeError("CUDA out of memory")
        error = p.request(small_obs(5, sync=True))
        assert isinstance(error, wire.Error)
        assert (error.code, error.seq, error.fatal) == ("internal", 5, False)
        assert "RuntimeError: CUDA out of memory" in error.message
        assert isinstance(p.request(small_obs(6, sync=True)), wire.Chunk)
    assert srv.ctx.counters.errors["internal"] == 1


def test_too_many_sync_frames_waiting_is_refused(standin_server, peer) -> None:
    with standin_server(max_sync_pending=2) as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        srv.policy.gate.clear()
        p.send(small_obs(0, sync=True))
        srv.policy.wait_calls(1)
        for seq in (1, 2, 3):
            p.send(small_obs(seq, sync=True))
        error = p.recv()
        assert isinstance(error, wire.Error) and error.seq == 3 and "2 sync frames already wait" in error.message
        srv.policy.gate.set()
        assert [p.recv().seq for _ in range(3)] == [0, 1, 2]


def test_stop_finishes_the_inference_in_flight_then_closes_with_1001(standin_server, peer) -> None:
    with standin_server() as srv, peer(srv.stream_url) as p:
        p.request(wire.Reset("pick"))
        srv.policy.gate.clear()
        p.send(small_obs(4, sync=True))
        srv.policy.wait_calls(1)
        srv.server.should_exit = True  # what SIGTERM does
        poll_until(srv.ctx.stopping.is_set)
        with pytest.raises(TimeoutError):
            p.ws.recv(timeout=0.2)  # nothing closes while the model is busy
        srv.policy.gate.set()
        chunk = p.recv()
        assert isinstance(chunk, wire.Chunk) and chunk.seq == 4
        assert closed_code(p.ws) == 1001
        srv.thread.join(15)
        assert not srv.thread.is_alive()
