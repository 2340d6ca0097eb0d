"""The codec and the message types: openpi's byte layout, round trips, and every malformed input refused."""

from __future__ import annotations

import dataclasses
import math
import tracemalloc

import frame_fuzz
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oasis_client import codec, wire
from oasis_client.wire import ErrorCode, ProtocolError


def ndarray_map(data: bytes, dtype: str, shape: list[int], key_type: type = bytes) -> dict:
    k = (lambda s: s.encode()) if key_type is bytes else (lambda s: s)
    return {k("__ndarray__"): True, k("data"): data, k("dtype"): dtype, k("shape"): shape}


def obs_dict(**overrides: object) -> dict:
    image = np.zeros((4, 4, 3), np.uint8)
    d = {"type": "obs", "seq": 1, "t": 0.5, "images": {"front": image}, "state": np.zeros(7, np.float32)}
    d.update(overrides)
    return d


def refused(data: bytes, decode=wire.decode_client_message) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(data)
    return info.value


# --- layout -----------------------------------------------------------------------------------------------


def test_golden_bytes_match_openpi_layout() -> None:
    expected = (
        b"\x81\xa7actions\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x08"
        + np.arange(2, dtype=np.float32).tobytes()
        + b"\xc4\x05dtype\xa3<f4\xc4\x05shape\x91\x02"
    )
    assert wire.packb({"actions": np.arange(2, dtype=np.float32)}) == expected


def test_arrays_decode_from_binary_and_str_keys_as_readonly_views() -> None:
    values = np.arange(6, dtype="<i2").reshape(2, 3)
    for key_type in (bytes, str):
        decoded = wire.unpackb(msgpack.packb({"a": ndarray_map(values.tobytes(), "<i2", [2, 3], key_type)}))["a"]
        np.testing.assert_array_equal(decoded, values)
        assert decoded.dtype == np.dtype("<i2") and not decoded.flags.writeable


def test_numpy_scalars_and_non_contiguous_arrays_round_trip() -> None:
    view = np.arange(12, dtype=np.float64).reshape(3, 4)[:, ::2]
    decoded = wire.unpackb(wire.packb({"x": np.float32(1.5), "v": view, "u": np.array(["ab", "c"])}))
    assert decoded["x"] == np.float32(1.5) and isinstance(decoded["x"], np.float32)
    np.testing.assert_array_equal(decoded["v"], view)
    assert decoded["u"].tolist() == ["ab", "c"]


def test_every_message_round_trips() -> None:
    image = np.random.default_rng(0).integers(0, 255, (5, 6, 3), dtype=np.uint8)
    timing = wire.Timing(1.0, 2.0, 3.0, 4.0, 10.5)
    arrays = {"actions": np.ones((8, 7), np.float32), "trajectory": np.ones((8, 6), np.float32)}
    hello = wire.ServerHello(
        server="s",
        model={"name": "m", "sha256": "ab", "params": 3},
        chunk_size=8,
        state_dim=7,
        action_dim=7,
        cameras=["front"],
        image_size=[224, 224],
        rate_hz=20.0,
        action_space={"frame": "ee"},
        trajectory_frame="front",
        max_frame_bytes=1 << 20,
    )
    client_msgs = [
        wire.ClientHello("c", "mock", 20.0, {"front": np.eye(4)}),
        wire.Reset("pick up the cube", episode="e1"),
        wire.Obs(
            3, 1.25, {"front": image, "wrist": wire.Jpeg(b"\xff\xd8")}, np.arange(7, dtype=np.float32), "go", True
        ),
        wire.Ping(2.5),
    ]
    server_msgs = [
        hello,
        wire.ResetAck(2, "pick"),
        wire.Chunk(3, 1.25, 2, arrays["actions"], arrays["trajectory"], np.zeros((8, 7), np.float32), timing, 4),
        wire.Error(ErrorCode.BUSY.value, "full", seq=None, fatal=True),
        wire.Pong(2.5, 1e9),
    ]
    for msg in client_msgs:
        back = wire.decode_client_message(wire.encode(msg))
        assert type(back) is type(msg)
        assert repr(back) == repr(msg)
    for msg in server_msgs:
        back = wire.decode_server_message(wire.encode(msg))
        assert type(back) is type(msg)
        assert repr(back) == repr(msg)


def test_every_message_is_exactly_its_documented_map() -> None:
    """The bytes on the wire: each message's map, keys in this order, optional keys left out as documented."""
    image, state = np.zeros((2, 2, 3), np.uint8), np.arange(7, dtype=np.float32)
    actions, trajectory = np.ones((8, 7), np.float32), np.ones((8, 6), np.float32)
    timing = {"queue_ms": 1.0, "preprocess_ms": 2.0, "model_ms": 3.0, "postprocess_ms": 4.0, "server_ms": 10.5}
    gaps = np.full(8, 0.02, np.float32)
    consistency = wire.Consistency(gaps, gaps, 0.02, 0.03, 0.1, 0.2)
    hello = dict(
        server="s",
        model={"name": "m"},
        chunk_size=8,
        state_dim=7,
        action_dim=7,
        cameras=["front"],
        image_size=[56, 56],
        rate_hz=20.0,
        action_space={"frame": "ee"},
        trajectory_frame="front",
        max_frame_bytes=1 << 20,
    )
    cases = [
        (
            wire.ServerHello(**hello),
            {**hello, "extrinsics": {}, "intrinsics": {}, "openpi": {}, "protocol": 1, "type": "hello"},
        ),
        (
            wire.ServerHello(**hello, rerun_recording_id="r"),
            {
                **hello,
                "extrinsics": {},
                "intrinsics": {},
                "rerun_recording_id": "r",
                "openpi": {},
                "protocol": 1,
                "type": "hello",
            },
        ),
        (
            wire.ClientHello("c", "mock", 20.0),
            {"client": "c", "robot": "mock", "control_hz": 20.0, "camera_extrinsics": {}, "type": "hello"},
        ),
        (wire.Reset("pick"), {"instruction": "pick", "episode": None, "type": "reset"}),
        (wire.ResetAck(2, "pick"), {"epoch": 2, "instruction": "pick", "type": "reset"}),
        (
            wire.Obs(3, 1.25, {"front": image, "wrist": wire.Jpeg(b"\xff\xd8")}, state),
            {
                "type": "obs",
                "seq": 3,
                "t": 1.25,
                "images": {"front": image, "wrist": {"jpeg": b"\xff\xd8"}},
                "state": state,
            },
        ),
        (
            wire.Obs(3, 1.25, {"front": image}, state.astype(np.float64), "go", True),
            {
                "type": "obs",
                "seq": 3,
                "t": 1.25,
                "images": {"front": image},
                "state": state,
                "instruction": "go",
                "sync": True,
            },
        ),
        (
            wire.Chunk(3, 1.25, 2, actions, trajectory.astype(np.float64), actions, wire.Timing(**timing), 4),
            {
                "type": "chunk",
                "seq": 3,
                "t": 1.25,
                "epoch": 2,
                "actions": actions,
                "trajectory": trajectory,
                "targets": actions,
                "timing": timing,
                "dropped": 4,
            },
        ),
        (
            wire.Chunk(3, 1.25, 2, actions, trajectory, actions, wire.Timing(**timing), 4, consistency),
            {
                "type": "chunk",
                "seq": 3,
                "t": 1.25,
                "epoch": 2,
                "actions": actions,
                "trajectory": trajectory,
                "targets": actions,
                "timing": timing,
                "dropped": 4,
                "consistency": {
                    "position_m": gaps,
                    "rotation_rad": gaps,
                    "position_mean_m": 0.02,
                    "position_max_m": 0.03,
                    "rotation_mean_rad": 0.1,
                    "rotation_max_rad": 0.2,
                    "previous_m": None,  # nil: no previous chunk this episode
                    "shared_steps": 0,
                },
            },
        ),
        (wire.Error("busy", "full"), {"code": "busy", "message": "full", "fatal": False, "type": "error"}),
        (
            wire.Error("busy", "full", seq=2, fatal=True),
            {"code": "busy", "message": "full", "seq": 2, "fatal": True, "type": "error"},
        ),
        (wire.Ping(2.5), {"t": 2.5, "type": "ping"}),
        (wire.Pong(2.5, 1e9), {"t": 2.5, "server_time": 1e9, "type": "pong"}),
    ]
    for msg, expected in cases:
        assert wire.encode(msg) == wire.packb(expected), msg


def test_a_chunk_is_checked_inside_its_timing_and_across_its_arrays() -> None:
    chunk = wire.Chunk(3, 1.0, 1, np.zeros((8, 7)), np.zeros((8, 6)), np.zeros((8, 7)), wire.Timing(1, 2, 3, 4, 5), 0)
    frame = chunk.to_dict()
    del frame["timing"]["model_ms"]
    error = refused(wire.packb(frame), wire.decode_server_message)
    assert (error.message, error.seq) == ("chunk is missing 'timing.model_ms' (float)", 3)
    frame = {**chunk.to_dict(), "trajectory": np.zeros((7, 6), np.float32)}
    error = refused(wire.packb(frame), wire.decode_server_message)
    assert error.message == "'trajectory' must have shape 8x6, got [7, 6]"


def test_decoded_messages_are_frozen() -> None:
    ping = wire.decode_client_message(wire.encode(wire.Ping(2.5)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        ping.t = 3.0  # type: ignore[misc]


def test_obs_state_list_is_accepted_as_float32() -> None:
    obs = wire.decode_client_message(wire.packb(obs_dict(state=[0, 1, 2, 3, 4, 5, 1])))
    assert isinstance(obs, wire.Obs) and obs.state.dtype == np.float32 and obs.state[6] == 1.0


def test_hello_from_another_protocol_version_is_refused() -> None:
    hello = {"type": "hello", "protocol": 2, "server": "future"}
    assert "protocol 2" in refused(wire.packb(hello), wire.decode_server_message).message


# --- malformed input --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"\xc1", "not valid msgpack"),
        (b"\x92\x01", "not valid msgpack"),  # truncated array
        (b"\x01\x02", "more than one msgpack value"),
        (b"\xd4\x05\x00", "extension type 5"),
        (msgpack.packb([1, 2]), "must hold a msgpack map"),
        (msgpack.packb({1: 2}), "not valid msgpack"),  # non-string key
        (msgpack.packb({"type": "teleport"}), "unknown message type 'teleport'"),
        (msgpack.packb({"seq": 1}), "unknown message type None"),
    ],
)
def test_malformed_frames_are_refused_with_a_named_problem(data: bytes, needle: str) -> None:
    error = refused(data)
    assert error.code is ErrorCode.BAD_MESSAGE and needle in error.message


@pytest.mark.parametrize(
    ("dtype", "needle"),
    [
        ("|O", "not allowed"),
        ("|V8", "not allowed"),
        ("<c8", "not allowed"),
        ("<M8[ns]", "not allowed"),
        ("f4,i4", "not allowed"),
        ("nonsense", "not a numpy dtype"),
        ("|S0", "not allowed"),
    ],
)
def test_dangerous_or_bogus_dtypes_are_refused(dtype: str, needle: str) -> None:
    data = msgpack.packb({"type": "ping", "t": 0, "x": ndarray_map(b"\x00" * 8, dtype, [1])})
    assert needle in refused(data).message


def test_array_whose_data_disagrees_with_shape_and_dtype_is_refused() -> None:
    data = msgpack.packb({"type": "ping", "t": 0, "x": ndarray_map(b"\x00" * 10, "<f4", [3])})
    assert refused(data).message == "array 'x' of shape [3] and dtype <f4 needs 12 bytes, data has 10"


def test_shape_claiming_gigabytes_is_refused_before_allocating() -> None:
    data = msgpack.packb({"type": "ping", "t": 0, "x": ndarray_map(b"\x00" * 12, "<f8", [100_000, 100_000, 3])})
    tracemalloc.start()
    try:
        error = refused(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "needs 240000000000 bytes" in error.message
    assert peak < 1 << 20


@pytest.mark.parametrize(("depth", "ok"), [(codec.MAX_DEPTH, True), (codec.MAX_DEPTH + 1, False), (5000, False)])
def test_nesting_depth_is_limited(depth: int, ok: bool) -> None:
    nested: object = 1
    for _ in range(depth - 1):
        nested = {"a": nested}
    data = (
        b"\x81\xa1a" * (depth - 1) + b"\x81\xa4type\xa4ping"
        if depth > 1000
        else msgpack.packb({"type": "ping", "t": 0, "n": nested})
    )
    if ok:
        assert isinstance(wire.decode_client_message(data), wire.Ping)
    else:
        assert "deeper than" in refused(data).message


@pytest.mark.parametrize(
    ("overrides", "code", "needle"),
    [
        ({"state": np.array([0, 1, math.nan, 0, 0, 0, 0], np.float32)}, ErrorCode.BAD_OBSERVATION, "NaN or inf"),
        ({"state": [0, 0, math.inf]}, ErrorCode.BAD_OBSERVATION, "NaN or inf"),
        ({"state": np.zeros((2, 7), np.float32)}, ErrorCode.BAD_OBSERVATION, "shape N"),
        ({"state": "zeros"}, ErrorCode.BAD_OBSERVATION, "'state' must be an array"),
        ({"state": np.array(["a"])}, ErrorCode.BAD_OBSERVATION, "must be numeric"),
        ({"images": {}}, ErrorCode.BAD_OBSERVATION, "non-empty map"),
        ({"images": {"front": 3}}, ErrorCode.BAD_OBSERVATION, "image 'front' must be an HxWx3 uint8 array"),
        ({"images": {"front": {"png": b""}}}, ErrorCode.BAD_OBSERVATION, "image 'front'"),
        ({"seq": True}, ErrorCode.BAD_MESSAGE, "'seq' must be an int"),
        ({"t": math.inf}, ErrorCode.BAD_MESSAGE, "'t' must be finite"),
        ({"sync": 1}, ErrorCode.BAD_MESSAGE, "'sync' must be a bool"),
        ({"instruction": "x" * 4097}, ErrorCode.BAD_MESSAGE, "at most 4096"),
    ],
)
def test_bad_obs_fields_are_refused_with_the_frame_seq(overrides: dict, code: ErrorCode, needle: str) -> None:
    error = refused(wire.packb(obs_dict(**overrides)))
    assert error.code is code and needle in error.message
    assert error.seq == (None if overrides.get("seq") is True else 1)


def test_missing_fields_are_named() -> None:
    no_state = obs_dict()
    del no_state["state"]
    assert refused(wire.packb(no_state)).message == "obs is missing 'state' (float32 array)"
    assert refused(wire.packb({"type": "reset"})).message == "reset is missing 'instruction' (str)"


def test_protocol_error_becomes_a_non_fatal_error_message() -> None:
    error = wire.Error.from_protocol_error(ProtocolError(ErrorCode.BAD_OBSERVATION, "state must have 7 values", seq=9))
    back = wire.decode_server_message(wire.encode(error))
    assert back == wire.Error("bad_observation", "state must have 7 values", seq=9, fatal=False)


# --- fuzz -------------------------------------------------------------------------------------------------

_leaves = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16)
)
_keys = st.sampled_from(
    [
        "type",
        "seq",
        "t",
        "images",
        "state",
        "instruction",
        "sync",
        "__ndarray__",
        "data",
        "dtype",
        "shape",
        "jpeg",
        "front",
        "epoch",
    ]
) | st.text(max_size=4)
_values = st.recursive(
    _leaves, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_keys, inner, max_size=5), max_leaves=20
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_fuzz_arbitrary_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    for decode in (wire.decode_client_message, wire.decode_server_message):
        try:
            decode(data)
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(_keys, _values, max_size=8), st.sampled_from(["obs", "reset", "ping", "hello", "chunk", "error"])
)
def test_fuzz_structured_maps_decode_or_raise_protocol_error(obj: dict, kind: str) -> None:
    data = msgpack.packb({**obj, "type": kind}, use_bin_type=True)
    for decode in (wire.decode_client_message, wire.decode_server_message):
        try:
            decode(data)
        except ProtocolError:
            pass


@settings(max_examples=100, deadline=None)
@given(
    st.sampled_from(["|u1", "<i2", ">i4", "<u8", "<f2", "<f4", ">f8", "|b1"]),
    st.lists(st.integers(0, 5), max_size=4),
    st.randoms(use_true_random=False),
)
def test_fuzz_arrays_round_trip_exactly(dtype: str, shape: list[int], rng: object) -> None:
    count = int(np.prod(shape)) if shape else 1
    raw = bytes(rng.getrandbits(8) for _ in range(count * np.dtype(dtype).itemsize))  # type: ignore[attr-defined]
    array = np.frombuffer(raw, dtype=dtype).reshape(shape)
    back = wire.unpackb(wire.packb({"a": array}))["a"]
    assert back.dtype == array.dtype and back.shape == array.shape and back.tobytes() == array.tobytes()


# --- the decoders never raise anything but ProtocolError, and their messages stay short ----------------------


def _refused_or_decoded(data: bytes, decode) -> ProtocolError | None:
    try:
        decode(data)
    except ProtocolError as e:
        return e
    return None


@pytest.mark.parametrize(
    ("field", "value"),
    [("dtype", b"\x91" * frame_fuzz.DEEP_DEPTH + b"\xa3<f4"), ("shape", b"\x91" * frame_fuzz.DEEP_DEPTH + b"\x00")],
)
def test_array_fields_nested_a_thousand_deep_are_refused_by_name(field: str, value: bytes) -> None:
    envelope = {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [0], field: frame_fuzz.Raw(value)}
    error = refused(frame_fuzz.pack(obs_dict(state=envelope)))
    assert error.code is ErrorCode.BAD_MESSAGE and error.message.startswith(f"array 'state': {field} must")
    assert "a list of 1" in error.message and len(error.message) < 120


def test_a_type_that_is_not_a_string_is_an_unknown_type() -> None:
    error = refused(msgpack.packb({"type": [], "seq": 4}))
    assert error.code is ErrorCode.BAD_MESSAGE and error.message.startswith("unknown message type a list of 0")
    assert error.seq == 4


def test_client_hello_with_a_bare_array_as_camera_extrinsics_is_refused_by_name() -> None:
    hello = {"type": "hello", "client": "c", "robot": "mock", "control_hz": 20.0, "camera_extrinsics": np.eye(4)}
    error = refused(wire.packb(hello))
    assert error.message == (
        "'camera_extrinsics' must map camera names to 4x4 matrices, got an array of dtype <f8 and shape [4, 4]"
    )


def test_huge_values_are_cut_short_in_error_messages() -> None:
    error = refused(wire.packb(obs_dict(images={b"x" * 100_000: np.zeros((4, 4, 3), np.uint8)})))
    assert error.message.endswith("... (100000 long)") and len(error.message) < 120


def test_fuzz_mutated_valid_frames_decode_or_raise_a_short_protocol_error() -> None:
    image = np.zeros((4, 4, 3), np.uint8)
    timing = wire.Timing(1.0, 2.0, 3.0, 4.0, 10.5)
    client_frames = [
        wire.ClientHello("c", "mock", 20.0, {"front": np.eye(4)}).to_dict(),
        wire.Reset("pick", episode="e1").to_dict(),
        wire.Obs(3, 1.25, {"front": image, "wrist": wire.Jpeg(b"\xff\xd8\xff\xd9")}, np.zeros(7), "go", True).to_dict(),
        wire.Ping(2.5).to_dict(),
    ]
    hello = wire.ServerHello(
        server="s",
        model={"name": "m"},
        chunk_size=8,
        state_dim=7,
        action_dim=7,
        cameras=["front"],
        image_size=[56, 56],
        rate_hz=20.0,
        action_space={"frame": "ee"},
        trajectory_frame="front",
        max_frame_bytes=1 << 20,
        extrinsics={"front": np.eye(4).tolist()},
        openpi={"keys": "libero"},
    )
    server_frames = [
        hello.to_dict(),
        wire.ResetAck(1, "pick").to_dict(),
        wire.Chunk(3, 1.0, 1, np.zeros((8, 7)), np.zeros((8, 6)), np.zeros((8, 7)), timing, 0).to_dict(),
        wire.Error("busy", "full", seq=2).to_dict(),
        wire.Pong(1.0, 2.0).to_dict(),
    ]
    outcomes = {"refused": 0, "decoded": 0}
    for frames, decode in ((client_frames, wire.decode_client_message), (server_frames, wire.decode_server_message)):
        for data in frame_fuzz.mutated_frames(frames, 1500, seed=22):
            if isinstance(data, str):
                continue  # text frames never reach the decoder
            error = _refused_or_decoded(data, decode)
            outcomes["refused" if error else "decoded"] += 1
            assert error is None or len(error.message) < 300, error.message
    assert min(outcomes.values()) > 100, outcomes  # the mutations reach both outcomes


def test_a_consistency_without_a_previous_chunk_goes_out_as_nil_and_comes_back_none() -> None:
    """The first chunk of an episode has no previous chunk to compare with: ``previous_m`` is None (a number kind's
    encode must not be handed it)."""
    arrays = (np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), np.zeros((8, 7), np.float32))
    figures = wire.Consistency(np.full(8, 0.01, np.float32), np.zeros(8, np.float32), 0.01, 0.01, 0.0, 0.0, None, 0)
    chunk = wire.Chunk(3, 1.25, 2, *arrays, wire.Timing(1.0, 2.0, 3.0, 4.0, 10.5), 0, figures)
    data = wire.encode(chunk)
    assert msgpack.unpackb(data, raw=False, strict_map_key=False)["consistency"]["previous_m"] is None
    back = wire.decode_server_message(data)
    assert isinstance(back, wire.Chunk) and back.consistency is not None
    assert back.consistency.previous_m is None and back.consistency.position_mean_m == pytest.approx(0.01)
    later = dataclasses.replace(figures, previous_m=0.002, shared_steps=7)
    again = wire.decode_server_message(wire.encode(dataclasses.replace(chunk, consistency=later)))
    assert isinstance(again, wire.Chunk) and again.consistency is not None
    assert again.consistency.previous_m == pytest.approx(0.002) and again.consistency.shared_steps == 7
