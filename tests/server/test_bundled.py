"""The bundled checkpoint: what `oasis-serve` serves without --ckpt, and a policy that does the mock's tasks.

The closed-loop run is the README's own: the real server (no --ckpt) on loopback and `oasis-robot run --robot mock`
in real time, on scene seeds the recipe never recorded (it records from 1,000,000 on).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from oasis_server import BUNDLED_CHECKPOINT, checkpoint_to_load
from oasis_server.checkpoint.format import load_checkpoint

REPO = Path(__file__).resolve().parents[2]
ROBOT_CLI = Path(sys.executable).with_name("oasis-robot")
EPISODES = 12  # four of each task family
UNSEEN_SEED = 7_000
MAX_MB = 20.0


def test_the_bundled_checkpoint_is_the_trained_tiny_mock_model() -> None:
    assert BUNDLED_CHECKPOINT.stat().st_size <= MAX_MB * 2**20
    ckpt = load_checkpoint(BUNDLED_CHECKPOINT)
    assert ckpt.config.name == "oasis-tiny-mock" and ckpt.cameras["names"] == ["cam_high", "cam_wrist"]
    train = ckpt.train
    assert train["kind"] == "trained" and train["variant"] == "oasis"
    # The evaluation seeds below must be unseen: the demonstrations' scene seeds are recorded in the file.
    assert min(train["dataset_seeds"]) > UNSEEN_SEED + EPISODES


def test_the_config_the_bundled_checkpoint_stores_is_what_its_yaml_writes_byte_for_byte() -> None:
    # The metadata was written when the configs were dataclasses: the models must read and write the same text.
    from safetensors import safe_open

    from oasis_server.model.config import OasisConfig

    with safe_open(BUNDLED_CHECKPOINT, "pt") as f:
        stored = f.metadata()["oasis.config"]
    assert json.dumps(OasisConfig.from_yaml(REPO / "configs/model/oasis-tiny-mock.yaml").to_dict()) == stored
    assert json.dumps(OasisConfig.from_dict(json.loads(stored)).to_dict()) == stored


def test_without_ckpt_the_bundled_checkpoint_is_loaded_and_its_absence_named(tmp_path: Path) -> None:
    assert checkpoint_to_load(None) == str(BUNDLED_CHECKPOINT)
    gone = r"no --ckpt given, and this install has no bundled checkpoint \(gone\.safetensors\): pass --ckpt FILE"
    with pytest.raises(ValueError, match=gone):
        checkpoint_to_load(None, bundled=tmp_path / "gone.safetensors")
    with pytest.raises(ValueError, match="--ckpt missing.safetensors: no such file"):
        checkpoint_to_load("missing.safetensors")


def test_served_without_ckpt_it_does_the_mock_tasks(served: Callable[..., Any]) -> None:
    with served(None, "--threads", "1") as server:
        name = re.search(r"ready at ws://\S+ .*model (\S+)", server.log())
        assert name is not None and name.group(1) == "oasis-tiny-mock", server.log()
        flags = ["--episodes", str(EPISODES), "--seed", str(UNSEEN_SEED), "--quiet"]
        result = subprocess.run(
            [str(ROBOT_CLI), "run", "--robot", "mock", "--server", server.ws_url, *flags],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"},
        )
    assert result.returncode == 0, result.stderr
    print("\n" + result.stdout)
    overall = re.search(r"^overall +(\d+)/(\d+) \d+% +(\d+)/\d+ \d+% +(\d+)/\d+ \d+%$", result.stdout, re.M)
    assert overall is not None, result.stdout
    wins, total, expert, zero = (int(g) for g in overall.groups())
    assert total == EPISODES and expert == EPISODES and zero == 0
    assert wins >= 0.7 * EPISODES, f"the bundled policy solved {wins}/{EPISODES}:\n{result.stdout}"
