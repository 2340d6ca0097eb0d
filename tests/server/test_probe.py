"""First-frame probes (oasis_server.train.mock_recipe.probe) on the real mock robot, the expert and a real Policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oasis_client.robots.base import RobotConfig
from oasis_client.sim.robot import MockRobot
from oasis_server.checkpoint.random_init import init_checkpoint
from oasis_server.policy import Policy
from oasis_server.train.mock_recipe.probe import EXPERT, expert_end_point, format_probe, main, policy_end_point, probe

REPO = Path(__file__).resolve().parents[2]


def _robot() -> MockRobot:
    return MockRobot(RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml"), seed=0)


def test_the_expert_follows_the_instruction_and_the_block() -> None:
    result = probe(_robot(), expert_end_point, scenes=4, seed=0)
    assert result.asked >= 4 * 3 and result.heads_for_asked == result.asked
    assert result.spread_m > 0.03  # the expert's first 8 ticks already head apart, one way per colour
    assert result.gain_scenes >= 1 and result.gain > 0.2


def test_an_agent_that_holds_still_scores_nothing() -> None:
    def hold(robot: MockRobot) -> np.ndarray:
        return robot.get_observation(render=False).pose[:3, 3].copy()

    result = probe(_robot(), hold, scenes=3, seed=0)
    assert result.gain_scenes >= 1
    assert result.spread_m == pytest.approx(0.0, abs=1e-9) and result.gain == pytest.approx(0.0, abs=1e-9)


def test_a_policy_is_probed_through_inference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = init_checkpoint(REPO / "configs/model/oasis-tiny-mock.yaml", tmp_path / "random.safetensors", seed=0)
    policy = Policy.from_checkpoint(ckpt, device="cpu", dtype="float32")
    result = probe(_robot(), policy_end_point(policy), scenes=2, seed=5)
    assert result.scenes == 2 and 0 <= result.heads_for_asked <= result.asked
    assert np.isfinite(result.spread_m)
    table = format_probe({"random": result, EXPERT: probe(_robot(), expert_end_point, scenes=2, seed=5)})
    assert "heads for the asked block" in table and EXPERT in table
    assert main(["--ckpt", str(ckpt), "--scenes", "1", "--seed", "5"]) == 0
    assert "grounding gain" in capsys.readouterr().out


def test_the_mock_tools_name_a_bad_checkpoint_robot_or_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from oasis_server.train import evaluate

    not_a_checkpoint = tmp_path / "notes.safetensors"
    not_a_checkpoint.write_text("not weights")
    ckpt = init_checkpoint(REPO / "configs/model/oasis-tiny-mock.yaml", tmp_path / "random.safetensors", seed=0)
    broken = tmp_path / "broken.yaml"
    broken.write_text("robot: mock\ncameras: [\n")
    cases = [
        (main, ["--ckpt", str(tmp_path / "missing.safetensors")], "missing.safetensors: no such file"),
        (main, ["--ckpt", str(not_a_checkpoint)], "notes.safetensors is not a safetensors file"),
        (main, ["--ckpt", str(not_a_checkpoint), "--scenes", "0"], "--scenes must be at least 1"),
        (
            evaluate.main,
            ["--ckpt", str(ckpt), "--robot", str(tmp_path / "no.yaml")],
            "--robot " + str(tmp_path / "no.yaml"),
        ),
        (main, ["--ckpt", str(ckpt), "--robot", str(broken)], f"{broken}: not valid YAML: "),
        (evaluate.main, ["--episodes", "0"], "--episodes must be at least 1, got 0"),
    ]
    for tool, argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            tool(argv)
        assert stop.value.code == 2
        assert message in capsys.readouterr().err


def test_the_mock_tools_name_a_wrong_typed_value_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from oasis_server.train import evaluate

    ckpt = init_checkpoint(REPO / "configs/model/oasis-tiny-mock.yaml", tmp_path / "random.safetensors", seed=0)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text((REPO / "configs/robot/mock.yaml").read_text().replace("control_hz: 10.0", "control_hz: fast", 1))
    for tool in (evaluate.main, main):
        with pytest.raises(SystemExit) as stop:
            tool(["--ckpt", str(ckpt), "--robot", str(wrong)])
        assert stop.value.code == 2
        err = capsys.readouterr().err  # one line, no usage block: "PROG: error: FILE: key: expected ..., got ..."
        assert err.count("\n") == 1 and err.endswith(f": error: {wrong}: control_hz: expected a number, got 'fast'\n")
