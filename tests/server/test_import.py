"""Upstream import: tiny weights written in EXACTLY the published key layouts go through the real loader.

A tiny OASIS's state dict is renamed into the Prismatic HF/OpenVLA layout, the native Prismatic layout
(``.pt`` + timm tower files) and the DA3METRIC-LARGE layout; importing them must give back the same tensors.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import safetensors.torch
import torch
from timm.layers import resample_abs_pos_embed

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.format import load_checkpoint
from oasis_server.checkpoint.inspect import inspect_checkpoint
from oasis_server.checkpoint.random_init import build_random_model, init_checkpoint
from oasis_server.checkpoint.tensors import build_empty_model
from oasis_server.checkpoint.upstream import (
    DA3_PREFIXES,
    UPSTREAM_PREFIXES,
    VLM_PREFIXES,
    import_upstream,
    map_da3_key,
    map_prismatic_key,
)
from oasis_server.model.config import IMAGENET_MEAN, IMAGENET_STD, OasisConfig
from oasis_server.tokenizer import build_byte_tokenizer

TINY_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "model" / "oasis-tiny.yaml"
DINO_BF16 = {"mean": [0.484375, 0.455078125, 0.40625], "std": [0.228515625, 0.2236328125, 0.224609375]}


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> dict[str, torch.Tensor]:
    """The tiny model every upstream file is cut from (seed 11, unlike the import's default heads seed)."""
    return build_random_model(OasisConfig.from_yaml(TINY_CONFIG), seed=11).state_dict()


@pytest.fixture(scope="module")
def heads_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return init_checkpoint(TINY_CONFIG, tmp_path_factory.mktemp("heads") / "heads.safetensors", seed=11)


def part(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v.clone() for k, v in state.items() if k.startswith(prefix)}


def hf_vlm_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """OASIS VLM tensors under the HF/OpenVLA names (LayerScale saved as scale_factor, lm_head tied)."""
    out: dict[str, torch.Tensor] = {}
    for key, value in part(state, "vlm.featurizer.").items():
        out["vision_backbone.featurizer." + re.sub(r"\.gamma$", ".scale_factor", key)] = value
    for key, value in part(state, "vlm.fused_featurizer.").items():
        out["vision_backbone.fused_featurizer." + key] = value
    for key, value in part(state, "vlm.projector.").items():
        out["projector." + key] = value
    for key, value in part(state, "vlm.llm.").items():
        out["language_model.model." + key] = value
    out["language_model.lm_head.weight"] = state["vlm.llm.embed_tokens.weight"].clone()
    return out


def write_hf_vlm(folder: Path, state: dict[str, torch.Tensor], extra: dict[str, torch.Tensor] | None = None) -> Path:
    folder.mkdir(parents=True)
    safetensors.torch.save_file({**hf_vlm_keys(state), **(extra or {})}, folder / "model.safetensors")
    (folder / "config.json").write_text(
        json.dumps(
            {
                "model_type": "openvla",
                "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224.webli"],
                "llm_backbone_id": "qwen25-0_5b-extra",
                "arch_specifier": "no-align+fused-gelu-mlp",
            }
        )
    )
    (folder / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "PrismaticImageProcessor",
                "tvf_normalize_params": [
                    {"inplace": False, **DINO_BF16},
                    {"inplace": False, "mean": [0.5] * 3, "std": [0.5] * 3},
                ],
            }
        )
    )
    (folder / "tokenizer.json").write_text(build_byte_tokenizer().to_str())
    return folder


def write_native_vlm(folder: Path, state: dict[str, torch.Tensor]) -> Path:
    """``checkpoints/latest-checkpoint.pt`` = {"model": {"projector": ..., "llm_backbone": ...}}, no vision."""
    (folder / "checkpoints").mkdir(parents=True)
    projector = {
        f"projector.{index}.{kind}": state[f"vlm.projector.fc{index // 2 + 1}.{kind}"].clone()
        for index in (0, 2, 4)
        for kind in ("weight", "bias")
    }
    llm = {"llm.model." + k: v for k, v in part(state, "vlm.llm.").items()}
    llm["llm.lm_head.weight"] = state["vlm.llm.embed_tokens.weight"].clone()
    pt = folder / "checkpoints" / "latest-checkpoint.pt"
    torch.save({"model": {"projector": projector, "llm_backbone": llm}}, pt)
    model_ids = {
        "model_id": "prism-qwen25-extra-dinosiglip-224px+0_5b",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }
    (folder / "config.json").write_text(json.dumps({"model": model_ids}))
    return folder


def write_timm_towers(folder: Path, state: dict[str, torch.Tensor]) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    dino, siglip = folder / "dinov2.safetensors", folder / "siglip.safetensors"
    safetensors.torch.save_file(part(state, "vlm.featurizer."), dino)
    safetensors.torch.save_file(part(state, "vlm.fused_featurizer."), siglip)
    return dino, siglip


def write_da3(folder: Path, state: dict[str, torch.Tensor], drop: str | None = None) -> Path:
    folder.mkdir(parents=True)
    tensors = {"model.backbone.pretrained." + k: v for k, v in part(state, "depth.backbone.").items()}
    tensors.update({"model.head." + k: v for k, v in part(state, "depth.head.").items()})
    tensors.pop(drop, None)
    safetensors.torch.save_file(tensors, folder / "model.safetensors")
    (folder / "config.json").write_text(json.dumps({"model_name": "da3metric-large"}))
    return folder


def assert_same_weights(path: Path, expected: dict[str, torch.Tensor]) -> None:
    loaded = load_checkpoint(path)
    got = loaded.model.state_dict()
    assert got.keys() == expected.keys()
    different = [name for name, tensor in expected.items() if not torch.equal(got[name], tensor)]
    assert not different, different[:5]


def test_hf_layout_round_trip(tmp_path: Path, source: dict[str, torch.Tensor], heads_ckpt: Path) -> None:
    vlm = write_hf_vlm(tmp_path / "prism-hf", source)
    da3 = write_da3(tmp_path / "DA3METRIC-LARGE", source)
    report = import_upstream(TINY_CONFIG, tmp_path / "out.safetensors", vlm=vlm, da3=da3, heads=heads_ckpt)

    assert report.missing == [] and report.unexpected == []
    vlm_report, da3_report = report.sources
    assert vlm_report.ignored == ["language_model.lm_head.weight"]
    assert vlm_report.mapped == sum(k.startswith("vlm.") for k in source)
    assert da3_report.mapped == sum(k.startswith("depth.") for k in source) and da3_report.ignored == []
    assert_same_weights(report.out, source)

    info = inspect_checkpoint(report.out)
    assert info["train"]["kind"] == "upstream-import"
    assert info["train"]["vlm"]["layout"] == "hf"
    assert info["train"]["heads"]["file"] == heads_ckpt.name
    loaded = load_checkpoint(report.out)
    assert loaded.config.featurizer.mean == DINO_BF16["mean"] and loaded.config.featurizer.std == DINO_BF16["std"]
    assert "heads.safetensors" in report.summary()


def test_native_layout_round_trip(tmp_path: Path, source: dict[str, torch.Tensor], heads_ckpt: Path) -> None:
    vlm = write_native_vlm(tmp_path / "prism-native", source)
    dino, siglip = write_timm_towers(tmp_path / "timm", source)
    tokenizer = tmp_path / "tokenizer.json"
    tokenizer.write_text(build_byte_tokenizer().to_str())
    report = import_upstream(
        TINY_CONFIG,
        tmp_path / "out.safetensors",
        vlm=vlm,
        dino=dino,
        siglip=siglip,
        tokenizer=tokenizer,
        da3=write_da3(tmp_path / "da3", source) / "model.safetensors",
        heads=heads_ckpt,
    )
    assert report.missing == [] and report.unexpected == []
    assert report.sources[0].ignored == ["llm.lm_head.weight"]
    assert_same_weights(report.out, source)
    loaded = load_checkpoint(report.out)
    assert loaded.train["vlm"]["layout"] == "prismatic"
    assert loaded.train["vlm"]["dino_featurizer"]["file"] == dino.name
    assert loaded.train["vlm"]["siglip_featurizer"]["file"] == siglip.name
    # Native Prismatic normalises with timm's exact ImageNet statistics, not the HF processor's bf16 ones.
    assert loaded.config.featurizer.mean == list(IMAGENET_MEAN) and loaded.config.featurizer.std == list(IMAGENET_STD)


def test_native_dino_pos_embed_is_resampled_to_the_model_grid(
    tmp_path: Path, source: dict[str, torch.Tensor], heads_ckpt: Path
) -> None:
    # timm's DINOv2 weights are stored at 518 px; here: the tiny tower's pos_embed at twice its grid.
    config = OasisConfig.from_yaml(TINY_CONFIG)
    grid = config.image_size // config.featurizer.patch_size
    big = torch.randn(1, (2 * grid) ** 2, config.featurizer.embed_dim, generator=torch.Generator().manual_seed(0))
    dino, siglip = write_timm_towers(tmp_path / "timm", source)
    tensors = safetensors.torch.load_file(dino)
    tensors["pos_embed"] = big
    safetensors.torch.save_file(tensors, dino)
    tokenizer = tmp_path / "tokenizer.json"
    tokenizer.write_text(build_byte_tokenizer().to_str())
    report = import_upstream(
        TINY_CONFIG,
        tmp_path / "out.safetensors",
        vlm=write_native_vlm(tmp_path / "vlm", source),
        dino=dino,
        siglip=siglip,
        tokenizer=tokenizer,
        da3=write_da3(tmp_path / "da3", source),
        heads=heads_ckpt,
    )
    got = safetensors.torch.load_file(report.out)["vlm.featurizer.pos_embed"]
    want = resample_abs_pos_embed(big, new_size=(grid, grid), num_prefix_tokens=0)  # no_embed_class tower
    assert got.shape == source["vlm.featurizer.pos_embed"].shape
    torch.testing.assert_close(got, want)


def test_lora_adapter_is_merged(tmp_path: Path, source: dict[str, torch.Tensor], heads_ckpt: Path) -> None:
    rank, alpha = 4, 8.0
    generator = torch.Generator().manual_seed(1)
    targets = {
        "language_model.model.layers.0.self_attn.q_proj": "vlm.llm.layers.0.self_attn.q_proj.weight",
        "vision_backbone.featurizer.blocks.1.attn.qkv": "vlm.featurizer.blocks.1.attn.qkv.weight",
    }
    adapter: dict[str, torch.Tensor] = {}
    expected = dict(source)
    for module_path, oasis_name in targets.items():
        out_dim, in_dim = source[oasis_name].shape
        a = torch.randn(rank, in_dim, generator=generator)
        b = torch.randn(out_dim, rank, generator=generator)
        adapter[f"base_model.model.{module_path}.lora_A.weight"] = a
        adapter[f"base_model.model.{module_path}.lora_B.weight"] = b
        expected[oasis_name] = source[oasis_name] + (alpha / rank) * (b @ a)
    lora_dir = tmp_path / "lora_adapter"
    lora_dir.mkdir()
    safetensors.torch.save_file(adapter, lora_dir / "adapter_model.safetensors")
    (lora_dir / "adapter_config.json").write_text(json.dumps({"r": rank, "lora_alpha": alpha, "peft_type": "LORA"}))

    report = import_upstream(
        TINY_CONFIG,
        tmp_path / "out.safetensors",
        vlm=write_hf_vlm(tmp_path / "vlm", source),
        da3=write_da3(tmp_path / "da3", source),
        heads=heads_ckpt,
        lora=lora_dir,
    )
    assert report.lora_merged == 2
    merged = safetensors.torch.load_file(report.out)
    for oasis_name in targets.values():
        torch.testing.assert_close(merged[oasis_name], expected[oasis_name])
        assert not torch.equal(merged[oasis_name], source[oasis_name])


def test_random_heads_are_deterministic_per_seed(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    report = import_upstream(
        TINY_CONFIG,
        tmp_path / "out.safetensors",
        vlm=write_hf_vlm(tmp_path / "vlm", source),
        da3=write_da3(tmp_path / "da3", source),
        seed=5,
    )
    fresh = build_random_model(OasisConfig.from_yaml(TINY_CONFIG), seed=5).state_dict()
    imported = safetensors.torch.load_file(report.out)
    heads = [n for n in source if not n.startswith(UPSTREAM_PREFIXES)]
    assert heads and {n.split(".")[0] for n in heads} >= {"predictor", "decoder", "depth_proj"}
    for name in heads:
        assert torch.equal(imported[name], fresh[name]), name
    for name in source:
        if name.startswith(UPSTREAM_PREFIXES):
            assert torch.equal(imported[name], source[name]), name
    assert report.heads == "random-init (seed 5)"


def test_unknown_upstream_key_fails_and_is_named(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    typo = "language_model.model.layers.0.mlp.gate.weight"
    vlm = write_hf_vlm(tmp_path / "vlm", source, extra={typo: torch.zeros(2, 2)})
    out = tmp_path / "out.safetensors"
    with pytest.raises(CheckpointError, match=r"1 unexpected keys: " + re.escape(typo)):
        import_upstream(TINY_CONFIG, out, vlm=vlm, da3=write_da3(tmp_path / "da3", source))
    assert not out.exists()


def test_missing_upstream_key_fails_and_is_named(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    da3 = write_da3(tmp_path / "da3", source, drop="model.head.scratch.output_conv1.weight")
    vlm = write_hf_vlm(tmp_path / "vlm", source)
    with pytest.raises(CheckpointError, match=r"DA3 .*1 missing OASIS tensors: depth\.head\.scratch\.output_conv1\."):
        import_upstream(TINY_CONFIG, tmp_path / "o.safetensors", vlm=vlm, da3=da3)


def test_misshaped_upstream_tensor_fails_naming_it(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    wrong = dict(source)
    wrong["vlm.projector.fc3.bias"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=r"'vlm\.projector\.fc3\.bias' has shape \[3\] in the file"):
        import_upstream(
            TINY_CONFIG,
            tmp_path / "o.safetensors",
            vlm=write_hf_vlm(tmp_path / "vlm", wrong),
            da3=write_da3(tmp_path / "da3", source),
        )


class NotATensor:
    """Anything a weights-only unpickler must refuse."""


def test_native_pt_is_read_weights_only(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    vlm = write_native_vlm(tmp_path / "vlm", source)
    pt = vlm / "checkpoints" / "latest-checkpoint.pt"
    torch.save({"model": {"projector": {}}, "extra": NotATensor()}, pt)
    dino, siglip = write_timm_towers(tmp_path / "timm", source)
    tokenizer = tmp_path / "tokenizer.json"
    tokenizer.write_text(build_byte_tokenizer().to_str())
    with pytest.raises(CheckpointError, match="not a loadable weights-only torch checkpoint"):
        import_upstream(
            TINY_CONFIG,
            tmp_path / "o.safetensors",
            vlm=vlm,
            dino=dino,
            siglip=siglip,
            tokenizer=tokenizer,
            da3=write_da3(tmp_path / "da3", source),
        )


def test_native_layout_without_tower_files_says_what_to_pass(tmp_path: Path, source: dict[str, torch.Tensor]) -> None:
    tokenizer = tmp_path / "tokenizer.json"
    tokenizer.write_text(build_byte_tokenizer().to_str())
    with pytest.raises(CheckpointError, match="pass --dino and --siglip"):
        import_upstream(
            TINY_CONFIG,
            tmp_path / "o.safetensors",
            vlm=write_native_vlm(tmp_path / "vlm", source),
            tokenizer=tokenizer,
            da3=write_da3(tmp_path / "da3", source),
        )


def published_prismatic_hf_keys(dino_blocks: int, siglip_blocks: int, llm_layers: int) -> list[str]:
    """Key names of the HF/OpenVLA ``model.safetensors``, written out from the published layout (REFERENCE §1.3)."""
    wb = ("weight", "bias")
    dino = ["cls_token", "reg_token", "pos_embed", *(f"patch_embed.proj.{p}" for p in wb), "norm.weight", "norm.bias"]
    siglip = ["pos_embed", *(f"patch_embed.proj.{p}" for p in wb), "norm.weight", "norm.bias", "attn_pool.latent"]
    siglip += [f"attn_pool.{m}.{p}" for m in ("q", "kv", "proj", "norm", "mlp.fc1", "mlp.fc2") for p in wb]
    linear = ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2")
    dino += [f"blocks.{n}.{m}.{p}" for n in range(dino_blocks) for m in linear for p in wb]
    dino += [f"blocks.{n}.ls{i}.scale_factor" for n in range(dino_blocks) for i in (1, 2)]
    siglip += [f"blocks.{n}.{m}.{p}" for n in range(siglip_blocks) for m in linear for p in wb]
    llm = ["embed_tokens.weight", "norm.weight"]
    for n in range(llm_layers):
        llm += [f"layers.{n}.self_attn.{m}_proj.{p}" for m in "qkv" for p in wb]
        llm += [f"layers.{n}.{m}.weight" for m in ("self_attn.o_proj", "input_layernorm", "post_attention_layernorm")]
        llm += [f"layers.{n}.mlp.{m}_proj.weight" for m in ("gate", "up", "down")]
    return [
        *(f"vision_backbone.featurizer.{k}" for k in dino),
        *(f"vision_backbone.fused_featurizer.{k}" for k in siglip),
        *(f"projector.fc{i}.{p}" for i in (1, 2, 3) for p in wb),
        *(f"language_model.model.{k}" for k in llm),
    ]


def published_da3_keys(blocks: int) -> list[str]:
    """Key names of DA3METRIC-LARGE's ``model.safetensors`` (REFERENCE §3: 406 tensors at full size)."""
    wb = ("weight", "bias")
    backbone = ["cls_token", "pos_embed", *(f"patch_embed.proj.{p}" for p in wb), "norm.weight", "norm.bias"]
    layers = ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2")
    backbone += [f"blocks.{n}.{m}.{p}" for n in range(blocks) for m in layers for p in wb]
    backbone += [f"blocks.{n}.ls{i}.gamma" for n in range(blocks) for i in (1, 2)]
    head = [f"projects.{i}.{p}" for i in range(4) for p in wb] + [
        f"resize_layers.{i}.{p}" for i in (0, 1, 3) for p in wb
    ]
    head += [f"scratch.layer{i}_rn.weight" for i in range(1, 5)]
    units = [(r, u) for r in (1, 2, 3) for u in (1, 2)] + [(4, 2)]
    head += [f"scratch.refinenet{r}.resConfUnit{u}.conv{c}.{p}" for r, u in units for c in (1, 2) for p in wb]
    head += [f"scratch.refinenet{r}.out_conv.{p}" for r in range(1, 5) for p in wb]
    head += [f"scratch.output_conv1.{p}" for p in wb]
    head += [f"scratch.{o}.{i}.{p}" for o in ("output_conv2", "sky_output_conv2") for i in (0, 2) for p in wb]
    return [*(f"model.backbone.pretrained.{k}" for k in backbone), *(f"model.head.{k}" for k in head)]


def test_published_key_names_map_exactly_onto_oasis_base() -> None:
    """At full size, by name only: every published key has one OASIS place and every upstream part is covered."""
    config = OasisConfig.from_yaml(TINY_CONFIG.with_name("oasis-base.yaml"))
    expected = set(build_empty_model(config).state_dict())
    hf = published_prismatic_hf_keys(
        config.featurizer.depth, config.fused_featurizer.depth, config.llm.num_hidden_layers
    )
    da3 = published_da3_keys(config.depth.depth)
    assert len(da3) == 406
    mapped_vlm = [map_prismatic_key(k) for k in hf]
    mapped_da3 = [map_da3_key(k) for k in da3]
    assert None not in mapped_vlm and None not in mapped_da3
    assert len(set(mapped_vlm)) == len(hf) and len(set(mapped_da3)) == len(da3)  # no two keys collide
    assert set(mapped_vlm) == {k for k in expected if k.startswith(VLM_PREFIXES)}
    assert set(mapped_da3) == {k for k in expected if k.startswith(DA3_PREFIXES)}
