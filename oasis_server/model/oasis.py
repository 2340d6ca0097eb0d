"""OASIS: 3D-aware encoder -> SE(3) trajectory predictor -> action decoder (paper §4).

h3D = [h_l, h_v, h_d] (language, visual, metric-depth hidden states, all projected to the heads' width D).
The predictor's H queries cross-attend to h3D and a linear head reads a camera-frame trajectory (H x 6:
position + axis-angle) off their hidden states h_traj (with `heads.instruction_queries`, the queries start from
the mean of h_l: a from-scratch model's path to the instruction; with `heads.state_queries`, also from a linear
embedding of the state); the decoder's H queries cross-attend to
[h_traj, Linear(state)] and output H x 7 actions (6-DoF relative motion + gripper), in normalised units.
With `instruction_film` the towers' patch embeddings are conditioned on the prompt's words (see `film`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch
from torch import nn

from .blocks import QueryTransformer, masked_mean
from .config import OasisConfig
from .depth import DepthAnything3
from .film import InstructionFiLM
from .vlm import PrismaticVLM

TRAJECTORY_DIM = 6  # camera-frame position (3) + axis-angle (3)


class OasisOutput(NamedTuple):
    trajectory: torch.Tensor  # (B, H, 6) camera-frame end-effector poses
    actions: torch.Tensor  # (B, H, 7) normalised relative actions + gripper
    traj_hidden: torch.Tensor  # (B, H, D) the pose-supervised hidden states h_traj
    h3d: torch.Tensor  # (B, T + V*N + N_d, D) what the heads read (see OASIS.patch_token_starts)


class TokenProjector(nn.Module):
    """Per-tap 2-layer MLP from a depth feature width to D (fc1 GELU fc2)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ActionDecoder(QueryTransformer):
    """QueryTransformer whose context is [h_traj, state token]."""

    def __init__(self, cfg: OasisConfig) -> None:
        h = cfg.heads
        super().__init__(
            h.chunk_size, h.hidden_dim, h.num_heads, h.decoder_layers, h.mlp_ratio, h.action_dim, h.rope_theta
        )
        self.state_proj = nn.Linear(h.state_dim, h.hidden_dim)  # the paper's linear state embedding

    def decode(self, traj_hidden: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(B, H, D), (B, state_dim) normalised -> actions (B, H, action_dim)."""
        state_token = self.state_proj(state.to(traj_hidden.dtype))[:, None]
        actions, _ = self(torch.cat([traj_hidden, state_token], dim=1))
        return actions


class OASIS(nn.Module):
    def __init__(self, cfg: OasisConfig) -> None:
        super().__init__()
        self.config = cfg
        d = cfg.heads.hidden_dim
        self.vlm = PrismaticVLM(cfg)
        self.depth = DepthAnything3(cfg.depth)
        if cfg.depth.frozen:
            self.depth.requires_grad_(False)
        self.depth_proj = nn.ModuleList(TokenProjector(c, cfg.depth.proj_hidden or c, d) for c in self.depth.tap_dims)
        self.film = None
        if cfg.instruction_film:
            dims = {"featurizer": cfg.featurizer.embed_dim, "fused_featurizer": cfg.fused_featurizer.embed_dim}
            if not cfg.depth.frozen:  # a frozen depth model runs without gradients: nothing would train its map
                dims["depth"] = cfg.depth.embed_dim
            self.film = InstructionFiLM(cfg.llm.hidden_size, dims)
        self.lang_proj = nn.Linear(cfg.llm.hidden_size, d)
        self.vis_proj = nn.Linear(cfg.llm.hidden_size, d)
        h = cfg.heads
        self.predictor = QueryTransformer(
            h.chunk_size, d, h.num_heads, h.predictor_layers, h.mlp_ratio, TRAJECTORY_DIM, h.rope_theta
        )
        self.predictor_state_proj = nn.Linear(h.state_dim, d) if h.state_queries else None
        self.decoder = ActionDecoder(cfg)

    def encode(
        self,
        vlm_pixels: torch.Tensor,
        depth_pixels: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> h3D (B, T + V*N + N_d, D) and its key mask (B, L) bool (None when nothing is padded)."""
        cond = None if self.film is None else self.instruction_condition(input_ids, attention_mask)
        h_l, h_v = self.vlm(vlm_pixels, input_ids, attention_mask, self.film, cond)
        if self.config.depth.frozen:
            with torch.no_grad():
                depth_feats = self.depth.features(depth_pixels)
        else:
            condition = None if cond is None else functools.partial(self.film.modulate, "depth", cond=cond)
            depth_feats = self.depth.features(depth_pixels, condition)
        h_d = [proj(f) for proj, f in zip(self.depth_proj, depth_feats)]
        h3d = torch.cat([self.lang_proj(h_l), self.vis_proj(h_v), *h_d], dim=1)
        if attention_mask is None:
            return h3d, None
        keep = torch.ones(h3d.shape[:2], dtype=torch.bool, device=h3d.device)
        keep[:, : attention_mask.shape[1]] = attention_mask.bool()
        return h3d, keep

    def instruction_condition(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
        """FiLM's condition (B, D_llm): the prompt run through the LLM alone, its states averaged over the unpadded
        tokens. Unlike the mean word embedding it tells "stack the red block on the blue block" from "stack the blue
        block on the red block"."""
        text = self.vlm.llm(input_ids=input_ids, attention_mask=attention_mask, use_cache=False)
        return masked_mean(text.last_hidden_state, attention_mask)

    def instruction_offset(self, h3d: torch.Tensor, keep: torch.Tensor | None, prompt_len: int) -> torch.Tensor | None:
        """The queries' start offset under ``heads.instruction_queries``: the mean of h_l (the first ``prompt_len``
        entries of h3D) over the prompt's unpadded tokens, (B, D); None when the option is off."""
        if not self.config.heads.instruction_queries:
            return None
        return masked_mean(h3d[:, :prompt_len], None if keep is None else keep[:, :prompt_len])

    def forward(
        self,
        vlm_pixels: torch.Tensor,
        depth_pixels: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None,
        state: torch.Tensor,
    ) -> OasisOutput:
        """vlm_pixels (B, V, 6, S, S); depth_pixels (B, V_d, 3, S, S); input_ids / attention_mask (B, T)
        (mask None = no padding); state (B, 7) normalised."""
        h3d, keep = self.encode(vlm_pixels, depth_pixels, input_ids, attention_mask)
        offset = self.instruction_offset(h3d, keep, input_ids.shape[1])
        if self.predictor_state_proj is not None:
            from_state = self.predictor_state_proj(state.to(h3d.dtype))
            offset = from_state if offset is None else offset + from_state
        trajectory, traj_hidden = self.predictor(h3d, keep, offset)
        actions = self.decoder.decode(traj_hidden, state)
        return OasisOutput(trajectory, actions, traj_hidden, h3d)

    def patch_token_starts(self, prompt_len: int, camera: str) -> list[int]:
        """Where in h3D the runs of ``camera``'s patch tokens begin, each N long in row-major patch order: its VLM
        patches, and every depth tap's when the depth model sees that camera on the same grid (T1 taps)."""
        cfg = self.config
        n = cfg.tokens_per_image
        starts = [prompt_len + list(cfg.cameras).index(camera) * n]
        same_grid = cfg.depth.taps == "T1" and cfg.depth.patch_size == cfg.featurizer.patch_size
        if same_grid and camera in cfg.depth_views:
            per_tap = len(cfg.depth_views) * n
            first = prompt_len + len(cfg.cameras) * n + cfg.depth_views.index(camera) * n
            starts += [first + k * per_tap for k in range(len(cfg.depth.out_layers))]
        return starts
