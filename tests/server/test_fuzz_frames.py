"""Mutated valid frames against the real server, on both endpoints: each gets a valid reply or an error that is
not ``internal``, the connection stays open, and the server still serves a valid frame afterwards."""

from __future__ import annotations

import re

import frame_fuzz
import numpy as np
import pytest
import websockets.sync.client

from oasis_client import wire

FRAMES_PER_ENDPOINT = 1000  # seeded: the same frames every run
BATCH = 5  # native frames sent before each ping: back-to-back replies wait ~40 ms for a TCP ACK on loopback
CODES = {code.value for code in wire.ErrorCode} - {wire.ErrorCode.INTERNAL.value}
DEEP = b"\x91" * frame_fuzz.DEEP_DEPTH


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint):
    with served(tiny_checkpoint) as running:
        yield running
        metrics = running.get("/metrics")[1]
        assert re.search(r'^oasis_errors_total\{code="internal"\} 0$', metrics, re.MULTILINE), metrics


def images(cameras: list[str]) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {name: rng.integers(0, 255, (56, 56, 3), dtype=np.uint8) for name in cameras}


def libero_obs(cameras: list[str]) -> dict:
    first, second = images(cameras).values()
    state = np.array([0.4, 0, 0.3, 3.1, 0, 0, 0.04, -0.04])
    return {
        "observation/image": first,
        "observation/wrist_image": second,
        "observation/state": state,
        "prompt": "pick up the bowl",
    }


def valid_obs(cameras: list[str], seq: int) -> wire.Obs:
    return wire.Obs(seq, 1.0, dict(images(cameras)), np.array([0.4, 0, 0.3, 3.1, 0, 0, 0], np.float32), sync=True)


def native_answers(p, frames: list[bytes | str], probe: float) -> list[wire.ServerMessage]:
    """What the server sent up to the pong of a ping sent right after ``frames``; each must decode."""
    for frame in frames:
        p.send(frame)
    p.send(wire.Ping(probe))
    answers = []
    for _ in range(100):
        answers.append(p.recv(30))  # decode_server_message: refuses anything that is not a valid message
        if isinstance(answers[-1], wire.Pong) and answers[-1].t == probe:
            return answers
    pytest.fail(f"no pong among {answers}")


def assert_not_internal(answers: list[wire.ServerMessage], what: object) -> None:
    for answer in answers:
        if isinstance(answer, wire.Error):
            assert answer.code in CODES and not answer.fatal, (what, answer)
            assert len(answer.message) < 300, answer.message


def test_native_endpoint_answers_mutated_frames_and_keeps_serving(server, peer) -> None:
    with peer(server.stream_url) as p:
        cameras = p.hello.cameras
        p.request(wire.Reset("pick up the bowl"))  # so that obs frames that survive mutation are inferred
        frames = [
            wire.ClientHello("fuzz", "mock", 20.0, {cameras[0]: np.eye(4)}).to_dict(),
            wire.Reset("pick up the bowl", episode="e1").to_dict(),
            valid_obs(cameras, 1).to_dict(),
            wire.Obs(2, 1.0, {c: wire.Jpeg(b"\xff\xd8\xff\xd9") for c in cameras}, np.zeros(7)).to_dict(),
            wire.Ping(1.0).to_dict(),
        ]
        mutated = list(frame_fuzz.mutated_frames(frames, FRAMES_PER_ENDPOINT, seed=6))
        for i in range(0, len(mutated), BATCH):
            batch = mutated[i : i + BATCH]
            assert_not_internal(native_answers(p, batch, probe=1e6 + i), [frame[:60] for frame in batch])
        p.send(valid_obs(cameras, 10**9))
        for _ in range(100):  # the valid frame's chunk, after whatever the mutated frames still had coming
            answer = p.recv(60)
            assert_not_internal([answer], "after the fuzz")
            if isinstance(answer, wire.Chunk) and answer.seq == 10**9:
                break
        else:
            pytest.fail("the valid frame after the fuzz got no chunk")
        assert answer.actions.shape == (8, 7)


def test_openpi_endpoint_answers_mutated_frames_and_keeps_serving(server) -> None:
    with websockets.sync.client.connect(server.ws_url, compression=None, open_timeout=30) as ws:
        cameras = wire.unpackb(ws.recv(timeout=30))["cameras"]
        served = 0
        for i, frame in enumerate(frame_fuzz.mutated_frames([libero_obs(cameras)], FRAMES_PER_ENDPOINT, seed=7)):
            ws.send(frame)
            reply = ws.recv(timeout=30)  # lockstep: one reply per frame
            if isinstance(reply, str):
                assert reply.split(":")[0] in CODES and len(reply) < 300, (i, reply)
            else:
                assert wire.unpackb(reply)["actions"].shape == (8, 7)
                served += 1
        assert served > 10  # some mutations leave a valid observation
        ws.send(wire.packb(libero_obs(cameras)))
        assert wire.unpackb(ws.recv(timeout=60))["actions"].shape == (8, 7)


def test_the_issue_cases_are_refused_by_name_on_both_endpoints(server, peer) -> None:
    with peer(server.stream_url) as p:
        cameras = p.hello.cameras
        envelope = {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [0]}
        obs = valid_obs(cameras, 5).to_dict()
        native = {
            "deep dtype": (
                {**obs, "state": {**envelope, "dtype": frame_fuzz.Raw(DEEP + b"\xa3<f4")}},
                "array 'state': dtype must be a short string like '<f4', got a list of 1",
            ),
            "deep shape": (
                {**obs, "state": {**envelope, "shape": frame_fuzz.Raw(DEEP + b"\x00")}},
                "array 'state': shape must hold non-negative ints, got a list of 1",
            ),
            "list type": ({"type": []}, "unknown message type a list of 0"),
            "bare extrinsics": (
                {**wire.ClientHello("c", "mock", 20.0).to_dict(), "camera_extrinsics": np.eye(4)},
                "'camera_extrinsics' must map camera names to 4x4 matrices, got an array",
            ),
        }
        for name, (frame, needle) in native.items():
            error = p.request(frame_fuzz.pack(frame))
            assert isinstance(error, wire.Error) and error.code == "bad_message", (name, error)
            assert error.message.startswith(needle) and not error.fatal, (name, error.message)
        assert p.request(wire.Ping(2.5)).t == 2.5
    with websockets.sync.client.connect(server.ws_url, compression=None, open_timeout=30) as ws:
        ws.recv(timeout=30)
        for field, value in (("dtype", DEEP + b"\xa3<f4"), ("shape", DEEP + b"\x00")):
            obs = {**libero_obs(cameras), "observation/state": {**envelope, field: frame_fuzz.Raw(value)}}
            ws.send(frame_fuzz.pack(obs))
            assert ws.recv(timeout=30).startswith(f"bad_message: array 'observation/state': {field} must")
        ws.send(wire.packb(libero_obs(cameras)))
        assert wire.unpackb(ws.recv(timeout=60))["actions"].shape == (8, 7)
