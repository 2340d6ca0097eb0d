"""Random-weight models and checkpoints, deterministic per seed (tests, demos, benchmarks, fresh heads)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from oasis_server.checkpoint.format import save_checkpoint
from oasis_server.checkpoint.metadata import default_action_space
from oasis_server.checkpoint.nominal_cameras import default_cameras
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.tensors import _model_class
from oasis_server.model.config import OasisConfig
from oasis_server.tokenizer import build_byte_tokenizer

if TYPE_CHECKING:
    from oasis_server.model.oasis import OASIS


def build_random_model(config: OasisConfig, seed: int) -> OASIS:
    """OASIS with the library's own initialisation, deterministic per ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _model_class()(config).eval()


def init_checkpoint(config_path: str | os.PathLike[str], out: str | os.PathLike[str], seed: int = 0) -> Path:
    """Write a random-weight checkpoint for the model config at ``config_path`` (tests, demos, benchmarks)."""
    config = OasisConfig.from_yaml(config_path)
    model = build_random_model(config, seed)
    action_dim, state_dim = (config.heads.action_dim, config.heads.state_dim)
    return save_checkpoint(
        out,
        model,
        config,
        tokenizer_json=build_byte_tokenizer().to_str(),
        normalization=Normalization.identity(action_dim, state_dim),
        action_space=default_action_space(),
        cameras=default_cameras(config),
        train={"kind": "random-init", "seed": seed},
    )
