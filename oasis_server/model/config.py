"""OasisConfig: every size and every choice the paper leaves open, as nested strict pydantic models.

The defaults are the paper's model (`configs/model/oasis-base.yaml`); `oasis-tiny.yaml` shrinks the same
classes for CPU tests. Unknown keys and values of the wrong type are refused by name, so a typo in a YAML file
fails loudly.
"""

from __future__ import annotations

import typing
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from oasis_server.config_models import StrictModel

# Prismatic reads these from preprocessor_config.json (tvf_normalize_params): ImageNet's mean/std rounded to
# bf16. The processor re-applies them after __init__, so they, not the exact ImageNet values, were used.
DINO_MEAN_BF16 = [0.484375, 0.455078125, 0.40625]
DINO_STD_BF16 = [0.228515625, 0.2236328125, 0.224609375]
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]

DepthTaps = Literal["T1", "T2", "T3"]
PromptStyle = Literal["prismatic", "instruction"]
PROMPT_STYLES: tuple[str, ...] = typing.get_args(PromptStyle)


class VisionTowerConfig(StrictModel):
    """A timm `VisionTransformer`, built with exactly these constructor args (no pretrained download)."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    class_token: bool = True
    reg_tokens: int = 0
    no_embed_class: bool = False
    init_values: float | None = None  # LayerScale init; None = no LayerScale
    global_pool: str = "token"  # SigLIP: "map" (its attention-pool head is built but unused)
    tap: int | None = None  # block whose output feeds the projector; None = second-to-last (Prismatic)
    mean: list[float] = Field(default_factory=lambda: list(IMAGENET_MEAN))
    std: list[float] = Field(default_factory=lambda: list(IMAGENET_STD))
    timm_id: str = ""  # the pretrained timm model these args reproduce (documentation; never fetched)

    @property
    def tap_index(self) -> int:
        return self.depth - 2 if self.tap is None else self.tap


def _dino_l_reg4() -> VisionTowerConfig:
    return VisionTowerConfig(
        embed_dim=1024,
        depth=24,
        num_heads=16,
        mlp_ratio=4.0,
        init_values=1e-5,
        reg_tokens=4,
        no_embed_class=True,
        mean=list(DINO_MEAN_BF16),
        std=list(DINO_STD_BF16),
        timm_id="vit_large_patch14_reg4_dinov2.lvd142m",
    )


def _siglip_so400m() -> VisionTowerConfig:
    return VisionTowerConfig(
        embed_dim=1152,
        depth=27,
        num_heads=16,
        mlp_ratio=3.7362,
        class_token=False,
        global_pool="map",
        mean=[0.5, 0.5, 0.5],
        std=[0.5, 0.5, 0.5],
        timm_id="vit_so400m_patch14_siglip_224.webli",
    )


class ProjectorConfig(StrictModel):
    """Prismatic's FusedMLPProjector: fc1 GELU fc2 GELU fc3 from the fused tower width to the LLM width."""

    hidden_dim: int | None = None  # fc1 output; None = 4 x fused vision width (Prismatic's choice)


class LLMConfig(StrictModel):
    """`transformers.Qwen2Config` fields (defaults: Qwen2.5-0.5B with Prismatic's padded vocab)."""

    vocab_size: int = 151936
    hidden_size: int = 896
    intermediate_size: int = 4864
    num_hidden_layers: int = 24
    num_attention_heads: int = 14
    num_key_value_heads: int = 2
    rope_theta: float = 1_000_000.0
    rms_norm_eps: float = 1e-6
    max_position_embeddings: int = 32768
    tie_word_embeddings: bool = True
    # Which `hidden_states` entry feeds h_l / h_v: -1 = the last (after the final RMSNorm), 0 = the input
    # embeddings, i = the output of layer i. The paper does not say; a released state dict decides.
    feature_layer: int = -1
    # Std of the random token embeddings; None = transformers' initializer_range (0.02). A model trained from
    # scratch sets 1.0: at 0.02 a word is ~1% of its own hidden state (the patches it attends to drown it), and
    # the heads never learn to read it. Pretrained weights replace the embeddings either way.
    embedding_init_std: float | None = None


class DepthConfig(StrictModel):
    """Depth Anything 3 metric ViT (plain DINOv2 layout) + DPT head; defaults = DA3METRIC-LARGE."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_grid: int = 37  # side of the stored pos_embed grid (518 px training size / 14)
    init_values: float = 1.0  # LayerScale (`ls1.gamma`, `ls2.gamma`)
    out_layers: list[int] = Field(default_factory=lambda: [4, 11, 17, 23])  # blocks tapped, normed
    features: int = 256  # DPT fusion width
    out_channels: list[int] = Field(default_factory=lambda: [256, 512, 1024, 1024])
    # What h_d is made of (REFERENCE §3): T1 = the normed backbone taps (DPT head not run), T2 = the four DPT
    # maps after projects + resize, T3 = the fused DPT map before output_conv1 (8x the patch grid: 128^2 at
    # 224 px, 16k tokens per view).
    taps: DepthTaps = "T1"
    views: list[str] | None = None  # cameras fed to DA3; None = all cameras
    # Each tap goes through its own 2-layer MLP (fc1 GELU fc2) to the heads' width; None = hidden = tap width.
    proj_hidden: int | None = None
    frozen: bool = True  # the paper freezes DA3METRIC-LARGE
    mean: list[float] = Field(default_factory=lambda: list(IMAGENET_MEAN))
    std: list[float] = Field(default_factory=lambda: list(IMAGENET_STD))


class HeadsConfig(StrictModel):
    """SE(3) trajectory predictor and action decoder (paper Table: 4 + 2 blocks, 896 wide, 8 heads, H = 8)."""

    hidden_dim: int = 896
    num_heads: int = 8
    predictor_layers: int = 4
    decoder_layers: int = 2
    # The paper gives 0.07B for both stacks; a 4x MLP would give 77M (10% over), 3x gives 67M.
    mlp_ratio: float = 3.0
    chunk_size: int = 8
    state_dim: int = 7
    action_dim: int = 7
    rope_theta: float = 10_000.0  # RoPE over the H query positions in self-attention
    # Off in the paper. On: the predictor's queries (the decoder's, in the w/o Traj. ablation) start from the
    # mean of the prompt's language states h_l, so the instruction reaches every query without competing with
    # ~200 visual tokens for cross-attention (from scratch, 0.3% of it went to the word that names the task).
    instruction_queries: bool = False
    # Off in the paper. On: the predictor's queries also start from a linear embedding of the state, so the
    # camera-frame trajectory can be the arm's known pose plus what the wrist view shows of the way to the target;
    # without it the predictor sees only images and words, and the absolute pose is as coarse as the third-person view.
    state_queries: bool = False


class OasisConfig(StrictModel):
    """The whole network. `image_size` is the square input of every tower; the Policy resizes to it."""

    name: str = "oasis-base"
    image_size: int = 224
    cameras: list[str] = Field(default_factory=lambda: ["third_person", "wrist"])  # VLM order
    trajectory_frame: str = "third_person"  # camera whose frame the predicted trajectory lives in
    # "prismatic": the Qwen chat prompt around the instruction (pretrained VLMs); "instruction": the bare
    # instruction between <|im_start|> and <|im_end|> (from scratch, the chat template's ~30 constant tokens
    # only dilute the few that differ between tasks).
    prompt: PromptStyle = "prismatic"
    # Off in the paper. On: the prompt (the mean of the LLM's states over it, run alone) scales and shifts each
    # trainable tower's patch embeddings per channel (FiLM, zero-initialised; `model/film.py`). From scratch,
    # attention alone never learned which of several blocks a colour names (docs/training-log.md).
    instruction_film: bool = False
    featurizer: VisionTowerConfig = Field(default_factory=_dino_l_reg4)
    fused_featurizer: VisionTowerConfig = Field(default_factory=_siglip_so400m)
    projector: ProjectorConfig = Field(default_factory=ProjectorConfig)
    llm: LLMConfig = Field(default_factory=LLMConfig)
    depth: DepthConfig = Field(default_factory=DepthConfig)
    heads: HeadsConfig = Field(default_factory=HeadsConfig)

    config_name: ClassVar[str] = "model config"

    @property
    def depth_views(self) -> list[str]:
        return list(self.cameras) if self.depth.views is None else list(self.depth.views)

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.featurizer.patch_size) ** 2

    @model_validator(mode="after")
    def _consistent(self) -> OasisConfig:
        """Raise ValueError naming the first inconsistent setting."""
        problems: list[str] = []
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            problems.append(f"cameras must be distinct and non-empty, got {self.cameras}")
        if self.trajectory_frame not in self.cameras:
            problems.append(f"trajectory_frame {self.trajectory_frame!r} is not one of cameras {self.cameras}")
        if self.llm.embedding_init_std is not None and not self.llm.embedding_init_std > 0:
            problems.append(f"llm.embedding_init_std must be positive, got {self.llm.embedding_init_std}")
        if self.depth.views is not None and (not self.depth.views or set(self.depth.views) - set(self.cameras)):
            problems.append(f"depth.views {self.depth.views} must be a non-empty subset of cameras {self.cameras}")
        for label, tower in (("featurizer", self.featurizer), ("fused_featurizer", self.fused_featurizer)):
            if not 0 <= tower.tap_index < tower.depth:
                problems.append(f"{label}.tap {tower.tap_index} is outside its {tower.depth} blocks")
            if self.image_size % tower.patch_size:
                problems.append(f"image_size {self.image_size} is not a multiple of {label}.patch_size")
            if len(tower.mean) != 3 or len(tower.std) != 3:
                problems.append(f"{label}.mean/std need 3 values each")
        if self.featurizer.patch_size != self.fused_featurizer.patch_size:
            problems.append("featurizer and fused_featurizer must share a patch size (tokens are joined on channels)")
        if self.image_size % self.depth.patch_size:
            problems.append(f"image_size {self.image_size} is not a multiple of depth.patch_size")
        if len(self.depth.out_layers) != 4 or len(self.depth.out_channels) != 4:
            problems.append("depth.out_layers and depth.out_channels need 4 entries (the DPT head has 4 levels)")
        if any(not 0 <= i < self.depth.depth for i in self.depth.out_layers):
            problems.append(f"depth.out_layers {self.depth.out_layers} are outside its {self.depth.depth} blocks")
        if not -1 <= self.llm.feature_layer <= self.llm.num_hidden_layers:
            problems.append(f"llm.feature_layer {self.llm.feature_layer} is outside [-1, {self.llm.num_hidden_layers}]")
        heads = self.heads
        if heads.hidden_dim % heads.num_heads or (heads.hidden_dim // heads.num_heads) % 2:
            problems.append("heads.hidden_dim / heads.num_heads must be an even integer (RoPE rotates pairs)")
        if heads.state_dim != 7 or heads.action_dim != 7:
            problems.append("heads.state_dim and heads.action_dim must be 7 (pose 6 + gripper 1; the wire fixes it)")
        if heads.chunk_size < 1 or heads.predictor_layers < 1 or heads.decoder_layers < 1:
            problems.append("heads.chunk_size, predictor_layers and decoder_layers must be >= 1")
        if problems:
            raise ValueError(f"model config {self.name!r}: " + "; ".join(problems))
        return self

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OasisConfig:
        """Build from a (YAML/JSON) mapping; unknown keys raise ValueError naming them."""
        return cls.load(data)

    @classmethod
    def from_yaml(cls, path: str | Path) -> OasisConfig:
        import yaml

        with open(path) as f:
            data = yaml.safe_load(f)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a model config must be a YAML mapping")
        try:
            return cls.from_dict(data)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
