"""Grounding: can a from-scratch OASIS learn which of a scene's blocks a colour names?

A diagnostic, not a policy: from the first frame of mock scenes (3-4 blocks), the model (its own classes, its
trajectory head) is trained to put every step of its trajectory at the named block's camera-frame position, the
prompts being the pointing stage's (put, push and stack in turn; the block is the one acted on). Printed every
--every steps on held-out scenes: how often the prediction is nearest the named block (chance is about 0.29) and
its error beside the scene's mean block.

Variants: the model config as it is, and with ``instruction_film`` on; each also with a first phase (--locate
steps) whose target is the mean of the scene's blocks, where the image alone decides the answer, and with the
pointing stage's dense term (+patch: a linear score on the trajectory camera's patch tokens picks the named
block's patch; oasis_server/train/mock_recipe/pointing.py).

    python benchmarks/grounding.py [--config configs/model/oasis-tiny-mock.yaml] [--steps 1500] [--locate 500]
                                   [--variants plain,film,plain+locate,film+locate,film+patch]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from oasis_client.robots.base import RobotConfig
from oasis_client.sim.robot import MockRobot
from oasis_server.checkpoint.random_init import build_random_model
from oasis_server.model.config import OasisConfig
from oasis_server.tokenizer import build_word_tokenizer
from oasis_server.train.mock_recipe import pointing
from oasis_server.train.mock_recipe.pointing import PointingSamples, model_inputs

REPO = Path(__file__).resolve().parents[1]


def zero_state(state: np.ndarray) -> np.ndarray:
    return np.zeros_like(state)  # the arm's state is not given: the frame alone decides


def run_variant(
    config: OasisConfig,
    train: PointingSamples,
    test: PointingSamples,
    steps: int,
    locate: int,
    every: int,
    lr: float,
    patch: bool,
) -> None:
    torch.manual_seed(0)
    model = build_random_model(config, 0).train()
    runs = len(model.patch_token_starts(0, config.trajectory_frame))
    scorer = pointing.PatchScorer(config.heads.hidden_dim, runs) if patch else None
    params = [*model.parameters(), *(scorer.parameters() if scorer is not None else ())]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    mean, std = train.named.mean(dim=0), train.named.std(dim=0)
    middle = torch.tensor(np.array([blocks.mean(axis=0) for blocks in train.blocks]), dtype=torch.float32)
    order = torch.Generator().manual_seed(0)
    started = time.perf_counter()
    for step in range(1, steps + 1):
        rows = torch.randint(0, len(train), (32,), generator=order).tolist()
        target = (middle if step <= locate else train.named)[rows]
        inputs = model_inputs(config, train, rows, 0)
        out = model(*inputs)
        loss = ((out.trajectory[..., :3] - ((target - mean) / std)[:, None]) ** 2).mean()
        if scorer is not None:
            starts = model.patch_token_starts(inputs[2].shape[1], config.trajectory_frame)
            dense = scorer.loss(out.h3d, starts, config.tokens_per_image, train.named_patch[rows])
            loss = loss + pointing.PATCH_WEIGHT * dense
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        if step % every == 0 or step == steps:
            hits, errors, spread = evaluate(model, config, test, mean, std)
            model.train()
            print(
                f"  step {step:5d}  nearest-is-named {hits:.2f}  error {100 * errors:.1f} cm (scene mean "
                f"{100 * spread:.1f} cm)  {time.perf_counter() - started:.0f} s",
                flush=True,
            )


@torch.no_grad()
def evaluate(
    model: torch.nn.Module, config: OasisConfig, test: PointingSamples, mean: torch.Tensor, std: torch.Tensor
) -> tuple[float, float, float]:
    model.eval()
    rows = list(range(len(test)))
    batches = [
        model(*model_inputs(config, test, rows[k : k + 64], 0)).trajectory[:, 0, :3] for k in range(0, len(rows), 64)
    ]
    predicted = torch.cat(batches) * std + mean
    hits, error = pointing.nearest_is_named(predicted, test)
    middles = np.array([blocks.mean(axis=0) for blocks in test.blocks])
    spread = np.linalg.norm(middles - test.named.numpy(), axis=1).mean()
    return hits, error, float(spread)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(REPO / "configs/model/oasis-tiny-mock.yaml"), help="model config")
    parser.add_argument("--robot", default=str(REPO / "configs/robot/mock.yaml"), help="mock robot config")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--locate", type=int, default=500, help="steps of the first phase in the +locate variants")
    parser.add_argument("--variants", default="plain,film,plain+locate,film+locate")
    parser.add_argument("--scenes", type=int, default=1500, help="training scenes (held out: 200)")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--every", type=int, default=250, help="evaluate every N steps")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    base = OasisConfig.from_yaml(args.config)
    robot = MockRobot(RobotConfig.from_yaml(args.robot))
    tokenizer = build_word_tokenizer(pointing.prompts(), base.prompt)
    seeds = range(pointing.SEED, pointing.SEED + args.scenes)
    train = pointing.render_samples(robot, base, tokenizer, zero_state, seeds, carry_frames=False)
    held_out = range(pointing.HELD_OUT_SEED, pointing.HELD_OUT_SEED + pointing.HELD_OUT)
    test = pointing.render_samples(robot, base, tokenizer, zero_state, held_out, carry_frames=False)
    print(f"{len(train)} training samples, {len(test)} held out; {args.steps} steps", flush=True)
    for variant in args.variants.split(","):
        parts = set(variant.split("+"))
        if not parts <= {"plain", "film", "locate", "patch"} or len(parts & {"plain", "film"}) != 1:
            parser.error(f"--variants: {variant!r} is not plain or film, optionally +locate and +patch")
        config = base.replace(instruction_film="film" in parts)
        print(f"{variant} (instruction_film {config.instruction_film}):", flush=True)
        locate = args.locate if "locate" in parts else 0
        run_variant(config, train, test, args.steps, locate, args.every, args.lr, "patch" in parts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
