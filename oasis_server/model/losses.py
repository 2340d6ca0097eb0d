"""Training objective (paper Eq. 6-8): L = lambda * L_traj + L_act, both L1."""

from __future__ import annotations

from typing import NamedTuple

import torch

from .oasis import OasisOutput


class LossParts(NamedTuple):
    total: torch.Tensor
    trajectory: torch.Tensor
    actions: torch.Tensor


def chunk_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(1/H) sum_h ||target_h - pred_h||_1: the L1 norm over a step's dims, averaged over steps and batch."""
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    return (pred - target.to(pred.dtype)).abs().sum(dim=-1).mean()


def oasis_loss(out: OasisOutput, traj_target: torch.Tensor, action_target: torch.Tensor,
               lam: float = 0.1) -> LossParts:
    """traj_target (B, H, 6) camera-frame poses; action_target (B, H, 7) normalised actions + gripper."""
    traj = chunk_l1(out.trajectory, traj_target)
    act = chunk_l1(out.actions, action_target)
    return LossParts(lam * traj + act, traj, act)
