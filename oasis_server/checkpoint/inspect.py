"""``oasis-ckpt inspect``: a checkpoint described from its header alone, as a dictionary and as text."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from oasis_server.checkpoint.header import file_sha256, read_header
from oasis_server.checkpoint.metadata import FORMAT_VERSION, _parse_metadata

# Top-level parts of OASIS, in forward order, with the names people know them by.
MODEL_PARTS = (
    ("film", "instruction FiLM (film)"),
    ("vlm.featurizer", "DINOv2 tower (vlm.featurizer)"),
    ("vlm.fused_featurizer", "SigLIP tower (vlm.fused_featurizer)"),
    ("vlm.projector", "fused projector (vlm.projector)"),
    ("vlm.llm", "Qwen2 LLM (vlm.llm)"),
    ("depth.backbone", "DA3 ViT (depth.backbone)"),
    ("depth.head", "DA3 DPT head (depth.head)"),
    ("depth_proj", "depth projection (depth_proj)"),
    ("lang_proj", "language projection (lang_proj)"),
    ("vis_proj", "visual projection (vis_proj)"),
    ("predictor", "trajectory predictor (predictor)"),
    ("decoder", "action decoder (decoder)"),
)


def _part_of(name: str) -> str:
    for prefix, label in MODEL_PARTS:
        if name == prefix or name.startswith(prefix + "."):
            return label
    return "other"


def inspect_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Describe a checkpoint from its header alone (no model is built, no tensor is read)."""
    path = Path(path)
    header = read_header(path)
    meta = _parse_metadata(header.metadata, str(path))
    parts: dict[str, int] = {}
    dtypes: dict[str, int] = {}
    for name, info in header.tensors.items():
        part = _part_of(name)
        parts[part] = parts.get(part, 0) + info.numel
        dtypes[info.dtype] = dtypes.get(info.dtype, 0) + info.numel
    order = [label for _, label in MODEL_PARTS] + ["other"]
    norm = meta.normalization
    return {
        "path": str(path),
        "file_size": header.file_size,
        "sha256": file_sha256(path),
        "format": FORMAT_VERSION,
        "model": meta.config.name,
        "num_tensors": len(header.tensors),
        "num_params": sum(parts.values()),
        "params_by_part": {label: parts[label] for label in order if label in parts},
        "dtypes": dtypes,
        "cameras": meta.cameras,
        "action_space": meta.action_space,
        "normalization": {
            "action": {
                "q01": norm.action_q01.tolist(),
                "q99": norm.action_q99.tolist(),
                "mask": norm.action_mask.tolist(),
            },
            "state": {"q01": norm.state_q01.tolist(), "q99": norm.state_q99.tolist()},
        },
        "tokenizer_vocab": meta.tokenizer_vocab,
        "train": meta.train,
        "monitor": meta.monitor,
    }


def format_inspection(info: Mapping[str, Any]) -> str:
    """A human-readable report of :func:`inspect_checkpoint`'s dictionary."""

    def vector(values: list[Any]) -> str:
        return "[" + ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in values) + "]"

    lines = [
        f"checkpoint   {info['path']}",
        f"model        {info['model']}  (format {info['format']})",
        f"size         {_human_bytes(info['file_size'])}, {info['num_tensors']} tensors, "
        f"{info['num_params'] / 1e6:.2f}M parameters  "
        + " ".join(f"{dtype}:{count / 1e6:.2f}M" for dtype, count in info["dtypes"].items()),
        f"sha256       {info['sha256']}",
        "parameters by part:",
        *(f"  {label:<40} {count / 1e6:>10.3f}M" for label, count in info["params_by_part"].items()),
    ]
    cams = info["cameras"]
    lines.append(f"cameras      {', '.join(cams['names'])}  (trajectory frame: {cams['trajectory_frame']})")
    for name, pose in cams["extrinsics"].items():
        position = [row[3] for row in pose[:3]]
        lines.append(f"  {name:<12} base_from_camera position {vector(position)} m")
    space = info["action_space"]
    lines.append(
        f"actions      frame={space['frame']} rotation={space['rotation']} "
        f"gripper open={space['gripper']['open']} close={space['gripper']['close']}"
    )
    norm = info["normalization"]
    lines += [
        "normalization:",
        f"  action q01  {vector(norm['action']['q01'])}",
        f"  action q99  {vector(norm['action']['q99'])}",
        f"  action mask {vector(norm['action']['mask'])}",
        f"  state q01   {vector(norm['state']['q01'])}",
        f"  state q99   {vector(norm['state']['q99'])}",
        f"tokenizer    {info['tokenizer_vocab']} token ids",
        f"provenance   {json.dumps(info['train'], sort_keys=True)}",
        _monitor_line(info["monitor"]),
    ]
    return "\n".join(lines)


def _jump(monitor: Mapping[str, Any]) -> str:
    if "jump_above" not in monitor:
        return ""
    return f", jump above {monitor['jump_above']:.4g} (quantile {monitor['jump_quantile']:g} of all frames)"


def _monitor_line(monitor: Mapping[str, Any]) -> str:
    """The consistency monitor's thresholds and where they came from, or that there are none."""
    if not monitor:
        return "monitor      not calibrated (oasis-ckpt calibrate-monitor)"
    return (
        f"monitor      {monitor['signal']}: slow above {monitor['slow_above']:.4g}, hold above "
        f"{monitor['hold_above']:.4g}{_jump(monitor)}  (quantiles {monitor['slow_quantile']:g} / "
        f"{monitor['hold_quantile']:g} of "
        f"{monitor['frames_right']} of {monitor['frames']} frames right within {monitor['right_within_m']:g} m; "
        f"dataset {monitor['dataset']}, episodes {_ranges(monitor['episodes'])})"
    )


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> "0-2,5,7-8"."""
    runs: list[list[int]] = []
    for i in sorted(set(indices)):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs) or "none"


def _human_bytes(size: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{size} B"
        size /= 1024
    raise AssertionError("unreachable")
