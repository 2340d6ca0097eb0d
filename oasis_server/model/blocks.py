"""The query-transformer block shared by the trajectory predictor and the action decoder.

Pre-norm: RoPE self-attention over the H queries (temporal order), cross-attention to a context, MLP.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def rope_tables(
    length: int, head_dim: int, theta: float, device: torch.device, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin of shape (length, head_dim) for positions 0..length-1 (half-split layout, as Llama/Qwen)."""
    inv_freq = 1.0 / theta ** (torch.arange(0, head_dim, 2, device=device, dtype=torch.float32) / head_dim)
    angles = torch.arange(length, device=device, dtype=torch.float32)[:, None] * inv_freq[None]
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos().to(dtype), angles.sin().to(dtype)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., L, head_dim) by position; q.k then depends only on the position difference."""
    first, second = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-second, first], dim=-1) * sin


def sincos_2d(grid_h: int, grid_w: int, dim: int) -> torch.Tensor:
    """(grid_h * grid_w, dim) 2-D sine-cosine position codes, row-major: a quarter of the channels each for
    sin/cos of the row and of the column, at geometric frequencies (wavelengths 2 pi .. 200 pi patches).

    Random-initialised ViTs start from these instead of 0.02-scale noise (which is ~30x smaller than the patch
    embeddings), so where a thing is in the image is readable from the first step; pretrained weights replace them.
    """
    quarter = dim // 4
    freqs = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float32) / max(1, quarter))
    rows, cols = torch.meshgrid(
        torch.arange(grid_h, dtype=torch.float32), torch.arange(grid_w, dtype=torch.float32), indexing="ij"
    )
    rows, cols = rows.reshape(-1, 1) * freqs, cols.reshape(-1, 1) * freqs
    codes = torch.cat([rows.sin(), rows.cos(), cols.sin(), cols.cos()], dim=1)
    return F.pad(codes, (0, dim - codes.shape[1]))


def masked_mean(x: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    """(B, T, D) -> (B, D): the mean over the T entries ``keep`` (B, T) marks (all of them when None)."""
    if keep is None:
        return x.mean(dim=1)
    weights = keep.to(x.dtype)[..., None]
    return (x * weights).sum(dim=1) / weights.sum(dim=1)


class Attention(nn.Module):
    """Multi-head attention; self-attention when `context` is None (then RoPE applies)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
        rope: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        b, n, d = x.shape
        source = x if context is None else context
        q = self.q(x).unflatten(-1, (self.num_heads, -1)).transpose(1, 2)  # (B, h, N, hd)
        k, v = self.kv(source).unflatten(-1, (2, self.num_heads, -1)).permute(2, 0, 3, 1, 4)  # (B, h, L, hd)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        mask = None if context_mask is None else context_mask[:, None, None, :]  # (B, 1, 1, L), True = keep
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class QueryBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, num_heads)
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        rope: tuple[torch.Tensor, torch.Tensor],
    ) -> torch.Tensor:
        """x (B, H, D) queries; context (B, L, D); context_mask (B, L) bool or None (all valid)."""
        x = x + self.self_attn(self.norm1(x), rope=rope)
        x = x + self.cross_attn(self.norm2(x), self.norm_context(context), context_mask)
        return x + self.mlp(self.norm3(x))


class QueryTransformer(nn.Module):
    """H learnable queries refined by blocks against a context, then a linear head per query."""

    def __init__(
        self, num_queries: int, dim: int, num_heads: int, layers: int, mlp_ratio: float, out_dim: int, rope_theta: float
    ) -> None:
        super().__init__()
        self.rope_theta = rope_theta
        self.head_dim = dim // num_heads
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.blocks = nn.ModuleList(QueryBlock(dim, num_heads, mlp_ratio) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, out_dim)

    def forward(
        self, context: torch.Tensor, context_mask: torch.Tensor | None = None, query_offset: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """context (B, L, D) -> (head output (B, H, out_dim), hidden states (B, H, D)).

        ``query_offset`` (B, D), if given, is added to every query before the first block."""
        x = self.queries.expand(context.shape[0], -1, -1)
        if query_offset is not None:
            x = x + query_offset[:, None].to(x.dtype)
        rope = rope_tables(x.shape[1], self.head_dim, self.rope_theta, x.device, x.dtype)
        for block in self.blocks:
            x = block(x, context, context_mask, rope)
        hidden = self.norm(x)
        return self.head(hidden), hidden
