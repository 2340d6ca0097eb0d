"""oasis-train: fit OASIS to a LeRobot v3 dataset (paper App. B: AdamW, warm-up + cosine, L = 0.1 L_traj + L_act).

From scratch (default) every part trains except the frozen depth model; from an imported checkpoint
(``init``) the VLM gets LoRA adapters (merged again before export) and the heads train fully. Under ``torchrun``
(WORLD_SIZE > 1) it runs DDP: one process per device, a DistributedSampler, logging and saving on rank 0.

Training state (weights, AdamW moments, RNG, step) is saved every ``save_every`` steps beside ``out`` as
``<stem>.train.safetensors`` + ``<stem>.train.json`` (no pickle); ``resume`` continues from it bit-exactly.
The final model is exported to ``out`` as the single-file checkpoint (see :mod:`oasis_server.train.export`).

Stages given to :func:`train` run before the first step (the mock recipe's pointing stage is one:
:mod:`oasis_server.train.mock_recipe.stage`); the trainer knows only the :class:`Stage` protocol, not them.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np
import torch
import torch.distributed as dist
from tokenizers import Tokenizer
from torch import nn
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from oasis_server.checkpoint.format import load_checkpoint, save_checkpoint
from oasis_server.checkpoint.metadata import default_action_space
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.random_init import build_random_model
from oasis_server.model.config import OasisConfig
from oasis_server.model.losses import LossParts, oasis_loss
from oasis_server.model.oasis import OASIS, OasisOutput
from oasis_server.policy import Policy
from oasis_server.tokenizer import build_word_tokenizer, tokenizer_from_json
from oasis_server.train.batches import BatchMaker, load_dataset, trajectory_scale
from oasis_server.train.config import TrainConfig, Variant
from oasis_server.train.dataset import DemonstrationDataset
from oasis_server.train.export import camera_record
from oasis_server.train.lora import apply_lora, merge_lora
from oasis_server.train.state import load_train_state, save_train_state


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine down to ``lr * min_lr_ratio`` at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
    return cfg.lr * (cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * cosine)


class OasisWithoutTrajectory(OASIS):
    """The paper's *w/o Traj.* ablation: no trajectory supervision; the decoder cross-attends to [h3D, state]."""

    def forward(
        self,
        vlm_pixels: torch.Tensor,
        depth_pixels: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None,
        state: torch.Tensor,
    ) -> OasisOutput:
        h3d, keep = self.encode(vlm_pixels, depth_pixels, input_ids, attention_mask)
        offset = self.instruction_offset(h3d, keep, input_ids.shape[1])
        state_token = self.decoder.state_proj(state.to(h3d.dtype))[:, None]
        if keep is not None:
            keep = torch.cat([keep, keep.new_ones(keep.shape[0], 1)], dim=1)
        actions, hidden = self.decoder(torch.cat([h3d, state_token], dim=1), keep, offset)
        trajectory = actions.new_zeros(actions.shape[0], actions.shape[1], 6)
        return OasisOutput(trajectory, actions, hidden, h3d)


def scratch_tokenizer(tasks: Iterable[str], vocab_size: int, prompt: str = "prismatic") -> Tokenizer:
    """The word tokenizer of a model trained from scratch (:func:`build_word_tokenizer`) for prompts of style
    ``prompt``, checked to fit it."""
    tokenizer = build_word_tokenizer(tasks, prompt)
    if tokenizer.get_vocab_size() > vocab_size:
        raise ValueError(
            f"the dataset's tasks have {tokenizer.get_vocab_size()} distinct words and tokens, more than the "
            f"model's vocab_size {vocab_size}: raise llm.vocab_size in the model config"
        )
    return tokenizer


def build_model(config: OasisConfig, variant: Variant, seed: int) -> OASIS:
    """A freshly initialised model of ``variant`` (deterministic per seed)."""
    if variant == "oasis":
        return build_random_model(config, seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # the same initial weights as OASIS of this seed
        return OasisWithoutTrajectory(config)


# --- the loop ----------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """The run's outcome, and everything a Policy needs to serve the trained model in memory."""

    out: Path | None  # the exported checkpoint (None for the ablation, and on ranks other than 0)
    steps: int
    final_loss: float
    wall_s: float
    history: list[tuple[int, float, float, float]]  # (step, total, trajectory, actions)
    model: OASIS  # LoRA merged, eval mode
    config: OasisConfig
    tokenizer_json: str
    normalization: Normalization
    action_space: dict[str, Any]
    cameras: dict[str, Any]

    def policy(self, device: str = "cpu") -> Policy:
        """Serve the trained model in-process (in float32)."""
        tokenizer = tokenizer_from_json(self.tokenizer_json)
        return Policy(
            model=self.model,
            config=self.config,
            tokenizer=tokenizer,
            normalization=self.normalization,
            action_space=self.action_space,
            cameras=self.cameras,
            name=self.config.name,
            device=device,
            dtype="float32",
        )


def distributed() -> tuple[int, int, int]:
    """(rank, local rank, world size); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0")), world


def process_batch(batch_size: int) -> int:
    """This process's share of a step's ``batch_size`` samples (all of them outside torchrun)."""
    world = dist.get_world_size() if dist.is_initialized() else 1
    if batch_size % world:
        raise ValueError(f"batch_size {batch_size} does not split evenly across {world} processes")
    return batch_size // world


def _batches(sampler: DistributedSampler, batch_size: int, start_step: int):  # type: ignore[no-untyped-def]
    """Index batches from ``start_step`` on: epoch e is the sampler's permutation for e, cut into batches."""
    per_epoch = len(sampler) // batch_size
    if per_epoch == 0:
        raise ValueError(f"batch size {batch_size} exceeds the {len(sampler)} samples of this process")
    epoch, skip = divmod(start_step, per_epoch)
    while True:
        sampler.set_epoch(epoch)
        order = list(sampler)
        for b in range(skip, per_epoch):
            yield order[b * batch_size : (b + 1) * batch_size]
        skip, epoch = 0, epoch + 1


@dataclass
class StageContext:
    """What a :class:`Stage` gets: the model as the loop will train it, and what its inputs are made with."""

    cfg: TrainConfig
    net: nn.Module  # the model, DDP-wrapped under torchrun
    config: OasisConfig
    tokenizer: Tokenizer
    normalization: Normalization
    dataset: DemonstrationDataset
    device: torch.device
    rank: int
    stream: TextIO
    progress: bool


class Stage(Protocol):
    """A stage that trains the model before its first step on the demonstrations, and not again on a resume (the
    mock recipe's pointing stage is one). The trainer saves the state after the stages, as step 0."""

    def prompts(self) -> list[str]:
        """The instructions it asks: a model trained from scratch gets their words in its tokenizer."""
        ...

    def run(self, ctx: StageContext) -> None: ...


@dataclass
class Run:
    """One run's process, model, data and optimizer, as :func:`prepare` sets them up."""

    cfg: TrainConfig
    rank: int
    world: int
    device: torch.device
    model: OASIS
    net: nn.Module  # ``model``, DDP-wrapped under torchrun
    config: OasisConfig
    tokenizer_json: str
    tokenizer: Tokenizer
    normalization: Normalization
    dataset: DemonstrationDataset
    dataset_cameras: list[str]  # the dataset's names for the model's cameras, in the model's order
    pretrain: DemonstrationDataset | None
    lora: dict[str, Any] | None
    optimizer: torch.optim.Optimizer
    trainable: list[nn.Parameter]
    start_step: int
    history: list[tuple[int, float, float, float]]  # (step, total, trajectory, actions), resumed with the state

    def batch_maker(self, data: DemonstrationDataset) -> BatchMaker:
        return BatchMaker(
            dataset=data,
            config=self.config,
            tokenizer=self.tokenizer,
            normalization=self.normalization,
            cameras=self.dataset_cameras,
            device=self.device,
            shift_pixels=self.cfg.shift_pixels,
        )

    def index_batches(self, data: DemonstrationDataset, first: int):  # type: ignore[no-untyped-def]
        sampler = DistributedSampler(
            data, num_replicas=self.world, rank=self.rank, shuffle=True, seed=self.cfg.seed, drop_last=True
        )
        return _batches(sampler, process_batch(self.cfg.batch_size), first)


def train(
    cfg: TrainConfig, stream: TextIO = sys.stderr, progress: bool = True, stages: Sequence[Stage] = ()
) -> TrainResult:
    """Run (or resume) training and export the final checkpoint to ``cfg.out``. ``stages`` run first (not on a
    resume); a config with ``pointing_steps`` needs the mock recipe's (``mock_recipe.stage.stages(cfg)``)."""
    started = time.perf_counter()
    if cfg.pointing_steps and not stages:
        raise ValueError(
            "train config: pointing_steps asks for the mock recipe's pointing stage: pass "
            "stages=oasis_server.train.mock_recipe.stage.stages(cfg) to train()"
        )
    run = prepare(cfg, stages)
    cfg = run.cfg  # as resolved (a fine-tune's action frame)
    if stages and not cfg.resume:
        ctx = StageContext(
            cfg=cfg,
            net=run.net,
            config=run.config,
            tokenizer=run.tokenizer,
            normalization=run.normalization,
            dataset=run.dataset,
            device=run.device,
            rank=run.rank,
            stream=stream,
            progress=progress,
        )
        for stage in stages:
            stage.run(ctx)
        if run.rank == 0:
            save_train_state(cfg, 0, run.model, run.optimizer, {"history": run.history})
    losses = fit(run, stream, progress)
    if run.rank == 0:
        save_train_state(cfg, cfg.steps, run.model, run.optimizer, {"history": run.history})
    merge_lora(run.model)
    run.model.eval()
    cameras = camera_record(run.config, run.dataset, run.dataset_cameras)
    action_space = default_action_space(cfg.action_frame)
    out: Path | None = None
    if run.rank == 0 and cfg.variant == "oasis":
        # The ablation's forward is not OASIS's, so a checkpoint of it would be served wrongly: it stays in memory.
        out = save_checkpoint(
            cfg.out,
            run.model,
            run.config,
            tokenizer_json=run.tokenizer_json,
            normalization=run.normalization,
            action_space=action_space,
            cameras=cameras,
            train=provenance(run, losses, time.perf_counter() - started),
        )
    if run.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    wall = time.perf_counter() - started
    return TrainResult(
        out=out,
        steps=cfg.steps,
        final_loss=losses[-1] if losses else float("nan"),
        wall_s=wall,
        history=run.history,
        model=run.model,
        config=run.config,
        tokenizer_json=run.tokenizer_json,
        normalization=run.normalization,
        action_space=action_space,
        cameras=cameras,
    )


def prepare(cfg: TrainConfig, stages: Sequence[Stage] = ()) -> Run:
    """The process (device, threads, seed), the model, the data, the tokenizer and the optimizer; resumed from the
    saved state where ``cfg.resume``."""
    rank, local_rank, world = distributed()
    device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    process_batch(cfg.batch_size)  # a batch that does not split fails before any work
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed + rank)
    initial = initial_model(cfg)
    cfg = cfg.replace(action_frame=initial.action_frame or cfg.action_frame or "ee")
    model, config, tokenizer_json, lora = initial.model, initial.config, initial.tokenizer_json, initial.lora
    model.train().to(device)
    dataset, dataset_cameras = load_dataset(cfg, config)
    pretrain = None
    if cfg.pretrain_dataset:
        pretrain, _ = load_dataset(cfg.replace(dataset=cfg.pretrain_dataset), config)
    if tokenizer_json is None:
        tasks = [
            *dataset.tasks.values(),
            *(pretrain.tasks.values() if pretrain is not None else ()),
            *(prompt for stage in stages for prompt in stage.prompts()),
        ]
        tokenizer_json = scratch_tokenizer(tasks, config.llm.vocab_size, config.prompt).to_str()
    normalization = initial.normalization or Normalization.from_stats(dataset.normalization_stats())
    optimizer, trainable = adamw(model, cfg)
    start_step, history = 0, []
    if cfg.resume:
        meta = load_train_state(cfg, model, optimizer)
        start_step = int(meta["step"])
        history = [tuple(h) for h in meta.get("history", [])]
    net: nn.Module = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[local_rank] if device.type == "cuda" else None, find_unused_parameters=True
        )
    return Run(
        cfg=cfg,
        rank=rank,
        world=world,
        device=device,
        model=model,
        net=net,
        config=config,
        tokenizer_json=tokenizer_json,
        tokenizer=tokenizer_from_json(tokenizer_json),
        normalization=normalization,
        dataset=dataset,
        dataset_cameras=dataset_cameras,
        pretrain=pretrain,
        lora=lora,
        optimizer=optimizer,
        trainable=trainable,
        start_step=start_step,
        history=history,  # type: ignore[arg-type]
    )


@dataclass
class Initial:
    """What training starts from: the model, its config and tokenizer (None: built from the tasks), its LoRA settings,
    and what a trained ``init`` keeps (its normalisation and action frame; None: the dataset's, the config's)."""

    model: OASIS
    config: OasisConfig
    tokenizer_json: str | None = None
    lora: dict[str, Any] | None = None
    normalization: Normalization | None = None
    action_frame: str | None = None


def initial_model(cfg: TrainConfig) -> Initial:
    """From scratch (no LoRA, the dataset's normalisation) or from the ``init`` checkpoint, with LoRA on its VLM. A
    trained ``init`` keeps its normalisation and its action frame: its heads learned to answer in that scale and that
    frame, and a new dataset's quantiles (a few recorded episodes) or another frame would change every answer at step
    0. An imported or random one, whose heads learned nothing, takes the dataset's and the config's."""
    if not cfg.init:
        if not cfg.model_config_path:
            raise ValueError("a model trained from scratch needs a model config (--config)")
        config = OasisConfig.from_yaml(cfg.model_config_path)
        return Initial(build_model(config, cfg.variant, cfg.seed), config)
    loaded = load_checkpoint(cfg.init)
    if cfg.variant == "no_traj":
        raise ValueError("the w/o Traj. ablation trains from scratch; drop --init")
    model: OASIS = loaded.model
    model.requires_grad_(True)
    model.depth.requires_grad_(not loaded.config.depth.frozen)
    wrapped = apply_lora(model.vlm, cfg.lora_rank, cfg.lora_alpha)  # freezes the VLM's own weights
    lora = {"rank": cfg.lora_rank, "alpha": cfg.lora_alpha, "wrapped": wrapped}
    if loaded.train.get("kind") != "trained":
        return Initial(model, loaded.config, loaded.tokenizer_json, lora)
    frame = str(loaded.action_space["frame"])
    if cfg.action_frame is not None and cfg.action_frame != frame:
        raise ValueError(
            f"--action-frame {cfg.action_frame}: {cfg.init} was trained to answer in the {frame!r} frame; fine-tuning "
            "keeps it (leave --action-frame out)"
        )
    return Initial(model, loaded.config, loaded.tokenizer_json, lora, loaded.normalization, frame)


def adamw(model: nn.Module, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, list[nn.Parameter]]:
    """AdamW over the trainable parameters (and those parameters), decay on matrices only."""
    trainable = [p for p in model.parameters() if p.requires_grad]
    decay = [p for p in trainable if p.ndim >= 2]
    no_decay = [p for p in trainable if p.ndim < 2]  # norms, biases, queries' scales: AdamW convention
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
        betas=(0.9, 0.95),
    )
    return optimizer, trainable


def traj_weight(cfg: TrainConfig) -> float:
    """lambda of the loss: none for the w/o Traj. ablation, which has no trajectory."""
    return 0.0 if cfg.variant == "no_traj" else cfg.traj_weight


def fit(run: Run, stream: TextIO, progress: bool) -> list[float]:
    """Steps ``run.start_step`` to ``steps`` (the curriculum's first ``pretrain_steps`` on its dataset), the state
    saved every ``save_every``; appends to ``run.history`` and returns this call's losses."""
    cfg = run.cfg
    lam = traj_weight(cfg)
    traj_scale = trajectory_scale(run.dataset.trajectories).to(run.device) if cfg.loss == "mse" else None
    make_batch = run.batch_maker(run.dataset)
    batches = run.index_batches(run.dataset, max(0, run.start_step - cfg.pretrain_steps))
    if run.pretrain is not None:
        make_pretrain_batch = run.batch_maker(run.pretrain)
        pretrain_batches = run.index_batches(run.pretrain, min(run.start_step, cfg.pretrain_steps))
    bar = tqdm(
        total=cfg.steps,
        initial=run.start_step,
        desc="train",
        unit="step",
        file=stream,
        mininterval=2.0,
        disable=not progress or run.rank != 0,
        dynamic_ncols=True,
    )
    losses: list[float] = []
    for step in range(run.start_step, cfg.steps):
        for group in run.optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        # Augmentation noise is a function of (seed, step, rank) alone, so a resumed run draws the same.
        generator = torch.Generator().manual_seed((cfg.seed * 1_000_003 + step) * 64 + run.rank)
        if step < cfg.pretrain_steps:
            batch = make_pretrain_batch(next(pretrain_batches), generator)
        else:
            batch = make_batch(next(batches), generator)
        parts = optimizer_step(run, batch, lam, traj_scale)
        losses.append(float(parts.total.detach()))
        run.history.append((step + 1, losses[-1], float(parts.trajectory.detach()), float(parts.actions.detach())))
        bar.update(1)
        if step % 10 == 0 or step + 1 == cfg.steps:
            bar.set_postfix(
                loss=f"{np.mean(losses[-50:]):.4f}",
                traj=f"{run.history[-1][2]:.3f}",
                act=f"{run.history[-1][3]:.3f}",
                lr=f"{lr_at(step, cfg):.2e}",
                refresh=False,
            )
        if run.rank == 0 and cfg.save_every and (step + 1) % cfg.save_every == 0 and step + 1 < cfg.steps:
            save_train_state(cfg, step + 1, run.model, run.optimizer, {"history": run.history})
    bar.close()
    return losses


def optimizer_step(run: Run, batch: dict[str, Any], lam: float, traj_scale: torch.Tensor | None) -> LossParts:
    """One forward, backward and AdamW step on ``batch``; L = lam L_traj + L_act."""
    out = run.net(*batch["inputs"])
    parts = oasis_loss(out, batch["trajectory"], batch["actions"], lam=lam, kind=run.cfg.loss, traj_scale=traj_scale)
    run.optimizer.zero_grad(set_to_none=True)
    parts.total.backward()
    if run.cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(run.trainable, run.cfg.grad_clip)
    run.optimizer.step()
    return parts


def provenance(run: Run, losses: list[float], wall_s: float) -> dict[str, Any]:
    """The checkpoint's ``train`` record: what the model was trained on and how."""
    cfg, dataset = run.cfg, run.dataset
    return {
        "kind": "trained",
        "variant": cfg.variant,
        "dataset": Path(cfg.dataset).name,
        "dataset_episodes": len(dataset.episodes),  # with cfg.episodes "successful": the successful ones
        "episodes": cfg.episodes,
        "dataset_frames": len(dataset),
        "dataset_seeds": dataset.episode_seeds(),
        "tasks": sorted(dataset.tasks.values()),
        "pretrain_dataset": Path(cfg.pretrain_dataset).name if cfg.pretrain_dataset else None,
        "pretrain_steps": cfg.pretrain_steps,
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "lr": cfg.lr,
        "warmup_steps": cfg.warmup,
        "traj_weight": traj_weight(cfg),
        "loss": cfg.loss,
        "pose_source": cfg.pose_source,
        "seed": cfg.seed,
        "init": Path(cfg.init).name if cfg.init else None,
        "lora": run.lora,
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "wall_s": round(wall_s, 1),
    }
