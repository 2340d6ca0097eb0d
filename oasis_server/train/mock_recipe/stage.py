"""The pointing stage as a trainer :class:`~oasis_server.train.trainer.Stage`: the recipe's ``pointing:`` block
(``pointing_*`` in TrainConfig) trains the model to point at the named block before any step on the demonstrations,
with an AdamW and a patch scorer of its own (:mod:`.pointing`), and prints held-out accuracy when done.

    train(cfg, stages=stages(cfg))
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from tqdm import tqdm

from oasis_server.tokenizer import END_OF_TEXT
from oasis_server.train.batches import trajectory_scale
from oasis_server.train.config import POINTING_CHECK_EVERY, TrainConfig
from oasis_server.train.mock_recipe import pointing
from oasis_server.train.mock_recipe.pointing import PointingSamples
from oasis_server.train.trainer import Stage, StageContext, process_batch


def stages(cfg: TrainConfig) -> list[Stage]:
    """The stages ``cfg`` asks the trainer to run first: the pointing stage where it has ``pointing_steps``."""
    return [PointingStage()] if cfg.pointing_steps else []


class PointingStage:
    """Up to ``pointing_steps`` steps on the first frames (and a carry frame) of ``pointing_scenes`` rendered scenes of
    the mock robot config ``pointing_robot``; under ``pointing_until`` it ends once held-out scenes are pointed at
    right that often (checked every POINTING_CHECK_EVERY steps)."""

    def prompts(self) -> list[str]:
        return pointing.prompts()

    def run(self, ctx: StageContext) -> None:
        cfg = ctx.cfg
        pad = ctx.tokenizer.token_to_id(END_OF_TEXT)
        pad_id = 0 if pad is None else pad
        samples, held_out = _render(ctx)
        scale = trajectory_scale(ctx.dataset.trajectories)[:3].to(ctx.device)
        plain = getattr(ctx.net, "module", ctx.net)  # the held-out check runs outside DDP, the same on every rank
        with torch.random.fork_rng():  # the scorer starts the same on every rank
            torch.manual_seed(cfg.seed)
            runs = len(plain.patch_token_starts(0, ctx.config.trajectory_frame))
            scorer = pointing.PatchScorer(ctx.config.heads.hidden_dim, runs).to(ctx.device)
        trainable = [p for p in ctx.net.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW([*trainable, *scorer.parameters()], lr=pointing.LR, weight_decay=cfg.weight_decay)
        order = torch.Generator().manual_seed(cfg.seed * 1_000_003 + ctx.rank)
        bar = tqdm(
            total=cfg.pointing_steps,
            desc="point",
            unit="step",
            file=ctx.stream,
            mininterval=2.0,
            disable=not ctx.progress or ctx.rank != 0,
            dynamic_ncols=True,
        )
        step = 0
        while step < cfg.pointing_steps:
            rows = torch.randint(0, len(samples), (process_batch(cfg.batch_size),), generator=order).tolist()
            inputs = pointing.model_inputs(ctx.config, samples, rows, pad_id, ctx.device)
            out = ctx.net(*inputs)
            starts = plain.patch_token_starts(inputs[2].shape[1], ctx.config.trajectory_frame)
            dense = scorer.loss(
                out.h3d,
                starts,
                ctx.config.tokens_per_image,
                samples.named_patch[rows].to(ctx.device),
                samples.target_patch[rows].to(ctx.device),
            )
            loss = pointing.pointing_loss(out.trajectory, samples.named[rows].to(ctx.device), scale)
            optimizer.zero_grad(set_to_none=True)
            (loss + pointing.PATCH_WEIGHT * dense).backward()
            if dist.is_initialized():  # the scorer lives outside DDP: average its gradients by hand
                for p in scorer.parameters():
                    dist.all_reduce(p.grad)
                    p.grad /= dist.get_world_size()
            torch.nn.utils.clip_grad_norm_([*trainable, *scorer.parameters()], 1.0)
            optimizer.step()
            step += 1
            bar.update(1)
            if step % 10 == 0:
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", patch=f"{float(dense.detach()):.3f}", refresh=False)
            if cfg.pointing_until and step % POINTING_CHECK_EVERY == 0 and step < cfg.pointing_steps:
                hits, _ = pointing.accuracy(plain, ctx.config, held_out, pad_id, ctx.device)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}", held_out=f"{hits:.2f}", refresh=False)
                if hits >= cfg.pointing_until:
                    break
        bar.close()
        if ctx.rank == 0:
            _report(ctx, plain, held_out, pad_id, step)


def _render(ctx: StageContext) -> tuple[PointingSamples, PointingSamples]:
    """The stage's training samples and its held-out ones, rendered by the ``pointing_robot`` mock."""
    from oasis_client.sim.robot import MockRobot, RobotConfig

    cfg = ctx.cfg
    robot_config = RobotConfig.from_yaml(cfg.pointing_robot or "")
    if robot_config.robot != "mock":
        raise ValueError(f"train config: pointing_robot must be a mock robot config, got robot {robot_config.robot!r}")
    robot = MockRobot(robot_config)
    seeds = range(pointing.SEED, pointing.SEED + cfg.pointing_scenes)
    held_out_seeds = range(pointing.HELD_OUT_SEED, pointing.HELD_OUT_SEED + pointing.HELD_OUT)
    bar = tqdm(
        total=len(seeds) + pointing.HELD_OUT,
        desc="point: render",
        unit="scene",
        file=ctx.stream,
        mininterval=2.0,
        disable=not ctx.progress or ctx.rank != 0,
        dynamic_ncols=True,
    )
    normalize = ctx.normalization.normalize_state
    samples = pointing.render_samples(robot, ctx.config, ctx.tokenizer, normalize, seeds, bar.update)
    held_out = pointing.render_samples(robot, ctx.config, ctx.tokenizer, normalize, held_out_seeds, bar.update)
    bar.close()
    return samples, held_out


def _report(ctx: StageContext, model: torch.nn.Module, held_out: PointingSamples, pad_id: int, steps: int) -> None:
    hits, error = pointing.accuracy(model, ctx.config, held_out, pad_id, ctx.device)
    print(
        f"point: after {steps} steps, on {pointing.HELD_OUT} held-out scenes the trajectory lies nearest the named "
        f"block {hits:.2f} of the time (chance {pointing.chance(held_out):.2f}), {100 * error:.1f} cm from it",
        file=ctx.stream,
        flush=True,
    )
    carry = pointing.carry_accuracy(model, ctx.config, held_out, pad_id, ctx.device)
    if carry is not None:
        print(
            f"point: on the {int(held_out.carrying.sum())} carry frames among them (the block to stack on) "
            f"{carry[0]:.2f}, {100 * carry[1]:.1f} cm from it",
            file=ctx.stream,
            flush=True,
        )
