"""Training state beside ``out``: weights, AdamW moments, RNG and step as safetensors + JSON (no pickle)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import nn

from oasis_server.checkpoint.format import write_atomically
from oasis_server.train.config import TrainConfig


def train_state_paths(out: str | Path) -> tuple[Path, Path]:
    """``model.safetensors`` -> (``model.train.safetensors``, ``model.train.json``)."""
    out = Path(out)
    stem = out.name.removesuffix(".safetensors")
    return out.with_name(f"{stem}.train.safetensors"), out.with_name(f"{stem}.train.json")


def save_train_state(
    cfg: TrainConfig, step: int, model: nn.Module, optimizer: torch.optim.Optimizer, extra: dict[str, Any]
) -> None:
    """Weights, AdamW state and RNG as safetensors; step, config and scalars as JSON."""
    tensors_path, json_path = train_state_paths(cfg.out)
    tensors_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"model/{k}": v.detach().cpu().contiguous() for k, v in _unique_state(model).items()}
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for i, p in enumerate(params):
        for key, value in optimizer.state.get(p, {}).items():
            tensors[f"optim/{i}/{key}"] = torch.as_tensor(value).detach().cpu().contiguous()
    tensors["rng/torch"] = torch.get_rng_state()
    meta = {
        "step": step,
        "train_config": cfg.to_dict(),
        "param_groups": [{k: v for k, v in g.items() if k != "params"} for g in optimizer.param_groups],
        **extra,
    }
    write_atomically(lambda p: safetensors.torch.save_file(tensors, p), tensors_path)
    write_atomically(lambda p: p.write_text(json.dumps(meta, indent=1)), json_path)


def _unique_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict with tied tensors kept once (safetensors refuses shared storage)."""
    seen: set[int] = set()
    out = {}
    for name, tensor in model.state_dict(keep_vars=True).items():
        if id(tensor) in seen:
            continue
        seen.add(id(tensor))
        out[name] = tensor
    return out


def load_train_state(cfg: TrainConfig, model: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore what :func:`save_train_state` wrote; returns its JSON (with ``step``)."""
    tensors_path, json_path = train_state_paths(cfg.out)
    if not tensors_path.exists() or not json_path.exists():
        raise FileNotFoundError(f"--resume: no training state at {tensors_path} (+ {json_path.name})")
    meta = json.loads(json_path.read_text())
    saved, now = TrainConfig.from_dict(meta["train_config"]).to_dict(), cfg.to_dict()  # by the recipe's keys
    for key in (
        "dataset",
        "model_config",
        "batch_size",
        "variant",
        "init",
        "action_frame",
        "pose_source",
        "loss",
        "pretrain_dataset",
        "pretrain_steps",
        "pointing_robot",
        "pointing_scenes",
        "pointing_steps",
        "pointing_until",
    ):
        if saved[key] != now[key]:
            raise ValueError(f"--resume: {key} was {saved[key]!r} when the state was saved, now {now[key]!r}")
    tensors = safetensors.torch.load_file(tensors_path)
    weights = {k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")}
    state = model.state_dict(keep_vars=True)
    for name, tensor in state.items():
        if name not in weights:
            # A tied alias: filled through the tensor it shares.
            continue
        with torch.no_grad():
            tensor.copy_(weights[name])
    unknown = set(weights) - set(state)
    if unknown:
        raise ValueError(f"--resume: the saved state has tensors this model lacks: {sorted(unknown)[:5]}")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for i, p in enumerate(params):
        entries = {k.split("/", 2)[2]: v for k, v in tensors.items() if k.startswith(f"optim/{i}/")}
        if entries:
            optimizer.state[p] = {k: (v if k != "step" else v.clone()) for k, v in entries.items()}
    torch.set_rng_state(tensors["rng/torch"])
    return meta
