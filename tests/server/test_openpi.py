"""The openpi-compatible endpoint at /: stock openpi-client (its own venv, numpy<2) and raw frames."""

from __future__ import annotations

import json
import os
import re
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.sync.client
from websockets.exceptions import InvalidStatus

from oasis_client import wire
from oasis_server.server.config import DROID_REFUSAL, OpenpiKeys

TOKEN = "openpi-test-token"

# Runs under the openpi venv's interpreter: only stock openpi-client, numpy and the standard library.
STOCK_CLIENT = r"""
import json, sys
import numpy as np
from openpi_client import action_chunk_broker, image_tools, websocket_client_policy

host, port, token = sys.argv[1], int(sys.argv[2]), sys.argv[3]
policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=token)
rng = np.random.default_rng(0)

def camera():  # rendered at 256x256, padded down to 224x224 on the client, as openpi's examples do
    rendered = rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)
    return image_tools.convert_to_uint8(image_tools.resize_with_pad(rendered, 224, 224))

def libero(state=None):  # openpi's LIBERO example: eef position, axis-angle, the two finger joints
    state = np.array([0.05, -0.02, 1.1, 3.1, 0.02, -0.1, 0.02, -0.02]) if state is None else state
    return {"observation/image": camera(), "observation/wrist_image": camera(), "observation/state": state,
            "prompt": "pick up the black bowl"}

def droid():  # openpi's DROID example
    return {"observation/exterior_image_1_left": camera(), "observation/wrist_image_left": camera(),
            "observation/joint_position": np.zeros(7), "observation/gripper_position": np.zeros(1),
            "prompt": "pick up the fork"}

out = {"metadata": policy.get_server_metadata(), "replies": [], "refused": {}}
for _ in range(3):
    reply = policy.infer(libero())
    actions = reply["actions"]
    out["replies"].append({
        "actions": [list(actions.shape), str(actions.dtype), bool(np.isfinite(actions).all())],
        "replan": [len(a.tolist()) for a in actions[:5]],  # LIBERO's example executes the first 5 steps
        # LIBERO's gripper (-1 open .. +1 closed) against the targets' (ours: 0 open .. 1 closed)
        "gripper": np.abs(actions[:, 6] - (2 * reply["targets"][:, 6] - 1)).max().item(),
        "trajectory": list(reply["trajectory"].shape),
        "server_timing": sorted(reply["server_timing"]), "policy_timing": sorted(reply["policy_timing"]),
        "consistency": [sorted(reply["oasis_consistency"]), list(reply["oasis_consistency"]["position_m"].shape)],
    })
for name, obs in (("droid", droid()), ("seven values", libero(np.zeros(7)))):
    try:
        policy.infer(obs)
        out["refused"][name] = "no error raised"
    except RuntimeError as e:
        out["refused"][name] = str(e)
out["after_refusals"] = list(policy.infer(libero())["actions"].shape)
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=8)
out["broker"] = [list(broker.infer(libero())["actions"].shape) for _ in range(9)]
print(json.dumps(out))
"""

LIBERO_KEYS = {
    "keys": "libero",
    "images": {"observation/image": "third_person", "observation/wrist_image": "wrist"},
    "state": "observation/state",
    "layout": "libero",
    "prompt": "prompt",
}


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint):
    with served(tiny_checkpoint, env={"OASIS_TOKEN": TOKEN}) as running:
        yield running


def openpi_obs(cameras_keys: tuple[str, str] = ("observation/image", "observation/wrist_image"), **extra) -> dict:
    rng = np.random.default_rng(1)
    d = {key: rng.integers(0, 255, (56, 56, 3), dtype=np.uint8) for key in cameras_keys}
    state = np.array([0, 0, 0, 0, 0, 0, 0.04, -0.04])  # LIBERO's 8 values, gripper open
    d.update({"observation/state": state, "prompt": "close the drawer"}, **extra)
    return d


def connect(server, scheme: str = "Api-Key", token: str = TOKEN) -> websockets.sync.client.ClientConnection:
    return websockets.sync.client.connect(
        server.ws_url, additional_headers={"Authorization": f"{scheme} {token}"}, compression=None, open_timeout=30
    )


def run_stock_client(host: str, port: int, token: str, tmp_path: Path) -> dict[str, Any]:
    """STOCK_CLIENT against ``host:port`` in .venv-openpi (skips without it) -> what it printed, parsed."""
    python = os.environ.get("OASIS_OPENPI_PYTHON")
    if not python:
        pytest.skip("OASIS_OPENPI_PYTHON is unset: `make test` creates .venv-openpi with openpi-client==0.1.2")
    script = tmp_path / "stock_client.py"
    script.write_text(STOCK_CLIENT)
    done = subprocess.run([python, str(script), host, str(port), token], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_stock_openpi_client_works_unchanged(server, tmp_path) -> None:
    out = run_stock_client(server.host, server.port, TOKEN, tmp_path)
    assert out["metadata"]["protocol"] == 1 and out["metadata"]["cameras"] == ["third_person", "wrist"]
    assert out["metadata"]["openpi"] == LIBERO_KEYS
    first, *rest = out["replies"]
    for reply in out["replies"]:
        assert reply["actions"] == [[8, 7], "float32", True] and reply["trajectory"] == [8, 6]
        assert reply["replan"] == [7] * 5 and reply["policy_timing"] == ["infer_ms"]
        assert reply["gripper"] < 1e-6
        # the heads' agreement under a key of its own, which openpi's clients pass through untouched
        assert reply["consistency"] == [sorted(wire.Consistency.__dataclass_fields__), [8]]
    assert first["server_timing"] == ["infer_ms"]  # openpi: no previous loop yet
    assert all(r["server_timing"] == ["infer_ms", "prev_total_ms"] for r in rest)
    assert out["refused"]["droid"] == f"Error in inference server:\nbad_observation: {DROID_REFUSAL}"
    assert out["refused"]["seven values"].startswith(
        "Error in inference server:\nbad_observation: 'observation/state' must have LIBERO's 8 values"
    )
    assert out["after_refusals"] == [8, 7]  # the same connection kept serving
    assert out["broker"] == [[7]] * 9


def test_upgrade_without_token_is_refused_and_bearer_is_accepted(server) -> None:
    for headers in (None, {"Authorization": "Api-Key nope"}):
        with pytest.raises(InvalidStatus) as info:
            websockets.sync.client.connect(server.ws_url, additional_headers=headers, open_timeout=30).close()
        assert info.value.response.status_code == 401
    with connect(server, scheme="Bearer") as ws:
        assert wire.unpackb(ws.recv(timeout=30))["type"] == "hello"


def test_str_keyed_arrays_and_extra_keys_are_accepted(server) -> None:
    with connect(server) as ws:
        metadata = wire.unpackb(ws.recv(timeout=30))
        obs = openpi_obs(endpoint="infer", episode_id="abc")
        state = obs["observation/state"].astype("<f4")
        # an array map with str keys (some clients) instead of openpi's binary keys
        obs["observation/state"] = {"__ndarray__": True, "data": state.tobytes(), "dtype": "<f4", "shape": [8]}
        ws.send(wire.packb(obs))
        reply = wire.unpackb(ws.recv(timeout=60))
    assert metadata["cameras"] == ["third_person", "wrist"] and metadata["openpi"] == LIBERO_KEYS
    assert json.loads(server.get("/metadata")[1])["openpi"] == LIBERO_KEYS
    assert reply["actions"].shape == (8, 7) and reply["actions"].dtype == np.float32
    assert reply["targets"].shape == (8, 7) and reply["server_timing"]["infer_ms"] > 0
    # the libero preset: the actions' gripper in LIBERO's convention, the targets' in ours
    np.testing.assert_allclose(reply["actions"][:, 6], 2 * reply["targets"][:, 6] - 1, atol=1e-6)


def test_malformed_observations_get_text_errors_and_the_connection_goes_on(server) -> None:
    with connect(server) as ws:
        ws.recv(timeout=30)
        cases = [
            (b"\xc1", "bad_message: frame is not valid msgpack"),
            (wire.packb([1, 2]), "bad_message: an openpi observation must be a msgpack map, got list"),
            (wire.packb(openpi_obs(("observation/image",))), "missing 'observation/wrist_image' (camera 'wrist')"),
            (
                wire.packb({k: v for k, v in openpi_obs().items() if k != "prompt"}),
                "no_instruction: openpi observation",
            ),
        ]
        for frame, needle in cases:
            ws.send(frame)
            text = ws.recv(timeout=30)
            assert isinstance(text, str) and needle in text
        ws.send(wire.packb(openpi_obs()))
        assert wire.unpackb(ws.recv(timeout=60))["actions"].shape == (8, 7)


# --- observation keys: presets and files ------------------------------------------------------------------


def standin_reply(running, obs: dict) -> dict | str:
    """One openpi round trip with the in-process server; its stand-in policy returns the state as ``targets``."""
    with websockets.sync.client.connect(f"ws://127.0.0.1:{running.port}/", compression=None, open_timeout=30) as ws:
        ws.recv(timeout=30)
        ws.send(wire.packb(obs))
        reply = ws.recv(timeout=30)
    return reply if isinstance(reply, str) else wire.unpackb(reply)


def test_libero_state_is_mapped_to_ours_with_its_gripper_convention(standin_server) -> None:
    image = np.zeros((8, 8, 3), np.uint8)
    with standin_server() as running:
        # finger joints (left opens to +0.04 m, right to -0.04 m) -> gripper 0 open .. 1 closed
        for fingers, gripper in (((0.04, -0.04), 0.0), ((0.01, -0.01), 0.75), ((0.0, 0.0), 1.0), ((0.05, -0.05), 0.0)):
            state = np.array([0.1, 0.2, 0.3, 3.1, -0.1, 0.2, *fingers])
            obs = {
                "observation/image": image,
                "observation/wrist_image": image,
                "observation/state": state,
                "prompt": "stack the bowls",
            }
            reply = standin_reply(running, obs)
            assert isinstance(reply, dict), reply
            np.testing.assert_allclose(reply["targets"][0], [0.1, 0.2, 0.3, 3.1, -0.1, 0.2, gripper], atol=1e-6)
            # the stand-in's gripper action is 0, the checkpoint's "open": LIBERO's -1
            assert reply["actions"][:, 6].tolist() == [-1.0] * 8 and reply["actions"][0, 0] == np.float32(0.1)


def test_an_openpi_keys_file_feeds_the_policy_and_is_listed_in_metadata(standin_server, tmp_path) -> None:
    path = tmp_path / "my-robot.yaml"
    path.write_text("images: [cam/main, cam/hand]\nstate: robot/state\nlayout: oasis\nprompt: task\n")
    keys = OpenpiKeys.from_spec(str(path))
    as_json = tmp_path / "my-robot.json"  # JSON is YAML: the same layout
    as_json.write_text(
        json.dumps({"images": ["cam/main", "cam/hand"], "state": "robot/state", "layout": "oasis", "prompt": "task"})
    )
    assert replace(OpenpiKeys.from_spec(str(as_json)), name=keys.name) == keys
    with standin_server(openpi=keys) as running:
        assert json.loads(running.get("/metadata")[1])["openpi"] == {
            "keys": "file my-robot.yaml",
            "images": {"cam/main": "front", "cam/hand": "wrist"},
            "state": "robot/state",
            "layout": "oasis",
            "prompt": "task",
        }
        state = np.array([0.4, 0, 0.3, 3.1, 0, 0, 1], np.float32)
        image = np.zeros((8, 8, 3), np.uint8)
        reply = standin_reply(running, {"cam/main": image, "cam/hand": image, "robot/state": state, "task": "open"})
        assert isinstance(reply, dict), reply
        np.testing.assert_array_equal(reply["targets"][0], state)
        assert reply["actions"][:, 6].tolist() == [0.0] * 8  # layout oasis: the checkpoint's gripper as is
        # the LIBERO keys mean nothing to this server
        reply = standin_reply(running, openpi_obs())
        assert reply == "bad_observation: openpi observation is missing 'cam/main' (camera 'front')"


def test_cli_serves_an_openpi_keys_file_with_the_real_model(served, tiny_checkpoint, tmp_path) -> None:
    path = tmp_path / "keys.yaml"
    path.write_text("images: [front, hand]\nstate: robot/state\nlayout: oasis\n")
    with served(tiny_checkpoint, "--openpi-keys", str(path)) as running:
        listed = json.loads(running.get("/metadata")[1])["openpi"]
        assert listed == {
            "keys": "file keys.yaml",
            "images": {"front": "third_person", "hand": "wrist"},
            "state": "robot/state",
            "layout": "oasis",
            "prompt": "prompt",
        }
        rng = np.random.default_rng(2)
        obs = {key: rng.integers(0, 255, (56, 56, 3), dtype=np.uint8) for key in ("front", "hand")}
        obs.update({"robot/state": np.array([0.4, 0, 0.3, 3.1, 0, 0, 1.0]), "prompt": "open the drawer"})
        with websockets.sync.client.connect(running.ws_url, compression=None, open_timeout=30) as ws:
            assert wire.unpackb(ws.recv(timeout=30))["openpi"] == listed
            ws.send(wire.packb(obs))
            reply = wire.unpackb(ws.recv(timeout=60))
    assert reply["actions"].shape == (8, 7)
    # layout oasis: the actions' gripper is the checkpoint's, as in the targets
    np.testing.assert_array_equal(reply["actions"][:, 6], reply["targets"][:, 6])


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("images: [a]\nstate: s\n", "missing 'layout' (expected a map with images (list), state, layout"),
        ("images: [a]\nstate: s\nlayout: oasis\nspeed: 2\n", "unknown key 'speed' (expected a map"),
        (
            "- a\n- b\n",
            "expected a map with images (list), state, layout (oasis|libero) and optionally prompt, got list",
        ),
        ("images: a\nstate: s\nlayout: oasis\n", "'images' must be a list of keys, got str"),
        ("images: [a]\nstate: s\nlayout: droid\n", "'layout' must be one of ['oasis', 'libero'], got 'droid'"),
        ("images: [a, s]\nstate: s\nlayout: oasis\n", "each key may feed one input only"),
        ("images: [a]\nstate: 3\nlayout: oasis\n", "must be non-empty strings"),
        ("images: [a]\nstate: observation/joint_position\nlayout: oasis\n", "holds DROID's joint positions"),
        ("[1, 2", "not a readable YAML/JSON file"),
    ],
)
def test_a_wrong_openpi_keys_file_is_refused_naming_the_file_and_the_problem(tmp_path, text: str, needle: str) -> None:
    path = tmp_path / "keys.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        OpenpiKeys.from_spec(str(path))
    assert str(info.value).startswith(f"{path}: ") and needle in str(info.value), info.value
    assert "\n" not in str(info.value)  # one line, even where YAML's own message spans several


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("droid", DROID_REFUSAL),
        ("nope", "'nope' is neither a preset (libero, droid) nor a file"),
        ("{keys}", "{keys}: missing 'layout' (expected a map with images (list), state, layout (oasis|libero)"),
    ],
)
def test_cli_refuses_droid_and_wrong_openpi_keys_with_the_reason(
    launch_serve, tmp_path, spec: str, needle: str
) -> None:
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps({"images": ["cam"], "state": "robot/state"}))
    spec, needle = spec.format(keys=keys), needle.format(keys=keys)
    served = launch_serve("--ckpt", __file__, "--openpi-keys", spec)
    assert served.proc.wait(60) == 2  # before any checkpoint is read
    served.wait_for_log(re.escape(f"oasis-serve: error: --openpi-keys: {needle}"), 10)
