"""Probe a policy at the first frame of mock episodes: does it read the instruction, does it look at the block?

At an episode's first frame only the instruction and the image say where to go, so that is where a policy that
never finishes a task shows why. On ``put_in_bowl`` scenes of unseen seeds, beside the scripted expert:

- *instruction*: the same frame, each block of the scene asked for in turn. How far the 8-step end points spread
  across the asked colours, and how often the motion heads for the asked block (of all blocks, the one whose
  direction from the start is closest to the motion's).
- *grounding*: the named block moved sideways by -d and +d (re-rendered, the episode started over). The gain is
  the change of the 8-step end point along the shift over 2d: 0 for a policy blind to where the block is.

The expert's end point is where the arm is after it drove the simulation for 8 ticks through the safety layer.

    python -m oasis_server.train.mock_recipe.probe --ckpt model.safetensors [--scenes 30] [--seed 0] [--shift 0.04]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from oasis_client.sim.episodes import ExpertStepper
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scoring import EXPERT
from oasis_server.policy import Observation, PolicyLike
from oasis_server.train.evaluate import load_policy_and_robot, mock_policy_parser

HORIZON = 8  # ticks: one action chunk

# Where an agent's arm is HORIZON ticks on from the robot's current (first) frame, base frame, metres.
EndPoint = Callable[[MockRobot], np.ndarray]


def policy_end_point(policy: PolicyLike) -> EndPoint:
    """The policy's 8th absolute target for the current frame (one inference, nothing executed)."""

    def end_point(robot: MockRobot) -> np.ndarray:
        obs = robot.get_observation(render=True)
        images = {name: obs.images[name] for name in policy.metadata.cameras}
        out = policy.infer([Observation(images, obs.state, robot.task.instruction)])[0]
        return np.asarray(out.targets[HORIZON - 1, :3], dtype=np.float64)

    return end_point


def expert_end_point(robot: MockRobot) -> np.ndarray:
    """Drive the scripted expert for 8 ticks, read the arm, and start the episode over."""
    expert = ExpertStepper(robot)
    for _ in range(HORIZON):
        expert.step()
    reached = robot.get_observation(render=False).pose[:3, 3].copy()
    robot.retask(robot.task)
    return reached


@dataclass
class ProbeResult:
    """One agent's figures over the probed scenes."""

    scenes: int
    asked: int  # instructions asked in all (every block of every scene)
    heads_for_asked: int  # of those, how many moved towards the asked block
    spread_m: float  # mean distance of a scene's 8-step end points from their mean across the asked colours
    gain: float  # mean grounding gain
    gain_scenes: int  # scenes where the block could be moved both ways


def _heads_for(robot: MockRobot, start: np.ndarray, end: np.ndarray) -> str:
    motion = end[:2] - start[:2]

    def cosine(xy: np.ndarray) -> float:
        towards = xy - start[:2]
        return float(motion @ towards / (np.linalg.norm(motion) * np.linalg.norm(towards) + 1e-9))

    return max(robot.scene.blocks, key=lambda b: cosine(b.position[:2])).color


def probe(robot: MockRobot, end_point: EndPoint, scenes: int, seed: int, shift_m: float = 0.04) -> ProbeResult:
    """Both probes on ``put_in_bowl`` scenes of seeds ``seed`` .. ``seed + scenes - 1``."""
    robot.connect()
    asked = heads = 0
    spreads: list[float] = []
    gains: list[float] = []
    for scene_seed in range(seed, seed + scenes):
        robot.reset(task="put_in_bowl", seed=scene_seed)
        named = robot.task
        start = robot.get_observation(render=False).pose[:3, 3].copy()
        ends = []
        for block in robot.scene.blocks:
            robot.retask(f"put the {block.color} block in the bowl")
            end = end_point(robot)
            ends.append(end)
            asked += 1
            heads += _heads_for(robot, start, end) == block.color
        ends_arr = np.array(ends)
        spreads.append(float(np.linalg.norm(ends_arr - ends_arr.mean(axis=0), axis=1).mean()))

        robot.retask(named)
        moved = []
        for sign in (-1.0, 1.0):
            try:
                robot.move_block(named.color, (0.0, sign * shift_m))
            except ValueError:
                break
            moved.append(end_point(robot)[1])
            robot.move_block(named.color, (0.0, -sign * shift_m))
        if len(moved) == 2:
            gains.append((moved[1] - moved[0]) / (2 * shift_m))
    return ProbeResult(
        scenes, asked, heads, float(np.mean(spreads)), float(np.mean(gains)) if gains else float("nan"), len(gains)
    )


def format_probe(results: dict[str, ProbeResult]) -> str:
    """The probes of each agent side by side."""
    names = list(results)
    width = max(16, *(len(n) + 2 for n in names))
    rows = [
        ("8-step end points spread across colours", [f"{r.spread_m * 100:.1f} cm" for r in results.values()]),
        ("heads for the asked block", [f"{r.heads_for_asked}/{r.asked}" for r in results.values()]),
        ("grounding gain (block moved sideways)", [f"{r.gain:.2f} ({r.gain_scenes} sc.)" for r in results.values()]),
    ]
    label = max(len(r[0]) for r in rows) + 2
    lines = ["".ljust(label) + "".join(n.rjust(width) for n in names)]
    lines += [name.ljust(label) + "".join(v.rjust(width) for v in values) for name, values in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = mock_policy_parser("First-frame probes of a policy on the mock suite, beside the expert.")
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the first scene")
    parser.add_argument("--shift", type=float, default=0.04, help="how far the named block is moved, m (default 0.04)")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error(f"--scenes must be at least 1, got {args.scenes}")
    if args.shift <= 0:
        parser.error(f"--shift must be positive (metres), got {args.shift}")
    policy, config = load_policy_and_robot(parser, args)
    results = {
        policy.metadata.name: probe(MockRobot(config), policy_end_point(policy), args.scenes, args.seed, args.shift),
        EXPERT: probe(MockRobot(config), expert_end_point, args.scenes, args.seed, args.shift),
    }
    print(format_probe(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
