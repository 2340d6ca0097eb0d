"""Training objective (paper Eq. 6-8): L = lambda * L_traj + L_act, both L1 (or both squared errors).

L1 is the paper's, for a pretrained VLM. From scratch its gradient carries only the sign of each error, and a
tiny model sits at the conditional median for thousands of steps before its cross-attention finds the block
an instruction names; the squared error's gradient grows with the error and gets it out in hundreds.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, get_args

import torch

from .oasis import OasisOutput

LossKind = Literal["l1", "mse"]
LOSS_KINDS: tuple[str, ...] = get_args(LossKind)


class LossParts(NamedTuple):
    total: torch.Tensor
    trajectory: torch.Tensor
    actions: torch.Tensor


def chunk_loss(
    pred: torch.Tensor, target: torch.Tensor, kind: LossKind = "l1", scale: torch.Tensor | None = None
) -> torch.Tensor:
    """(1/H) sum_h ||target_h - pred_h||_1 (or its squared L2 norm): summed over a step's dims, averaged over
    steps and batch. ``scale`` (per dim) divides the errors first."""
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    error = pred - target.to(pred.dtype)
    if scale is not None:
        error = error / scale.to(error)
    if kind == "l1":
        return error.abs().sum(dim=-1).mean()
    if kind == "mse":
        return error.square().sum(dim=-1).mean()
    raise ValueError(f"loss must be one of {LOSS_KINDS}, got {kind!r}")


def oasis_loss(
    out: OasisOutput,
    traj_target: torch.Tensor,
    action_target: torch.Tensor,
    lam: float = 0.1,
    kind: LossKind = "l1",
    traj_scale: torch.Tensor | None = None,
) -> LossParts:
    """traj_target (B, H, 6) camera-frame poses; action_target (B, H, 7) normalised actions + gripper.

    ``traj_scale`` (6,) puts the trajectory's metres and radians in units like the normalised actions' (the
    trainer passes the targets' spread under "mse": squared centimetres would otherwise weigh nothing).
    """
    traj = chunk_loss(out.trajectory, traj_target, kind, traj_scale)
    act = chunk_loss(out.actions, action_target, kind)
    return LossParts(lam * traj + act, traj, act)
