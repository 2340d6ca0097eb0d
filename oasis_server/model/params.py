"""Parameter breakdown beside the paper's table, counted on the meta device (no memory, no init cost)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import OasisConfig
from .oasis import OASIS


@dataclass(frozen=True)
class ParamRow:
    name: str
    params: int
    paper_b: float  # the paper's figure, billions
    compare_b: float  # what `params` should land near (differs from paper_b where the paper counts LoRA)
    note: str = ""

    @property
    def ratio(self) -> float:
        return self.params / (self.compare_b * 1e9)


def _count(*modules: nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


def build_on_meta(cfg: OasisConfig) -> OASIS:
    """The network with shapes only: for counting and memory estimates of sizes that would not fit in RAM."""
    with torch.device("meta"):
        return OASIS(cfg)


def param_breakdown(cfg: OasisConfig) -> list[ParamRow]:
    """Rows of the paper's 'Full parameter breakdown of OASIS' table, plus the total."""
    model = build_on_meta(cfg)
    decoder_stack = [
        model.decoder.queries,
        *model.decoder.blocks.parameters(),
        *model.decoder.norm.parameters(),
        *model.decoder.head.parameters(),
    ]
    heads = _count(model.predictor) + sum(p.numel() for p in decoder_stack)
    projections = _count(model.depth_proj, model.lang_proj, model.vis_proj, model.decoder.state_proj)
    rows = [
        ParamRow("DA3METRIC-LARGE", _count(model.depth), 0.35, 0.35, "backbone + DPT head, frozen"),
        ParamRow("VLM (Qwen2.5-0.5B)", _count(model.vlm), 1.30, 1.25, "paper counts LoRA; merged ~1.25B"),
        ParamRow("Trajectory predictor + action decoder", heads, 0.07, 0.07),
        ParamRow(
            "Linear projections + state embedding",
            projections,
            0.01,
            0.01,
            "depth-tap MLPs, h_l/h_v projections, state",
        ),
    ]
    total = _count(model)
    if total != sum(r.params for r in rows):
        raise AssertionError("parameter rows do not partition the model: a new submodule is not counted")
    rows.append(ParamRow("Total", total, 1.73, 1.68, "paper total includes 0.05B of LoRA"))
    return rows


def format_breakdown(rows: list[ParamRow]) -> str:
    """A fixed-width table: ours, the paper's, the figure compared against, and the ratio."""
    lines = [f"{'component':40s} {'ours (B)':>9s} {'paper (B)':>9s} {'vs (B)':>7s} {'ratio':>6s}  note"]
    for r in rows:
        lines.append(f"{r.name:40s} {r.params / 1e9:9.3f} {r.paper_b:9.2f} {r.compare_b:7.2f} {r.ratio:6.2f}  {r.note}")
    return "\n".join(lines)
