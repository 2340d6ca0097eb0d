"""LoRA for nn.Linear: a frozen base weight plus a trainable low-rank update, merged back before export."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class LoRALinear(nn.Module):
    """``y = base(x) + (alpha / rank) * x A^T B^T`` with ``base`` frozen; ``B`` starts at zero (no change at step 0)."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__()
        if rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {rank}")
        self.base = base
        self.base.requires_grad_(False)
        self.rank = rank
        self.scale = alpha / rank
        like = {"dtype": base.weight.dtype, "device": base.weight.device}
        self.lora_a = nn.Parameter(torch.empty(rank, base.in_features, **like))
        self.lora_b = nn.Parameter(torch.zeros(base.out_features, rank, **like))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (x @ self.lora_a.t() @ self.lora_b.t()) * self.scale

    def merged(self) -> nn.Linear:
        """A plain nn.Linear whose weight includes the low-rank update."""
        out = nn.Linear(self.base.in_features, self.base.out_features, bias=self.base.bias is not None)
        out = out.to(device=self.base.weight.device, dtype=self.base.weight.dtype)
        with torch.no_grad():
            out.weight.copy_(self.base.weight + self.scale * (self.lora_b @ self.lora_a))
            if self.base.bias is not None:
                out.bias.copy_(self.base.bias)
        return out


def apply_lora(module: nn.Module, rank: int, alpha: float, targets: Sequence[str] | None = None) -> int:
    """Wrap every nn.Linear under ``module`` (or those whose name ends in one of ``targets``); returns the count.

    Everything else under ``module`` is frozen: only the LoRA factors train.
    """
    module.requires_grad_(False)
    replaced = 0
    for _, parent in list(module.named_modules()):
        for child_name, child in list(parent.named_children()):
            if not isinstance(child, nn.Linear):
                continue
            if targets is not None and child_name not in targets:
                continue
            setattr(parent, child_name, LoRALinear(child, rank, alpha))
            replaced += 1
    if replaced == 0:
        raise ValueError(f"apply_lora: no nn.Linear matched targets {list(targets) if targets else 'all'}")
    return replaced


def merge_lora(module: nn.Module) -> int:
    """Replace every LoRALinear under ``module`` by its merged nn.Linear, in place; returns the count."""
    merged = 0
    for parent in list(module.modules()):
        for child_name, child in list(parent.named_children()):
            if isinstance(child, LoRALinear):
                setattr(parent, child_name, child.merged())
                merged += 1
    return merged
