"""The parts of an OASIS that its forward never runs, dropped before a served model goes to the device.

The towers are tapped before their last blocks (Prismatic's second-to-last layer), so those blocks, the final
norms and SigLIP's attention-pool head never run; the depth model runs up to its last tap, and its DPT head only
as far as the tap choice needs it (none of it for T1). For oasis-base that is 73M parameters (146 MB in bf16).
"""

from __future__ import annotations

from torch import nn

from .oasis import OASIS


def _count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def drop_unused(model: OASIS) -> dict[str, int]:
    """Remove from ``model``, in place, every module ``OASIS.forward`` never runs; returns {part: parameters}.

    Afterwards the model serves ``forward`` exactly as before but no longer trains, saves a whole checkpoint or
    draws depth maps (``DepthAnything3.forward``): only the Policy that loaded it for serving does this. A second
    call finds nothing more to drop.
    """
    cfg = model.config
    dropped: dict[str, int] = {}

    def drop(name: str, module: nn.Module | None) -> None:
        if _count(module):
            dropped[name] = _count(module)

    for name, tower, tap in (
        ("featurizer", model.vlm.featurizer, cfg.featurizer.tap_index),
        ("fused_featurizer", model.vlm.fused_featurizer, cfg.fused_featurizer.tap_index),
    ):
        drop(f"vlm.{name}.blocks[{tap + 1}:]", tower.blocks[tap + 1 :])
        tower.blocks = tower.blocks[: tap + 1]
        for part in ("norm", "fc_norm", "head"):
            drop(f"vlm.{name}.{part}", getattr(tower, part))
            setattr(tower, part, nn.Identity())
        drop(f"vlm.{name}.attn_pool", tower.attn_pool)
        tower.attn_pool = None

    backbone = model.depth.backbone
    last = max(backbone.out_layers)
    drop(f"depth.backbone.blocks[{last + 1}:]", backbone.blocks[last + 1 :])
    backbone.blocks = backbone.blocks[: last + 1]
    head = model.depth.head
    if cfg.depth.taps == "T1":
        drop("depth.head", head)
        model.depth.head = None
    elif cfg.depth.taps == "T2" and head is not None:
        drop("depth.head.scratch", head.scratch)
        head.scratch = None
    elif head is not None:  # T3 stops at the fused map, before the output convolutions
        for part in ("output_conv1", "output_conv2", "sky_output_conv2"):
            drop(f"depth.head.scratch.{part}", getattr(head.scratch, part, None))
            setattr(head.scratch, part, None)
    return dropped
