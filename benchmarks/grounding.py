"""Grounding: can a from-scratch OASIS learn which of a scene's blocks a colour names?

A diagnostic, not a policy: from the first frame of mock scenes (3-4 blocks), the model (its own classes, its
trajectory head) is trained to put every step of its trajectory at the named block's camera-frame position, the
prompt being "put the {colour} block in the bowl". Printed every --every steps on held-out scenes: how often the
prediction is nearest the named block (chance is about 0.29) and its error beside the scene's mean block.

Variants: the model config as it is, and with ``instruction_film`` on; each also with a first phase (--locate
steps) whose target is the mean of the scene's blocks, where the image alone decides the answer.

    python benchmarks/grounding.py [--config configs/model/oasis-tiny-mock.yaml] [--steps 1500] [--locate 500]
                                   [--variants plain,film,plain+locate,film+locate]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
from oasis_client.robots.base import RobotConfig
from oasis_client.robots.mock import MockRobot
from oasis_client.robots.mock_scene import BLOCK_COLORS

from oasis_server.checkpoint import build_random_model
from oasis_server.model.config import OasisConfig
from oasis_server.policy import resize_image
from oasis_server.tokenizer import build_word_tokenizer, pad_prompts, prompt_ids

REPO = Path(__file__).resolve().parents[1]
TRAIN_SEEDS, TEST_SEEDS = 5_000_000, 6_000_000  # never recorded by the recipe (1,000,000 and 2,000,000 on)


@dataclasses.dataclass
class Samples:
    views: torch.Tensor  # (N, V, 3, S, S) uint8
    prompts: list[list[int]]
    named: torch.Tensor  # (N, 3) the named block, camera frame
    middle: torch.Tensor  # (N, 3) the mean of the scene's blocks
    blocks: list[np.ndarray]  # (n_i, 3) every block of the sample's scene


def render(robot: MockRobot, config: OasisConfig, tokenizer, seeds: range) -> Samples:  # type: ignore[no-untyped-def]
    """One sample per block of each scene: its first frame, asked for that block."""
    cams = [c.name for c in robot.config.cameras]
    views, prompts, named, middle, blocks = [], [], [], [], []
    for seed in seeds:
        robot.reset(task="put_in_bowl", seed=seed)
        frame = torch.stack([resize_image(robot.render(c), config.image_size) for c in cams])
        camera_from_base = np.linalg.inv(robot.camera_pose(config.trajectory_frame))
        points = {b.color: (camera_from_base @ np.r_[b.position, 1.0])[:3] for b in robot.scene.blocks}
        everything = np.stack(list(points.values()))
        for color, point in points.items():
            views.append(frame)
            prompts.append(prompt_ids(tokenizer, f"put the {color} block in the bowl", config.prompt))
            named.append(point)
            middle.append(everything.mean(axis=0))
            blocks.append(everything)
    as_tensor = lambda a: torch.tensor(np.array(a), dtype=torch.float32)  # noqa: E731
    return Samples(torch.stack(views), prompts, as_tensor(named), as_tensor(middle), blocks)


def model_inputs(config: OasisConfig, samples: Samples, rows: list[int]) -> tuple:  # type: ignore[type-arg]
    def stats(values: list[float]) -> torch.Tensor:
        return torch.tensor(values).view(1, 1, 3, 1, 1)

    pixels = samples.views[rows].float() / 255.0
    dino = (pixels - stats(config.featurizer.mean)) / stats(config.featurizer.std)
    siglip = (pixels - stats(config.fused_featurizer.mean)) / stats(config.fused_featurizer.std)
    depth_views = [config.cameras.index(v) for v in config.depth_views]
    depth = (pixels[:, depth_views] - stats(config.depth.mean)) / stats(config.depth.std)
    ids, mask = pad_prompts([samples.prompts[i] for i in rows], 0)
    return torch.cat([dino, siglip], dim=2), depth, ids, mask, torch.zeros(len(rows), 7)


def run_variant(config: OasisConfig, train: Samples, test: Samples, steps: int, locate: int, every: int,
                lr: float) -> None:  # fmt: skip
    torch.manual_seed(0)
    model = build_random_model(config, 0).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    mean, std = train.named.mean(dim=0), train.named.std(dim=0)
    order = torch.Generator().manual_seed(0)
    started = time.perf_counter()
    for step in range(1, steps + 1):
        rows = torch.randint(0, len(train.prompts), (32,), generator=order).tolist()
        target = (train.middle if step <= locate else train.named)[rows]
        predicted = model(*model_inputs(config, train, rows)).trajectory[..., :3]
        loss = ((predicted - ((target - mean) / std)[:, None]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if step % every == 0 or step == steps:
            hits, errors, spread = evaluate(model, config, test, mean, std)
            model.train()
            print(f"  step {step:5d}  nearest-is-named {hits:.2f}  error {100 * errors:.1f} cm (scene mean "
                  f"{100 * spread:.1f} cm)  {time.perf_counter() - started:.0f} s", flush=True)  # fmt: skip


@torch.no_grad()
def evaluate(model: torch.nn.Module, config: OasisConfig, test: Samples, mean: torch.Tensor,
             std: torch.Tensor) -> tuple[float, float, float]:  # fmt: skip
    model.eval()
    rows = list(range(len(test.prompts)))
    predicted = torch.cat([model(*model_inputs(config, test, rows[k : k + 64])).trajectory[:, 0, :3]
                           for k in range(0, len(rows), 64)]) * std + mean  # fmt: skip
    hits = []
    for p, named, blocks in zip(predicted.numpy(), test.named.numpy(), test.blocks):
        nearest = np.argmin(np.linalg.norm(blocks - p, axis=1))
        hits.append(np.allclose(blocks[nearest], named))
    errors = torch.linalg.norm(predicted - test.named, dim=1).mean()
    spread = torch.linalg.norm(test.middle - test.named, dim=1).mean()
    return float(np.mean(hits)), float(errors), float(spread)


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
    tokenizer = build_word_tokenizer([f"put the {c} block in the bowl" for c in BLOCK_COLORS], base.prompt)
    train = render(robot, base, tokenizer, range(TRAIN_SEEDS, TRAIN_SEEDS + args.scenes))
    test = render(robot, base, tokenizer, range(TEST_SEEDS, TEST_SEEDS + 200))
    print(f"{len(train.prompts)} training samples, {len(test.prompts)} held out; {args.steps} steps", flush=True)
    for variant in args.variants.split(","):
        parts = set(variant.split("+"))
        if not parts <= {"plain", "film", "locate"} or not parts & {"plain", "film"}:
            parser.error(f"--variants: {variant!r} is not plain or film, optionally +locate")
        config = dataclasses.replace(base, instruction_film="film" in parts)
        print(f"{variant} (instruction_film {config.instruction_film}):", flush=True)
        run_variant(config, train, test, args.steps, args.locate if "locate" in parts else 0, args.every, args.lr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
