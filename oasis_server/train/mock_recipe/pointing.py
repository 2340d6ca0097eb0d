"""Pointing: a first stage that teaches a model trained from scratch which block a colour names.

The paper's OASIS starts from a VLM pretrained on images and text, which already grounds "the red block" in the
pixels. A tiny OASIS trained from scratch does not, and on the mock suite the policy's own loss does not teach it
in the recipe's budget (only the approach frames need the colour; see docs/training-log.md). This stage
stands in for that pretraining: on the first frames of rendered mock scenes (3-4 blocks), the model is trained to
put every step of its trajectory at the camera-frame position of the block the prompt names. Only the
trajectory's position is supervised; the action head is left alone. A dense term helps it along: a linear score
on each of the trajectory camera's patch tokens in h3D, trained to pick the patch that holds the named block (the
grounding a pretrained VLM brings, spelled out). Without it the trajectory sat at the targets' mean for 1,500 to
more than 4,000 steps before the look-up appeared; with it, after 500-750 (docs/training-log.md).

The prompts are the suite's instructions (their words added to the word tokenizer of a model trained from scratch),
one per block, the families in turn: the block is the one the instruction acts on ("stack the {colour} block on the
{other} block" asks for the first colour, so the order of the words matters, not only which colours appear).
Each scene also gives one carry frame: the scripted expert has just lifted a block to stack, and the stage points at
the block to stack it on (the second colour); and a second dense score picks that block's patch for every stack
prompt, so h3D holds where both blocks of a stack are. From carry frames of held-out scenes, a trained policy's
8-step trajectory ended nearest the block to stack on 0.74 of the time with carry frames, 0.42 without
(docs/training-log.md). The stage's loop is :mod:`.stage`; this module is what it and benchmarks/grounding.py share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from oasis_server.model.config import OasisConfig
from oasis_server.pixels import TowerInputs, resize_image
from oasis_server.tokenizer import pad_prompts, prompt_ids

SEED, HELD_OUT_SEED, HELD_OUT = 5_000_000, 6_000_000, 200  # scene seeds no recipe records (1,000,000 and 2,000,000 on)
LR = 1e-3  # constant, AdamW, gradients clipped at 1 (what benchmarks/grounding.py measured)
PATCH_WEIGHT = 1.0  # the dense term's weight beside the trajectory's
POSITION_SLACK = 0.002  # a carry frame is taken this close below the expert's carry height


def prompts() -> list[str]:
    """Every prompt the stage asks (the word tokenizer of a model trained from scratch must know their words)."""
    from oasis_client.sim.scene import BLOCK_COLORS, DIRECTIONS, MockTask

    asked = []
    for color in BLOCK_COLORS:
        asked.append(MockTask("put_in_bowl", color).instruction)
        asked += [MockTask("push", color, direction=side).instruction for side in DIRECTIONS]
        asked += [MockTask("stack", color, target_color=other).instruction for other in BLOCK_COLORS if other != color]
    return asked


def prompt_for(colors: list[str], k: int, turn: int, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """A task (MockTask) that acts on block ``k`` of a scene with blocks ``colors``: put, push and stack by ``turn``."""
    from oasis_client.sim.scene import DIRECTIONS, MockTask

    family = ("put_in_bowl", "push", "stack")[turn % 3] if len(colors) > 1 else "put_in_bowl"
    if family == "push":
        return MockTask("push", colors[k], direction=str(rng.choice(list(DIRECTIONS))))
    if family == "stack":
        others = [c for c in colors if c != colors[k]]
        return MockTask("stack", colors[k], target_color=str(rng.choice(others)))
    return MockTask("put_in_bowl", colors[k])


@dataclass
class PointingSamples:
    """One sample per block of each scene: the scene's first frame, asked for that block."""

    views: torch.Tensor  # (N, V, 3, S, S) uint8, the model's cameras at its image size
    states: torch.Tensor  # (N, 7) the arm's normalised state
    prompts: list[list[int]]
    named: torch.Tensor  # (N, 3) the named block's centre, trajectory camera frame, metres
    named_patch: torch.Tensor  # (N,) int64 the trajectory camera's patch (row-major) that centre projects into
    target_patch: torch.Tensor  # (N,) int64 the patch of the block to stack on (stack prompts; -1 for the others)
    blocks: list[np.ndarray]  # (n_i, 3) every block of the sample's scene, same frame
    carrying: torch.Tensor  # (N,) bool: a carry frame (the named block is the one to stack on)

    def __len__(self) -> int:
        return len(self.prompts)

    def subset(self, rows: list[int]) -> PointingSamples:
        return PointingSamples(
            self.views[rows],
            self.states[rows],
            [self.prompts[i] for i in rows],
            self.named[rows],
            self.named_patch[rows],
            self.target_patch[rows],
            [self.blocks[i] for i in rows],
            self.carrying[rows],
        )


def render_samples(  # type: ignore[no-untyped-def]
    robot,
    config: OasisConfig,
    tokenizer,
    normalize_state,
    seeds: range,
    progress=None,
    carry_frames: bool = True,
) -> PointingSamples:
    """First frames of the mock ``robot``'s scenes of ``seeds`` (and, with ``carry_frames``, one carry frame each);
    ``normalize_state`` maps (7,) state as training does."""
    from oasis_client.sim.scene import MockTask

    views, states, prompts, named, targets, blocks, carrying = [], [], [], [], [], [], []
    camera = next((c for c in robot.config.cameras if c.name == config.trajectory_frame), None)
    if camera is None:
        raise ValueError(
            f"pointing: the model's trajectory camera {config.trajectory_frame!r} is not one of the mock "
            f"robot's cameras {[c.name for c in robot.config.cameras]}"
        )
    intrinsics = np.diag([config.image_size / camera.width, config.image_size / camera.height, 1.0]) @ np.asarray(
        camera.intrinsics, dtype=np.float64
    )  # at the model's input size (resize_image stretches, no crop)
    family = robot.settings.families[0]  # the first frame is the scene's, whatever the task
    for seed in seeds:
        robot.reset(task=family, seed=seed)
        obs = robot.get_observation()
        frame = torch.stack([resize_image(obs.images[c], config.image_size) for c in config.cameras])
        state = torch.from_numpy(normalize_state(obs.state[None, :7].astype(np.float32))[0])
        camera_from_base = np.linalg.inv(robot.camera_pose(config.trajectory_frame))
        points = {b.color: (camera_from_base @ np.r_[b.position, 1.0])[:3] for b in robot.scene.blocks}
        everything = np.stack(list(points.values()))
        colors = list(points)
        rng = np.random.default_rng(seed)
        for k, point in enumerate(points.values()):
            views.append(frame)
            states.append(state)
            task = prompt_for(colors, k, seed + k, rng)
            prompts.append(prompt_ids(tokenizer, task.instruction, config.prompt))
            named.append(point)
            targets.append(points[task.target_color] if task.family == "stack" else None)
            blocks.append(everything)
            carrying.append(False)
        if carry_frames and len(colors) > 1:
            k, other = rng.choice(len(colors), size=2, replace=False)
            instruction = MockTask("stack", colors[k], target_color=colors[other]).instruction
            obs = carry_frame(robot, instruction)
            if obs is not None:
                views.append(torch.stack([resize_image(obs.images[c], config.image_size) for c in config.cameras]))
                states.append(torch.from_numpy(normalize_state(obs.state[None, :7].astype(np.float32))[0]))
                prompts.append(prompt_ids(tokenizer, instruction, config.prompt))
                named.append(points[colors[other]])  # the block to stack on has not moved
                targets.append(points[colors[other]])
                blocks.append(np.stack([(camera_from_base @ np.r_[b.position, 1.0])[:3] for b in robot.scene.blocks]))
                carrying.append(True)
        if progress is not None:
            progress()
    named_t = torch.tensor(np.array(named), dtype=torch.float32)
    patch = config.featurizer.patch_size
    patches = patch_index(np.array(named), intrinsics, config.image_size, patch)
    stacked = np.array([t is not None for t in targets])
    target_patches = np.full(len(targets), -1, dtype=np.int64)
    if stacked.any():
        points_on = np.array([t for t in targets if t is not None])
        target_patches[stacked] = patch_index(points_on, intrinsics, config.image_size, patch)
    return PointingSamples(
        torch.stack(views),
        torch.stack(states),
        prompts,
        named_t,
        torch.from_numpy(patches),
        torch.from_numpy(target_patches),
        blocks,
        torch.tensor(carrying),
    )


def carry_frame(robot, instruction: str, max_ticks: int = 100):  # type: ignore[no-untyped-def]
    """The observation (rendered) once the scripted expert, posed ``instruction`` in the current scene from its start,
    holds the block at carry height; None if it does not get there in ``max_ticks``."""
    from oasis_client.sim.episodes import ExpertStepper
    from oasis_client.sim.expert import CARRY_HEIGHT

    robot.retask(instruction)
    expert = ExpertStepper(robot)
    for _ in range(max_ticks):
        obs = robot.get_observation(render=False)
        if robot.scene.held is not None and obs.pose[2, 3] > CARRY_HEIGHT - POSITION_SLACK:
            return robot.get_observation()
        expert.step()
    return None


def patch_index(points: np.ndarray, intrinsics: np.ndarray, image_size: int, patch_size: int) -> np.ndarray:
    """(N,) row-major patch index of camera-frame ``points`` (N, 3) seen through ``intrinsics`` at ``image_size``
    (points outside the view go to the nearest edge patch)."""
    uvw = points @ intrinsics.T
    grid = image_size // patch_size
    cell = np.clip(np.floor(uvw[:, :2] / uvw[:, 2:3] / patch_size).astype(np.int64), 0, grid - 1)
    return cell[:, 1] * grid + cell[:, 0]


class PatchScorer(nn.Module):
    """The dense term: a linear score per token run on the trajectory camera's patch grid (OASIS.patch_token_starts),
    cross-entropy against the named block's patch; and a second score per run against the patch of the block to
    stack on (stack prompts only, in every frame), so h3D holds where both blocks of a stack are whatever the arm
    does. The stage's own; it is not part of the model."""

    def __init__(self, width: int, runs: int) -> None:
        super().__init__()
        self.heads = nn.ModuleList(nn.Linear(width, 1) for _ in range(runs))
        self.target_heads = nn.ModuleList(nn.Linear(width, 1) for _ in range(runs))

    def loss(
        self,
        h3d: torch.Tensor,
        starts: list[int],
        tokens: int,
        named_patch: torch.Tensor,
        target_patch: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Mean cross-entropy over the runs of h3D (B, L, D) at ``starts`` against ``named_patch`` (B,), plus the
        second score's mean against ``target_patch`` (B,; -1 where there is none) where given."""
        loss = torch.stack(
            [
                F.cross_entropy(head(h3d[:, a : a + tokens]).squeeze(-1), named_patch)
                for head, a in zip(self.heads, starts)
            ]
        ).mean()
        if target_patch is not None and bool((target_patch >= 0).any()):
            loss = (
                loss
                + torch.stack(
                    [
                        F.cross_entropy(head(h3d[:, a : a + tokens]).squeeze(-1), target_patch, ignore_index=-1)
                        for head, a in zip(self.target_heads, starts)
                    ]
                ).mean()
            )
        return loss


def model_inputs(
    config: OasisConfig, samples: PointingSamples, rows: list[int], pad_id: int, device: torch.device | str = "cpu"
) -> tuple:  # type: ignore[type-arg]
    """The model's inputs for ``rows``, normalised per tower as the trainer's batches are."""
    pixels = samples.views[rows].to(device).float() / 255.0
    vlm_pixels, depth = TowerInputs(config, device)(pixels)
    ids, mask = pad_prompts([samples.prompts[i] for i in rows], pad_id)
    return (
        vlm_pixels,
        depth,
        ids.to(device),
        None if mask is None else mask.to(device),
        samples.states[rows].to(device),
    )


def pointing_loss(trajectory: torch.Tensor, named: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Squared error of every trajectory step's position (B, H, 3+) from the named block (B, 3), per ``scale`` (3,)."""
    return (((trajectory[..., :3] - named[:, None]) / scale) ** 2).mean()


@torch.no_grad()
def accuracy(
    model: torch.nn.Module,
    config: OasisConfig,
    samples: PointingSamples,
    pad_id: int,
    device: torch.device | str = "cpu",
) -> tuple[float, float]:
    """(how often the first trajectory step lies nearest the named block, its mean distance from it in metres)."""
    was_training = model.training
    model.eval()
    rows = list(range(len(samples)))
    predicted = torch.cat(
        [
            model(*model_inputs(config, samples, rows[k : k + 64], pad_id, device)).trajectory[:, 0, :3]
            for k in range(0, len(rows), 64)
        ]
    ).cpu()
    model.train(was_training)
    return nearest_is_named(predicted, samples)


@torch.no_grad()
def carry_accuracy(
    model: torch.nn.Module,
    config: OasisConfig,
    samples: PointingSamples,
    pad_id: int,
    device: torch.device | str = "cpu",
) -> tuple[float, float] | None:
    """:func:`accuracy` on the carry frames alone (None without any)."""
    rows = torch.nonzero(samples.carrying).flatten().tolist()
    if not rows:
        return None
    return accuracy(model, config, samples.subset(rows), pad_id, device)


def nearest_is_named(predicted: torch.Tensor, samples: PointingSamples) -> tuple[float, float]:
    """(how often ``predicted`` (N, 3) lies nearest the named block, its mean distance from it in metres)."""
    hits = [
        np.allclose(blocks[np.argmin(np.linalg.norm(blocks - p, axis=1))], named)
        for p, named, blocks in zip(predicted.numpy(), samples.named.numpy(), samples.blocks)
    ]
    return float(np.mean(hits)), float(torch.linalg.norm(predicted - samples.named, dim=1).mean())


def chance(samples: PointingSamples) -> float:
    """Nearest-is-named of a guess at a random block of the scene."""
    return float(np.mean([1.0 / len(blocks) for blocks in samples.blocks]))
