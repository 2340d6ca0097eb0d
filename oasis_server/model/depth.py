"""Depth Anything 3 metric model (DA3METRIC-LARGE): a plain DINOv2 ViT-L/14 and its DPT head.

Our own module, so the official weights load strictly: parameter names are upstream's after stripping
`model.backbone.pretrained.` (backbone) and `model.head.` (head). Views are independent (no cross-view
attention), so a batch of B x S views runs as B*S images.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import Mlp, sincos_2d
from .config import DepthConfig

BLOCK_EPS = 1e-6  # blocks' LayerNorms
FINAL_NORM_EPS = 1e-5  # the final `norm` is a default nn.LayerNorm upstream
POS_INTERP_OFFSET = 0.1  # DINOv2's historical offset in the pos-embed scale factor

_PosKey = tuple[int, int, torch.dtype, torch.device]  # pos_embed's version, storage pointer, dtype, device


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_values))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class SelfAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, N, hd)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class ViTBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, init_values: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=BLOCK_EPS)
        self.attn = SelfAttention(dim, num_heads)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=BLOCK_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, C)


def interpolate_pos_embed(pos_embed: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """Resample a (1, 1 + M*M, C) DINOv2 pos_embed to a grid_h x grid_w patch grid (cls entry kept).

    Matches upstream: bicubic, no antialias, `scale_factor=(g + 0.1) / M` (not `size=`, which differs by up
    to 1.75 at 16x16), computed in fp32.
    """
    m = math.isqrt(pos_embed.shape[1] - 1)
    if grid_h == m and grid_w == m:
        return pos_embed
    cls_pos, patch_pos = pos_embed[:, :1].float(), pos_embed[:, 1:].float()
    dim = pos_embed.shape[-1]
    grid = patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2)
    scale = ((grid_h + POS_INTERP_OFFSET) / m, (grid_w + POS_INTERP_OFFSET) / m)
    grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
    if grid.shape[-2:] != (grid_h, grid_w):
        raise ValueError(f"pos-embed interpolation gave {tuple(grid.shape[-2:])}, wanted {(grid_h, grid_w)}")
    patch_pos = grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
    return torch.cat([cls_pos, patch_pos], dim=1).to(pos_embed.dtype)


class DinoV2Backbone(nn.Module):
    """DA3's backbone: DINOv2 ViT with one cls token, no registers / RoPE / camera tokens."""

    def __init__(self, cfg: DepthConfig) -> None:
        super().__init__()
        self.patch_size = cfg.patch_size
        self.out_layers = list(cfg.out_layers)
        dim = cfg.embed_dim
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, dim))
        self.patch_embed = PatchEmbed(cfg.patch_size, dim)
        self.blocks = nn.ModuleList(
            ViTBlock(dim, cfg.num_heads, cfg.mlp_ratio, cfg.init_values) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=FINAL_NORM_EPS)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        with torch.no_grad():
            self.pos_embed[0, 1:] = sincos_2d(cfg.pos_grid, cfg.pos_grid, dim)
        nn.init.normal_(self.cls_token, std=1e-6)
        # Resampled pos_embed per grid, valid while the parameter is unchanged (same storage and version).
        self._pos_cache: dict[tuple[int, int], tuple[_PosKey, torch.Tensor]] = {}

    def _pos_for(self, grid_h: int, grid_w: int) -> torch.Tensor:
        p = self.pos_embed
        if torch.compiler.is_compiling():  # a compiled graph folds the resampling in; no pointers to key on
            return interpolate_pos_embed(p, grid_h, grid_w)
        key = (p._version, p.data_ptr(), p.dtype, p.device)
        hit = self._pos_cache.get((grid_h, grid_w))
        if hit is not None and hit[0] == key and not torch.is_grad_enabled():
            return hit[1]
        out = interpolate_pos_embed(p, grid_h, grid_w)
        if not torch.is_grad_enabled():
            self._pos_cache[(grid_h, grid_w)] = (key, out.detach())
        return out

    def forward(
        self,
        pixels: torch.Tensor,
        condition: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(B, S, 3, H, W) ImageNet-normalised -> per out_layer (tokens (B, S, N, C) normed, cls (B, S, C) raw).

        ``condition``, if given, maps the patch embeddings (B*S, N, C) first (the instruction FiLM)."""
        b, s, _, h, w = pixels.shape
        gh, gw = h // self.patch_size, w // self.patch_size
        x = self.patch_embed(pixels.flatten(0, 1))  # (B*S, N, C)
        if condition is not None:
            x = condition(x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self._pos_for(gh, gw)
        outputs = []
        last = max(self.out_layers)
        for i, block in enumerate(self.blocks[: last + 1]):
            x = block(x)
            if i in self.out_layers:
                tokens = self.norm(x[:, 1:])  # upstream norms every tap but hands the cls token out raw
                outputs.append((tokens.unflatten(0, (b, s)), x[:, 0].unflatten(0, (b, s))))
        return outputs


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """Top-down DPT fusion; the coarsest level (refinenet4) has no lateral input, hence no resConfUnit1."""

    def __init__(self, features: int, has_lateral: bool) -> None:
        super().__init__()
        if has_lateral:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(
        self, top: torch.Tensor, lateral: torch.Tensor | None = None, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if lateral is not None:
            top = top + self.resConfUnit1(lateral)
        top = self.resConfUnit2(top)
        if size is None:
            top = F.interpolate(top, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            top = F.interpolate(top, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(top)


class DPTHead(nn.Module):
    """DA3's DPT: 4 token maps -> fused map -> metric depth (exp) and sky (relu), at input resolution."""

    def __init__(self, cfg: DepthConfig) -> None:
        super().__init__()
        self.patch_size = cfg.patch_size
        c, f = cfg.out_channels, cfg.features
        self.projects = nn.ModuleList(nn.Conv2d(cfg.embed_dim, oc, 1) for oc in c)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),  # x4
                nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),  # x2
                nn.Identity(),  # x1
                nn.Conv2d(c[3], c[3], 3, stride=2, padding=1),  # /2
            ]
        )
        scratch = nn.Module()
        for i, oc in enumerate(c, start=1):
            setattr(scratch, f"layer{i}_rn", nn.Conv2d(oc, f, 3, padding=1, bias=False))
        for i in range(1, 5):
            setattr(scratch, f"refinenet{i}", FusionBlock(f, has_lateral=i != 4))
        scratch.output_conv1 = nn.Conv2d(f, f // 2, 3, padding=1)
        scratch.output_conv2 = nn.Sequential(nn.Conv2d(f // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 1, 1))
        scratch.sky_output_conv2 = nn.Sequential(nn.Conv2d(f // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 1, 1))
        self.scratch = scratch

    def pyramid(self, tokens: list[torch.Tensor], grid_h: int, grid_w: int) -> list[torch.Tensor]:
        """4 x (B', N, C) normed taps -> maps at 4x, 2x, 1x, 1/2x the patch grid (tap T2)."""
        maps = []
        for t, project, resize in zip(tokens, self.projects, self.resize_layers):
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], grid_h, grid_w)
            maps.append(resize(project(x)))
        return maps

    def fuse(self, maps: list[torch.Tensor]) -> torch.Tensor:
        """Pyramid -> one map at 8x the patch grid (refinenet1 upsamples x2), before output_conv1 (tap T3)."""
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(maps[0]), s.layer2_rn(maps[1]), s.layer3_rn(maps[2]), s.layer4_rn(maps[3])
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        return s.refinenet1(out, l1)

    def predict(self, fused: torch.Tensor, grid_h: int, grid_w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Fused map -> (depth, sky), each (B', H, W) at grid x patch_size."""
        out = self.scratch.output_conv1(fused)
        out = F.interpolate(
            out, size=(grid_h * self.patch_size, grid_w * self.patch_size), mode="bilinear", align_corners=True
        )
        depth = torch.exp(self.scratch.output_conv2(out)).squeeze(1)
        sky = torch.relu(self.scratch.sky_output_conv2(out)).squeeze(1)
        return depth, sky


class DepthAnything3(nn.Module):
    """Backbone + head; `features` returns what the config's tap choice feeds to h_d."""

    def __init__(self, cfg: DepthConfig) -> None:
        super().__init__()
        self.taps = cfg.taps
        self.patch_size = cfg.patch_size
        self.backbone = DinoV2Backbone(cfg)
        self.head = DPTHead(cfg)
        # Channel width of each tensor `features` returns.
        self.tap_dims: list[int] = {
            "T1": [cfg.embed_dim] * len(cfg.out_layers),
            "T2": list(cfg.out_channels),
            "T3": [cfg.features],
        }[cfg.taps]

    def features(
        self, pixels: torch.Tensor, condition: Callable[[torch.Tensor], torch.Tensor] | None = None
    ) -> list[torch.Tensor]:
        """(B, S, 3, H, W) -> list of (B, S * N_i, C_i) token sets, views joined on the sequence axis
        (``condition``: see :meth:`DinoV2Backbone.forward`)."""
        b, s = pixels.shape[:2]
        gh, gw = pixels.shape[-2] // self.patch_size, pixels.shape[-1] // self.patch_size
        taps = self.backbone(pixels, condition)
        if self.taps == "T1":
            return [tokens.flatten(1, 2) for tokens, _ in taps]
        maps = self.head.pyramid([tokens.flatten(0, 1) for tokens, _ in taps], gh, gw)
        if self.taps == "T3":
            maps = [self.head.fuse(maps)]
        # (B*S, C, h, w) -> (B, S*h*w, C)
        return [m.flatten(2).transpose(1, 2).reshape(b, -1, m.shape[1]) for m in maps]

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S, 3, H, W) -> metric-scale depth output and sky map, each (B, S, H, W).

        Metric depth in metres = focal_px * depth / 300 (DA3METRIC convention).
        """
        b, s = pixels.shape[:2]
        gh, gw = pixels.shape[-2] // self.patch_size, pixels.shape[-1] // self.patch_size
        taps = self.backbone(pixels)
        maps = self.head.pyramid([tokens.flatten(0, 1) for tokens, _ in taps], gh, gw)
        depth, sky = self.head.predict(self.head.fuse(maps), gh, gw)
        return depth.unflatten(0, (b, s)), sky.unflatten(0, (b, s))
