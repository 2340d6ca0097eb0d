"""Instruction FiLM: the prompt's words scale and shift each vision tower's patch embeddings, per channel.

Off in the paper (a pretrained VLM already grounds words in pixels). Trained from scratch, the tiny model had
only attention to tell which of several blocks a colour names, and never learned it (docs/training-log.md); RT-1
conditions its image tokenizer on the instruction the same way. Zero-initialised, so the model starts out exactly
as without it.
"""

from __future__ import annotations

import torch
from torch import nn


class InstructionFiLM(nn.Module):
    """One linear map per tower: the prompt's condition (B, D) -> [gamma, beta] (B, 2 C)."""

    def __init__(self, cond_dim: int, dims: dict[str, int]) -> None:
        super().__init__()
        self.maps = nn.ModuleDict({name: nn.Linear(cond_dim, 2 * dim) for name, dim in dims.items()})
        for layer in self.maps.values():
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def modulate(self, name: str, tokens: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """tokens (B * V, N, C), views of one sample adjacent; cond (B, D), the mean of the LLM's states over the
        prompt's unpadded tokens (OASIS.instruction_condition) -> (1 + gamma) * tokens + beta."""
        gamma, beta = self.maps[name](cond.to(tokens.dtype)).chunk(2, dim=-1)  # (B, C) each
        views = tokens.shape[0] // cond.shape[0]
        gamma, beta = gamma.repeat_interleave(views, dim=0)[:, None], beta.repeat_interleave(views, dim=0)[:, None]
        return tokens * (1.0 + gamma) + beta
