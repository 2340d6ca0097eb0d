"""``oasis-ckpt import``: an OASIS checkpoint assembled from upstream weights (Prismatic VLM, DA3METRIC-LARGE).

Key maps from either published Prismatic layout and DA3 to OASIS names, strict source reports, the native
``.pt`` read with ``weights_only=True`` (the only pickle read anywhere), and peft LoRA merging.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import nn

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.format import _read_tensors, _write_checkpoint
from oasis_server.checkpoint.header import file_sha256, read_header
from oasis_server.checkpoint.metadata import _encode_metadata, _parse_metadata, default_action_space
from oasis_server.checkpoint.nominal_cameras import default_cameras
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.random_init import build_random_model
from oasis_server.checkpoint.tensors import _expected_tensors, _few, build_empty_model, storable_state_dict
from oasis_server.model.config import IMAGENET_MEAN, IMAGENET_STD, OasisConfig

# OASIS prefixes that upstream weights fill; everything else (projections, predictor, decoder) is a "head".
VLM_PREFIXES = ("vlm.featurizer.", "vlm.fused_featurizer.", "vlm.projector.", "vlm.llm.")
DA3_PREFIXES = ("depth.backbone.", "depth.head.")
UPSTREAM_PREFIXES = VLM_PREFIXES + DA3_PREFIXES

# Upstream tensors OASIS deliberately has no place for (named, so nothing else can slip through).
_UNUSED_UPSTREAM = re.compile(
    r"^(language_model\.lm_head\.weight"  # tied to embed_tokens in Qwen2.5-0.5B; OASIS runs Qwen2Model only
    r"|llm\.lm_head\.weight"  # the same in the native layout
    r"|action_queries\.weight)$"  # VLA-Adapter's learned queries, not part of OASIS
)


@dataclass
class SourceReport:
    """What one upstream source contributed; ``missing`` / ``unexpected`` must end up empty."""

    source: str
    mapped: int = 0
    ignored: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)

    def raise_on_problems(self) -> None:
        problems = []
        if self.unexpected:
            problems.append(f"{len(self.unexpected)} unexpected keys: {_few(self.unexpected)}")
        if self.missing:
            problems.append(f"{len(self.missing)} missing OASIS tensors: {_few(self.missing)}")
        if problems:
            raise CheckpointError(f"{self.source}: " + "; ".join(problems))


@dataclass
class ImportReport:
    """The outcome of :func:`import_upstream` (returned only when every source mapped cleanly)."""

    out: Path
    sources: list[SourceReport]
    heads: str  # "random-init (seed N)" or the heads checkpoint's file name
    lora_merged: int = 0

    @property
    def missing(self) -> list[str]:
        return [name for s in self.sources for name in s.missing]

    @property
    def unexpected(self) -> list[str]:
        return [name for s in self.sources for name in s.unexpected]

    def summary(self) -> str:
        lines = [f"wrote {self.out}"]
        for s in self.sources:
            ignored = f", ignored {len(s.ignored)} unused ({_few(s.ignored, 3)})" if s.ignored else ""
            lines.append(f"  {s.source}: {s.mapped} tensors{ignored}")
        if self.lora_merged:
            lines.append(f"  LoRA merged into {self.lora_merged} weights")
        lines.append(f"  heads: {self.heads}")
        return "\n".join(lines)


def _strip(key: str, prefix: str) -> str | None:
    return key[len(prefix) :] if key.startswith(prefix) else None


def map_prismatic_key(key: str) -> str | None:
    """OASIS name of a Prismatic VLM key in either published layout; None when it is not a VLM weight.

    HF/OpenVLA: ``vision_backbone.{featurizer,fused_featurizer}.*``, ``projector.fc{1,2,3}.*``,
    ``language_model.model.*``. Native: ``vision_backbone.{dino,siglip}_featurizer.*``,
    ``projector.{0,2,4}.*`` (also ``projector.projector.N``), ``llm.model.*`` / ``llm_backbone.llm.model.*``.
    """
    towers = {
        "vision_backbone.featurizer.": "vlm.featurizer.",
        "vision_backbone.fused_featurizer.": "vlm.fused_featurizer.",
        "vision_backbone.dino_featurizer.": "vlm.featurizer.",
        "vision_backbone.siglip_featurizer.": "vlm.fused_featurizer.",
    }
    for prefix, target in towers.items():
        if (rest := _strip(key, prefix)) is not None:
            # Old transformers renamed every parameter containing "gamma" on save; timm calls it gamma.
            return target + re.sub(r"\.(ls[12])\.scale_factor$", r".\1.gamma", rest)
    if match := re.match(r"^projector\.(?:projector\.)?([024])\.(weight|bias)$", key):
        return f"vlm.projector.fc{int(match[1]) // 2 + 1}.{match[2]}"
    if match := re.match(r"^projector\.(fc[123]\.(?:weight|bias))$", key):
        return f"vlm.projector.{match[1]}"
    for prefix in ("language_model.model.", "llm.model.", "llm_backbone.llm.model."):
        if (rest := _strip(key, prefix)) is not None:
            return "vlm.llm." + rest
    return None


def map_da3_key(key: str) -> str | None:
    """OASIS name of a DA3METRIC-LARGE key (``model.backbone.pretrained.*`` / ``model.head.*``)."""
    if (rest := _strip(key, "model.backbone.pretrained.")) is not None:
        return "depth.backbone." + rest
    if (rest := _strip(key, "model.head.")) is not None:
        return "depth.head." + rest
    return None


def _map_source(
    source: str,
    tensors: Mapping[str, torch.Tensor],
    mapper: Callable[[str], str | None],
    covers: tuple[str, ...],
    expected: Mapping[str, Any],
    out: dict[str, torch.Tensor],
) -> SourceReport:
    """Rename ``tensors`` into ``out``; report unknown keys and the expected tensors under ``covers`` left out."""
    report = SourceReport(source)
    for key, tensor in tensors.items():
        if _UNUSED_UPSTREAM.match(key):
            report.ignored.append(key)
            continue
        name = mapper(key)
        if name is None or name not in expected or not name.startswith(covers):
            report.unexpected.append(key if name is None else f"{key} (-> {name})")
            continue
        out[name] = tensor
        report.mapped += 1
    report.missing = [n for n in expected if n.startswith(covers) and n not in out]
    return report


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no such file: {path}")
    return path


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(_require_file(path, what).read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path} is not valid JSON: {exc}") from None


def _load_safetensors(path: Path, what: str) -> dict[str, torch.Tensor]:
    read_header(_require_file(path, what))  # a clear message for a bad file before the library's own
    return safetensors.torch.load_file(path)


def _load_weights_only_pt(path: Path) -> dict[str, torch.Tensor]:
    """A native Prismatic ``.pt``: ``{"model": {"projector": {...}, "llm_backbone": {...}, ...}}``, flattened.

    Sub-dict keys are relative to their module (``projector.0.weight`` inside ``projector``); a vision
    backbone, present only when it was trained, becomes ``vision_backbone.<key>``.
    """
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError... for bad files
        raise CheckpointError(f"{path} is not a loadable weights-only torch checkpoint: {exc}") from None
    modules = blob.get("model") if isinstance(blob, dict) else None
    if not isinstance(modules, dict):
        raise CheckpointError(f"{path}: expected {{'model': {{module: state_dict}}}} (native Prismatic layout)")
    flat: dict[str, torch.Tensor] = {}
    for module, state in modules.items():
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: model[{module!r}] is not a state dict")
        for key, tensor in state.items():
            if not isinstance(tensor, torch.Tensor):
                raise CheckpointError(f"{path}: model[{module!r}][{key!r}] is not a tensor")
            flat[f"vision_backbone.{key}" if module == "vision_backbone" else key] = tensor
    return flat


def _load_timm_tower(path: Path, tower: nn.Module) -> dict[str, torch.Tensor]:
    """A timm ``.safetensors`` for one tower, converted for the built tower (pos_embed resampled to its grid)."""
    from timm.models.vision_transformer import checkpoint_filter_fn

    return checkpoint_filter_fn(_load_safetensors(path, "timm tower weights"), tower)


def _find_native_checkpoint(vlm_dir: Path) -> Path | None:
    """``checkpoints/latest-checkpoint.pt``, or the only ``.pt`` there (VLA-Adapter names it by step)."""
    folder = vlm_dir / "checkpoints"
    if not folder.is_dir():
        return None
    latest = folder / "latest-checkpoint.pt"
    if latest.is_file():
        return latest
    candidates = sorted(folder.glob("*.pt"))
    if len(candidates) > 1:
        raise CheckpointError(f"{folder} holds {len(candidates)} .pt files and no latest-checkpoint.pt: which one?")
    return candidates[0] if candidates else None


@dataclass
class _PrismaticVLM:
    """A Prismatic VLM directory, read: upstream-named tensors plus what the config and metadata need."""

    layout: str  # "hf" or "prismatic"
    tensors: dict[str, torch.Tensor]
    tower_normalization: dict[str, dict[str, list[float]]]  # config section -> {mean, std}
    tokenizer_json: str
    provenance: dict[str, Any]


def _read_prismatic(
    vlm_dir: Path,
    towers: tuple[nn.Module, nn.Module],
    *,
    dino: Path | None,
    siglip: Path | None,
    tokenizer: Path | None,
) -> _PrismaticVLM:
    """Read either published layout of ``prism-qwen25-extra-dinosiglip-224px+0_5b`` (REFERENCE §1.3)."""
    upstream_config = _read_json(vlm_dir / "config.json", "Prismatic config.json")
    tokenizer_path = tokenizer or vlm_dir / "tokenizer.json"
    tokenizer_json = _require_file(tokenizer_path, "tokenizer.json (pass --tokenizer)").read_text()
    provenance: dict[str, Any] = {
        "upstream_config": {
            k: upstream_config[k]
            for k in ("model", "timm_model_ids", "llm_backbone_id", "arch_specifier")
            if k in upstream_config
        }
    }
    native_pt = _find_native_checkpoint(vlm_dir)
    if native_pt is None:
        weights = vlm_dir / "model.safetensors"
        if dino or siglip:
            raise CheckpointError(f"{vlm_dir} is an HF-layout VLM with its own vision weights: drop --dino/--siglip")
        tensors = _load_safetensors(weights, "Prismatic HF-layout model.safetensors")
        processor = _read_json(vlm_dir / "preprocessor_config.json", "Prismatic preprocessor_config.json")
        try:
            # The processor re-applies these (bf16-rounded) values after init, so they are what the VLM saw.
            dino_norm, siglip_norm = processor["tvf_normalize_params"]
            normalization = {
                "featurizer": {"mean": list(dino_norm["mean"]), "std": list(dino_norm["std"])},
                "fused_featurizer": {"mean": list(siglip_norm["mean"]), "std": list(siglip_norm["std"])},
            }
        except (KeyError, ValueError, TypeError):
            raise CheckpointError(
                f"{vlm_dir / 'preprocessor_config.json'}: tvf_normalize_params must hold two {{mean, std}} entries"
            ) from None
        provenance.update(layout="hf", file=weights.name, sha256=file_sha256(weights))
        return _PrismaticVLM("hf", tensors, normalization, tokenizer_json, provenance)

    tensors = _load_weights_only_pt(native_pt)
    provenance.update(layout="prismatic", file=native_pt.name, sha256=file_sha256(native_pt))
    has_towers = any(k.startswith("vision_backbone.") for k in tensors)
    if has_towers and (dino or siglip):
        raise CheckpointError(f"{native_pt} already holds vision weights: drop --dino/--siglip")
    if not has_towers:
        if not (dino and siglip):
            raise CheckpointError(f"{native_pt} holds no vision weights: pass --dino and --siglip (timm files)")
        for tag, tower_file, tower in (("dino_featurizer", dino, towers[0]), ("siglip_featurizer", siglip, towers[1])):
            tensors.update({f"vision_backbone.{tag}.{k}": v for k, v in _load_timm_tower(tower_file, tower).items()})
            provenance[tag] = {"file": tower_file.name, "sha256": file_sha256(tower_file)}
    # Native Prismatic normalises DINO inputs with timm's exact ImageNet statistics.
    normalization = {"featurizer": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}}
    return _PrismaticVLM("prismatic", tensors, normalization, tokenizer_json, provenance)


def _merge_lora(
    adapter_dir: Path, tensors: dict[str, torch.Tensor], mapper: Callable[[str], str | None]
) -> tuple[int, dict[str, Any]]:
    """Merge a peft LoRA adapter (``adapter_config.json`` + ``adapter_model.safetensors``) into ``tensors``.

    W += (alpha / r) * B @ A for every adapted linear layer; module paths are mapped like the base weights.
    """
    adapter_config = _read_json(adapter_dir / "adapter_config.json", "LoRA adapter_config.json")
    if adapter_config.get("rank_pattern") or adapter_config.get("alpha_pattern"):
        raise CheckpointError(f"{adapter_dir}: per-module LoRA ranks (rank_pattern/alpha_pattern) are not supported")
    rank, alpha = int(adapter_config["r"]), float(adapter_config["lora_alpha"])
    scale = alpha / math.sqrt(rank) if adapter_config.get("use_rslora") else alpha / rank
    weights_path = adapter_dir / "adapter_model.safetensors"
    factors: dict[str, dict[str, torch.Tensor]] = {}
    for key, tensor in _load_safetensors(weights_path, "LoRA adapter_model.safetensors").items():
        match = re.match(r"^(?:base_model\.model\.)?(.+)\.lora_([AB])(?:\.[^.]+)?\.weight$", key)
        if match is None:
            raise CheckpointError(f"{weights_path}: {key!r} is not a LoRA A/B weight")
        factors.setdefault(match[1], {})[match[2]] = tensor
    for module_path, pair in factors.items():
        if set(pair) != {"A", "B"}:
            raise CheckpointError(f"{weights_path}: {module_path!r} has lora_{''.join(pair)} without its pair")
        target = mapper(module_path + ".weight")
        if target is None or target not in tensors:
            raise CheckpointError(f"{weights_path}: LoRA targets {module_path!r}, which has no base weight")
        base = tensors[target]
        delta = scale * (pair["B"].float() @ pair["A"].float())
        if delta.shape != base.shape:
            raise CheckpointError(
                f"{weights_path}: LoRA for {module_path!r} gives {list(delta.shape)}, the weight is {list(base.shape)}"
            )
        tensors[target] = (base.float() + delta).to(base.dtype)
    return len(factors), {"r": rank, "alpha": alpha, "modules": len(factors), "sha256": file_sha256(weights_path)}


def import_upstream(
    config_path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    vlm: str | os.PathLike[str],
    da3: str | os.PathLike[str],
    dino: str | os.PathLike[str] | None = None,
    siglip: str | os.PathLike[str] | None = None,
    tokenizer: str | os.PathLike[str] | None = None,
    lora: str | os.PathLike[str] | None = None,
    heads: str | os.PathLike[str] | None = None,
    stats: str | os.PathLike[str] | None = None,
    dataset: str | None = None,
    seed: int = 0,
) -> ImportReport:
    """Assemble an OASIS checkpoint from local upstream files, strictly (any unknown or missing key fails).

    ``vlm`` is a Prismatic directory, HF/OpenVLA layout (``model.safetensors`` + ``preprocessor_config.json``
    + ``tokenizer.json``) or native (``checkpoints/latest-checkpoint.pt``; then ``dino`` and ``siglip`` name
    timm ``.safetensors`` files for the towers, and ``tokenizer`` a ``tokenizer.json``). ``da3`` is a
    DA3METRIC-LARGE directory or its ``model.safetensors``. ``lora`` names a peft adapter directory to merge.
    Heads come from ``heads`` (an OASIS checkpoint, whose normalisation, action space and cameras are kept
    too) or are random-initialised from ``seed``. ``stats`` (``dataset_statistics.json``) sets normalisation.
    """
    config = OasisConfig.from_yaml(config_path)
    # Fail on absent inputs before building the model (seconds and gigabytes at full size).
    if not Path(vlm).is_dir():
        raise FileNotFoundError(f"Prismatic VLM directory: no such directory: {vlm}")
    da3_path = Path(da3) / "model.safetensors" if Path(da3).is_dir() else Path(da3)
    _require_file(da3_path, "DA3METRIC-LARGE model.safetensors")
    template = build_random_model(config, seed) if heads is None else build_empty_model(config)
    expected = _expected_tensors(template)
    assembled: dict[str, torch.Tensor] = {}

    prismatic = _read_prismatic(
        Path(vlm),
        (template.vlm.featurizer, template.vlm.fused_featurizer),
        dino=Path(dino) if dino else None,
        siglip=Path(siglip) if siglip else None,
        tokenizer=Path(tokenizer) if tokenizer else None,
    )
    label = f"VLM ({prismatic.layout} layout, {Path(vlm).name})"
    sources = [_map_source(label, prismatic.tensors, map_prismatic_key, VLM_PREFIXES, expected, assembled)]
    provenance: dict[str, Any] = {"kind": "upstream-import", "vlm": prismatic.provenance}
    da3_tensors = _load_safetensors(da3_path, "DA3METRIC-LARGE model.safetensors")
    sources.append(_map_source(f"DA3 ({da3_path.name})", da3_tensors, map_da3_key, DA3_PREFIXES, expected, assembled))
    provenance["da3"] = {"file": da3_path.name, "sha256": file_sha256(da3_path)}
    for report in sources:
        report.raise_on_problems()
    lora_merged = 0
    if lora is not None:
        lora_merged, provenance["lora"] = _merge_lora(Path(lora), assembled, map_prismatic_key)

    head_names = [n for n in expected if not n.startswith(UPSTREAM_PREFIXES)]
    if heads is None:
        random_state = storable_state_dict(template)
        assembled.update({n: random_state[n] for n in head_names})
        heads_label = f"random-init (seed {seed})"
        provenance["heads"] = {"kind": "random-init", "seed": seed}
        normalization = Normalization.identity(config.heads.action_dim, config.heads.state_dim)
        action_space, cameras = default_action_space(), default_cameras(config)
    else:
        heads_path = Path(heads)
        heads_header = read_header(heads_path)
        heads_meta = _parse_metadata(heads_header.metadata, str(heads_path))
        absent = [n for n in head_names if n not in heads_header.tensors]
        if absent:
            raise CheckpointError(f"{heads_path} lacks {len(absent)} head tensors: {_few(absent)}")
        assembled.update(_read_tensors(heads_path, names=set(head_names)))
        heads_label = heads_path.name
        provenance["heads"] = {"file": heads_path.name, "sha256": file_sha256(heads_path), "train": heads_meta.train}
        normalization, action_space, cameras = heads_meta.normalization, heads_meta.action_space, heads_meta.cameras
    if stats is not None:
        normalization = Normalization.from_stats(_read_json(Path(stats), "dataset statistics"), dataset)
        provenance["stats"] = {"file": Path(stats).name, "dataset": dataset}

    config_dict = config.to_dict()
    for section, values in prismatic.tower_normalization.items():
        config_dict[section].update(values)
    metadata = _encode_metadata(
        OasisConfig.from_dict(config_dict),
        tokenizer_json=prismatic.tokenizer_json,
        normalization=normalization,
        action_space=action_space,
        cameras=cameras,
        train=provenance,
    )
    out_path = _write_checkpoint(out, assembled, metadata)
    return ImportReport(out=out_path, sources=sources, heads=heads_label, lora_merged=lora_merged)
