"""Ablation: OASIS vs *w/o Traj.* (no trajectory supervision, the decoder reads h3D) on the mock suite.

Both variants train on the same demonstrations with the same recipe, budget and seed; then each runs closed-loop
on the same unseen episodes, beside the scripted expert and the zero-action policy measured in the same run.
Prints success per task family side by side (and the training loss / time of each variant).

    python benchmarks/ablation.py [--recipe configs/train/oasis-tiny-mock.yaml] [--steps N] [--episodes 30]
                                  [--mode stream|sync|ensemble] [--oasis CKPT]

The recipe's ``record:`` block records the demonstrations first if its dataset does not exist yet. Training
state goes to --work (default: a temporary directory). A recipe's pointing stage supervises the trajectory, which
*w/o Traj.* does not have: that variant trains on the demonstrations for as many more steps instead, so both take
the same number of optimizer steps. ``--oasis CKPT`` takes OASIS as that checkpoint, trained by the same recipe (the
one ``oasis-train --recipe`` wrote), instead of training it again: half the time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

from oasis_client.executor import MODES
from oasis_client.robots.base import RobotConfig
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scoring import format_table
from oasis_server.checkpoint.format import load_checkpoint
from oasis_server.policy import Policy
from oasis_server.train.evaluate import evaluate_with_baselines
from oasis_server.train.mock_recipe.stage import stages
from oasis_server.train.recipe import load_recipe, prepare_datasets
from oasis_server.train.trainer import train

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {"OASIS": "oasis", "w/o Traj.": "no_traj"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default=str(REPO / "configs/train/oasis-tiny-mock.yaml"))
    parser.add_argument("--steps", type=int, help="training steps per variant (default: the recipe's)")
    parser.add_argument("--episodes", type=int, default=30, help="closed-loop episodes per policy")
    parser.add_argument("--seed", type=int, default=900_000, help="first evaluation scene seed (unseen in training)")
    parser.add_argument("--robot", default=str(REPO / "configs/robot/mock.yaml"), help="robot config to evaluate on")
    parser.add_argument(
        "--mode",
        choices=MODES,
        default="stream",
        help="chunk execution: stream (a chunk every tick, like oasis-robot run), sync or ensemble (default stream)",
    )
    parser.add_argument("--work", help="directory for the training state (default: a temporary one)")
    parser.add_argument(
        "--oasis", metavar="CKPT", help="OASIS as this checkpoint of the same recipe, not trained again"
    )
    args = parser.parse_args(argv)

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="oasis-ablation-"))
    overrides = {"out": str(work / "unused.safetensors")}
    if args.steps:
        overrides["steps"] = args.steps
    base, record, pretrain_record = load_recipe(args.recipe, overrides)
    prepare_datasets(base, record, pretrain_record)
    torch.set_num_threads(base.threads or torch.get_num_threads())

    policies, notes = {}, []
    if args.oasis:
        policies["OASIS"] = Policy.from_checkpoint(args.oasis, device="cpu", dtype="float32")
        train_meta = load_checkpoint(args.oasis).train
        if train_meta.get("dataset") != Path(base.dataset).name or train_meta.get("steps") != base.steps:
            parser.error(
                f"--oasis {args.oasis} was not trained by this recipe (dataset {train_meta.get('dataset')}, "
                f"{train_meta.get('steps')} steps)"
            )
        notes.append(f"OASIS: {args.oasis}, final loss {train_meta.get('final_loss', float('nan')):.4f}")
    for label, variant in VARIANTS.items():
        if label in policies:
            continue
        changes: dict[str, object] = {"variant": variant, "out": str(work / f"{variant}.safetensors")}
        if variant == "no_traj" and base.pointing_steps:  # in one replace: TrainConfig refuses no_traj with pointing
            changes.update(
                steps=base.steps + base.pointing_steps, pointing_steps=0, pointing_robot=None, pointing_until=0.0
            )
        cfg = base.replace(**changes)
        print(f"training {label} ({cfg.pointing_steps} pointing steps, then {cfg.steps})", file=sys.stderr)
        result = train(cfg, stages=stages(cfg))
        policies[label] = result.policy()
        notes.append(f"{label}: final loss {result.final_loss:.4f}, {result.wall_s:.0f} s")

    robot = MockRobot(RobotConfig.from_yaml(args.robot), seed=args.seed)
    results = evaluate_with_baselines(robot, policies, args.episodes, args.seed, mode=args.mode)
    print(
        f"closed-loop success, {args.episodes} unseen episodes from seed {args.seed} ({args.mode} execution), "
        f"both variants trained {base.pointing_steps + base.steps} steps ({base.pointing_steps} of them "
        f"OASIS's pointing stage) on {base.dataset}"
    )
    print(format_table(results))
    print("\n".join(notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
