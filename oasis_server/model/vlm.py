"""Prismatic-style VLM: DINOv2 + SigLIP towers (timm), fused MLP projector, Qwen2 body (transformers).

Upstream `modeling_prismatic.py` is never imported (it pins old timm/transformers); this rebuilds the same
module tree so the HF/OpenVLA keys map 1:1 (`vision_backbone.featurizer` -> `featurizer`, ...).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from timm.models.vision_transformer import VisionTransformer
from torch import nn
from transformers import Qwen2Config, Qwen2Model

from .blocks import sincos_2d
from .config import LLMConfig, OasisConfig, VisionTowerConfig
from .film import InstructionFiLM


def build_tower(cfg: VisionTowerConfig, image_size: int) -> VisionTransformer:
    """The timm ViT with the constructor args of `cfg.timm_id` (`num_classes=0`), random init but for 2-D
    sin-cos position embeddings (:func:`sincos_2d`) on the patches."""
    tower = VisionTransformer(
        img_size=image_size,
        patch_size=cfg.patch_size,
        embed_dim=cfg.embed_dim,
        depth=cfg.depth,
        num_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_ratio,
        init_values=cfg.init_values,
        class_token=cfg.class_token,
        reg_tokens=cfg.reg_tokens,
        no_embed_class=cfg.no_embed_class,
        global_pool=cfg.global_pool,
        num_classes=0,
    )
    grid_h, grid_w = tower.patch_embed.grid_size
    with torch.no_grad():
        # pos_embed rows: the class token's first when it is embedded with the patches, then the patch grid.
        tower.pos_embed[0, -grid_h * grid_w :] = sincos_2d(grid_h, grid_w, cfg.embed_dim)
    return tower


def tower_tokens(
    tower: VisionTransformer,
    tap: int,
    pixels: torch.Tensor,
    condition: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """(B, 3, S, S) -> (B, N, C): block `tap`'s output, prefix tokens dropped, no final norm.

    Same result as `get_intermediate_layers(x, n={tap})[0]` (timm's `forward_intermediates`, step by step), but
    stops after block `tap`, and `condition`, if given, maps the patch embeddings before the position codes are
    added (the instruction FiLM).
    """
    x = tower.patch_embed(pixels)
    if condition is not None:
        x = condition(x)
    x = tower.norm_pre(tower.patch_drop(tower._pos_embed(x)))
    for block in tower.blocks[: tap + 1]:
        x = block(x)
    return x[:, tower.num_prefix_tokens :]


def qwen2_config(cfg: LLMConfig) -> Qwen2Config:
    return Qwen2Config(
        vocab_size=cfg.vocab_size,
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        num_key_value_heads=cfg.num_key_value_heads,
        rope_theta=cfg.rope_theta,
        rms_norm_eps=cfg.rms_norm_eps,
        max_position_embeddings=cfg.max_position_embeddings,
        tie_word_embeddings=cfg.tie_word_embeddings,
        use_cache=False,
        attn_implementation="sdpa",
    )


class FusedMLPProjector(nn.Module):
    """Fused tower width -> LLM width (Prismatic's `no-align+fused-gelu-mlp`)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)
        self.fc3 = nn.Linear(out_dim, out_dim)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act(self.fc2(self.act(self.fc1(x)))))


class PrismaticVLM(nn.Module):
    def __init__(self, cfg: OasisConfig) -> None:
        super().__init__()
        self.dino_tap = cfg.featurizer.tap_index
        self.siglip_tap = cfg.fused_featurizer.tap_index
        self.feature_layer = cfg.llm.feature_layer
        self.featurizer = build_tower(cfg.featurizer, cfg.image_size)
        self.fused_featurizer = build_tower(cfg.fused_featurizer, cfg.image_size)
        fused_dim = cfg.featurizer.embed_dim + cfg.fused_featurizer.embed_dim
        hidden = cfg.projector.hidden_dim or 4 * fused_dim
        self.projector = FusedMLPProjector(fused_dim, hidden, cfg.llm.hidden_size)
        self.llm = Qwen2Model(qwen2_config(cfg.llm))
        if cfg.llm.embedding_init_std is not None:
            nn.init.normal_(self.llm.embed_tokens.weight, std=cfg.llm.embedding_init_std)

    def patch_embeddings(
        self, pixels: torch.Tensor, film: InstructionFiLM | None = None, cond: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, V, 6, S, S): per view 3 DINO- then 3 SigLIP-normalised channels -> (B, V * N, D_llm).

        With ``film`` (and ``cond`` (B, D_llm), the prompt's condition) each tower's patch embeddings
        are conditioned on the instruction."""
        b, v = pixels.shape[:2]
        flat = pixels.flatten(0, 1)

        def conditioned(name: str) -> Callable[[torch.Tensor], torch.Tensor] | None:
            return None if film is None or cond is None else functools.partial(film.modulate, name, cond=cond)

        dino = tower_tokens(self.featurizer, self.dino_tap, flat[:, :3], conditioned("featurizer"))
        siglip = tower_tokens(self.fused_featurizer, self.siglip_tap, flat[:, 3:], conditioned("fused_featurizer"))
        patches = self.projector(torch.cat([dino, siglip], dim=-1))  # towers joined on channels, DINO first
        return patches.reshape(b, v * patches.shape[1], -1)  # views joined on the sequence axis

    def forward(
        self,
        pixels: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        film: InstructionFiLM | None = None,
        cond: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (h_l (B, T, D_llm) at the T prompt tokens, h_v (B, V * N, D_llm) at the patches).

        The patches go in after prompt token 0 (`<|im_start|>`): [tok0, patches, tok1...]. `attention_mask`
        (B, T) marks right-padding of shorter prompts in a batch (None = no padding); the model is causal,
        so padding after a prompt never changes that prompt's hidden states.
        """
        patches = self.patch_embeddings(pixels, film, cond)
        tokens = self.llm.embed_tokens(input_ids)
        n_vis = patches.shape[1]
        embeds = torch.cat([tokens[:, :1], patches.to(tokens.dtype), tokens[:, 1:]], dim=1)
        mask = None
        if attention_mask is not None:
            ones = attention_mask.new_ones(attention_mask.shape[0], n_vis)
            mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
        want_all = self.feature_layer != -1
        out = self.llm(inputs_embeds=embeds, attention_mask=mask, use_cache=False, output_hidden_states=want_all)
        hidden = out.hidden_states[self.feature_layer] if want_all else out.last_hidden_state
        h_v = hidden[:, 1 : 1 + n_vis]
        h_l = torch.cat([hidden[:, :1], hidden[:, 1 + n_vis :]], dim=1)
        return h_l, h_v
