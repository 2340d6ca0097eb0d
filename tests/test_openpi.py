"""The openpi-compatible endpoint at /: stock openpi-client (its own venv, numpy<2) and raw frames."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
import websockets.sync.client
from oasis_client import wire
from websockets.exceptions import InvalidStatus

TOKEN = "openpi-test-token"

# Runs under the openpi venv's interpreter: only stock openpi-client, numpy and the standard library.
STOCK_CLIENT = r"""
import json, sys
import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy

host, port, token = sys.argv[1], int(sys.argv[2]), sys.argv[3]
policy = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=token)
rng = np.random.default_rng(0)

def observation(state_len=7):
    image = lambda: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    return {"observation/image": image(), "observation/wrist_image": image(),
            "observation/state": np.linspace(0, 1, state_len), "prompt": "Pick up the black bowl"}

out = {"metadata": policy.get_server_metadata(), "replies": []}
for _ in range(3):
    reply = policy.infer(observation())
    actions = reply["actions"]
    out["replies"].append({
        "actions": [list(actions.shape), str(actions.dtype), bool(np.isfinite(actions).all())],
        "trajectory": list(reply["trajectory"].shape),
        "server_timing": sorted(reply["server_timing"]), "policy_timing": sorted(reply["policy_timing"]),
    })
try:
    policy.infer(observation(state_len=8))
    out["bad"] = "no error raised"
except RuntimeError as e:
    out["bad"] = str(e)
out["after_bad"] = list(policy.infer(observation())["actions"].shape)
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=8)
out["broker"] = [list(broker.infer(observation())["actions"].shape) for _ in range(9)]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint):
    with served(tiny_checkpoint, env={"OASIS_TOKEN": TOKEN}) as running:
        yield running


def openpi_obs(cameras_keys: tuple[str, str] = ("observation/image", "observation/wrist_image"), **extra) -> dict:
    rng = np.random.default_rng(1)
    d = {key: rng.integers(0, 255, (56, 56, 3), dtype=np.uint8) for key in cameras_keys}
    d.update({"observation/state": np.zeros(7, np.float64), "prompt": "close the drawer"}, **extra)
    return d


def connect(server, scheme: str = "Api-Key", token: str = TOKEN) -> websockets.sync.client.ClientConnection:
    return websockets.sync.client.connect(
        server.ws_url, additional_headers={"Authorization": f"{scheme} {token}"}, compression=None, open_timeout=30
    )


def test_stock_openpi_client_works_unchanged(server, tmp_path) -> None:
    python = os.environ.get("OASIS_OPENPI_PYTHON")
    if not python:
        pytest.skip("OASIS_OPENPI_PYTHON is unset: `make test` creates .venv-openpi with openpi-client==0.1.2")
    script = tmp_path / "stock_client.py"
    script.write_text(STOCK_CLIENT)
    done = subprocess.run(
        [python, str(script), server.host, str(server.port), TOKEN], capture_output=True, text=True, timeout=180
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["metadata"]["protocol"] == 1 and out["metadata"]["cameras"] == ["third_person", "wrist"]
    first, *rest = out["replies"]
    for reply in out["replies"]:
        assert reply["actions"] == [[8, 7], "float32", True] and reply["trajectory"] == [8, 6]
        assert reply["policy_timing"] == ["infer_ms"]
    assert first["server_timing"] == ["infer_ms"]  # openpi: no previous loop yet
    assert all(r["server_timing"] == ["infer_ms", "prev_total_ms"] for r in rest)
    assert out["bad"].startswith("Error in inference server:\nbad_observation: state must have 7 values")
    assert out["after_bad"] == [8, 7]  # the same connection kept serving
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
        obs["observation/state"] = {"__ndarray__": True, "data": state.tobytes(), "dtype": "<f4", "shape": [7]}
        ws.send(wire.packb(obs))
        reply = wire.unpackb(ws.recv(timeout=60))
    assert metadata["cameras"] == ["third_person", "wrist"]
    assert reply["actions"].shape == (8, 7) and reply["actions"].dtype == np.float32
    assert reply["targets"].shape == (8, 7) and reply["server_timing"]["infer_ms"] > 0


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
