"""The single-file checkpoint: save/load round trip, validation errors, inspect."""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import safetensors
import safetensors.torch
import torch
from torch import nn

from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.format import load_checkpoint, save_checkpoint
from oasis_server.checkpoint.inspect import format_inspection, inspect_checkpoint
from oasis_server.checkpoint.metadata import _check_rigid, default_action_space
from oasis_server.checkpoint.nominal_cameras import default_cameras
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.random_init import build_random_model, init_checkpoint
from oasis_server.checkpoint.tensors import _parameters_on_meta, assign_weights, storable_state_dict
from oasis_server.model import oasis as oasis_module
from oasis_server.model.config import OasisConfig
from oasis_server.tokenizer import build_byte_tokenizer, prompt_ids

TINY_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "model" / "oasis-tiny.yaml"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return init_checkpoint(TINY_CONFIG, tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", seed=3)


def read_raw(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safetensors.safe_open(path, framework="pt") as f:
        metadata = f.metadata()
    return safetensors.torch.load_file(path), metadata


def write_raw(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> Path:
    safetensors.torch.save_file(tensors, path, metadata=metadata)
    return path


def with_metadata(src: Path, dst: Path, **changes: str | None) -> Path:
    """Copy ``src`` with metadata keys changed (``None`` deletes); keys given with dots as ``__``."""
    tensors, metadata = read_raw(src)
    for key, value in changes.items():
        key = key.replace("__", ".")
        if value is None:
            metadata.pop(key)
        else:
            metadata[key] = value
    return write_raw(dst, tensors, metadata)


# --- save / load -----------------------------------------------------------------------------------------


def test_round_trip_restores_weights_and_metadata(tiny_ckpt: Path) -> None:
    loaded = load_checkpoint(tiny_ckpt)
    reference = build_random_model(OasisConfig.from_yaml(TINY_CONFIG), seed=3)
    expected = reference.state_dict()
    got = loaded.model.state_dict()
    assert got.keys() == expected.keys()
    for name, tensor in expected.items():
        assert torch.equal(got[name], tensor), name
    assert not loaded.model.training
    assert all(t.device.type == "cpu" for t in [*loaded.model.parameters(), *loaded.model.buffers()])
    assert loaded.sha256 == hashlib.sha256(tiny_ckpt.read_bytes()).hexdigest()
    assert loaded.num_params == sum(p.numel() for p in reference.parameters())
    assert loaded.config.to_dict() == OasisConfig.from_yaml(TINY_CONFIG).to_dict()
    assert loaded.name == loaded.config.name
    assert loaded.train == {"kind": "random-init", "seed": 3}
    assert loaded.action_space == {"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}}
    assert loaded.cameras["names"] == loaded.config.cameras
    assert loaded.cameras["trajectory_frame"] == loaded.config.trajectory_frame
    assert loaded.tokenizer_json == build_byte_tokenizer().to_str()
    np.testing.assert_array_equal(loaded.normalization.action_mask, np.zeros(7, bool))
    assert loaded.path == tiny_ckpt


def test_loaded_model_computes_what_the_saved_one_did(tiny_ckpt: Path) -> None:
    loaded = load_checkpoint(tiny_ckpt)
    config = loaded.config
    reference = build_random_model(config, seed=3)
    generator = torch.Generator().manual_seed(0)
    views, size = len(config.cameras), config.image_size
    inputs = (
        torch.randn(1, views, 6, size, size, generator=generator),
        torch.randn(1, len(config.depth_views), 3, size, size, generator=generator),
        torch.tensor([prompt_ids(build_byte_tokenizer(), "pick up the red block")]),
        None,
        torch.rand(1, 7, generator=generator),
    )
    with torch.inference_mode():
        got, want = loaded.model(*inputs), reference(*inputs)
    torch.testing.assert_close(got.actions, want.actions, rtol=0, atol=0)
    torch.testing.assert_close(got.trajectory, want.trajectory, rtol=0, atol=0)


def test_non_persistent_buffers_survive_the_empty_build(tiny_ckpt: Path) -> None:
    # RoPE frequencies are not in the file; an empty build must still compute them.
    loaded = load_checkpoint(tiny_ckpt)
    reference = build_random_model(loaded.config, seed=3)
    got = dict(loaded.model.named_buffers())
    want = dict(reference.named_buffers())
    assert got.keys() == want.keys() and got
    for name, buffer in want.items():
        assert torch.equal(got[name], buffer), name


def test_init_is_deterministic_per_seed(tiny_ckpt: Path, tmp_path: Path) -> None:
    same = init_checkpoint(TINY_CONFIG, tmp_path / "same.safetensors", seed=3)
    other = init_checkpoint(TINY_CONFIG, tmp_path / "other.safetensors", seed=4)
    # Compared by content: safetensors writes the metadata map in no fixed order, so bytes may differ.
    (tensors, metadata), (again, metadata_again) = read_raw(tiny_ckpt), read_raw(same)
    assert metadata == metadata_again and tensors.keys() == again.keys()
    assert all(torch.equal(tensors[name], again[name]) for name in tensors)
    different, _ = read_raw(other)
    assert not torch.equal(different["predictor.head.weight"], tensors["predictor.head.weight"])
    assert not list(tmp_path.glob(".*partial*"))  # the atomic write left nothing behind


def test_a_saved_checkpoint_is_as_readable_as_any_new_file(tmp_path: Path) -> None:
    # safetensors creates its files owner-only; a server in a container running as another user could not read them.
    previous = os.umask(0o027)
    try:
        path = init_checkpoint(TINY_CONFIG, tmp_path / "model.safetensors", seed=3)
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert load_checkpoint(path).config.cameras


def test_default_cameras_are_rigid_and_look_at_the_workspace() -> None:
    cameras = default_cameras(OasisConfig.from_yaml(TINY_CONFIG))
    pose = np.asarray(cameras["extrinsics"][cameras["trajectory_frame"]])
    _check_rigid(pose, "front")
    workspace_in_camera = np.linalg.inv(pose) @ np.array([0.45, 0.0, 0.1, 1.0])
    assert workspace_in_camera[2] > 0.3 and np.allclose(workspace_in_camera[:2], 0, atol=1e-9)  # dead ahead
    base_up_in_camera = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert base_up_in_camera[1] < 0  # OpenCV: y points down, so "up" is negative y
    k = np.asarray(cameras["intrinsics"][cameras["trajectory_frame"]])
    size = OasisConfig.from_yaml(TINY_CONFIG).image_size
    assert k[0, 2] == size / 2 and k[1, 2] == size / 2 and k[0, 0] == k[1, 1] > 0


class TiedToy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(10, 4)
        self.head = nn.Linear(4, 10, bias=False)
        self.head.weight = self.embed.weight


def test_tied_weights_are_stored_once_and_re_tied() -> None:
    source = TiedToy()
    stored = storable_state_dict(source)
    assert set(stored) == {"embed.weight"}
    safetensors.torch.save(stored)  # raises on shared tensors; stored once it must not
    with _parameters_on_meta():
        target = TiedToy()
    assert target.embed.weight.device.type == "meta"
    assign_weights(target, stored)
    assert target.head.weight is target.embed.weight
    assert torch.equal(target.embed.weight, source.embed.weight)


# --- validation errors -----------------------------------------------------------------------------------


def test_not_a_safetensors_file(tmp_path: Path) -> None:
    text = tmp_path / "notes.safetensors"
    text.write_bytes(b"this is a text file that someone renamed, not weights\n" * 4)
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(text)
    tiny = tmp_path / "tiny.safetensors"
    tiny.write_bytes(b"abc")
    with pytest.raises(CheckpointError, match="not a safetensors file: only 3 bytes"):
        load_checkpoint(tiny)
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_checkpoint(tmp_path / "absent.safetensors")


def test_truncated_file(tiny_ckpt: Path, tmp_path: Path) -> None:
    data = tiny_ckpt.read_bytes()
    for cut in (len(data) - 100, 200):  # inside the tensor data, then inside the header
        short = tmp_path / f"cut{cut}.safetensors"
        short.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match="truncated"):
            load_checkpoint(short)


def test_missing_or_wrong_format_version(tiny_ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="format '2'; this build reads '1'"):
        load_checkpoint(with_metadata(tiny_ckpt, tmp_path / "v2.safetensors", oasis__format="2"))
    plain = write_raw(tmp_path / "plain.safetensors", {"w": torch.zeros(2)}, {})
    with pytest.raises(CheckpointError, match="not an OASIS checkpoint"):
        load_checkpoint(plain)


def test_missing_tensors_are_named_and_counted(tiny_ckpt: Path, tmp_path: Path) -> None:
    tensors, metadata = read_raw(tiny_ckpt)
    dropped = sorted(tensors)[:3]
    for name in dropped:
        del tensors[name]
    bad = write_raw(tmp_path / "missing.safetensors", tensors, metadata)
    with pytest.raises(CheckpointError, match=r"missing 3 of the \d+ tensors") as info:
        load_checkpoint(bad)
    assert all(name in str(info.value) for name in dropped)


def test_unexpected_tensors_are_named(tiny_ckpt: Path, tmp_path: Path) -> None:
    tensors, metadata = read_raw(tiny_ckpt)
    tensors["predictor.extra_head.weight"] = torch.zeros(3, 3)
    bad = write_raw(tmp_path / "extra.safetensors", tensors, metadata)
    with pytest.raises(CheckpointError, match=r"1 unexpected tensors .*predictor\.extra_head\.weight"):
        load_checkpoint(bad)


def test_mis_shaped_tensor_names_expected_and_found(tiny_ckpt: Path, tmp_path: Path) -> None:
    tensors, metadata = read_raw(tiny_ckpt)
    name = "vlm.llm.norm.weight"
    expected = list(tensors[name].shape)
    tensors[name] = torch.zeros(expected[0] + 1)
    bad = write_raw(tmp_path / "shape.safetensors", tensors, metadata)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(bad)
    message = str(info.value)
    assert name in message and f"[{expected[0] + 1}] in the file" in message and f"expects {expected}" in message


def test_config_that_disagrees_with_the_weights(tiny_ckpt: Path, tmp_path: Path) -> None:
    _, metadata = read_raw(tiny_ckpt)
    config = json.loads(metadata["oasis.config"])
    config["heads"]["hidden_dim"] *= 2  # the tensors still hold the original width
    bad = with_metadata(tiny_ckpt, tmp_path / "wide.safetensors", oasis__config=json.dumps(config))
    with pytest.raises(CheckpointError, match=r"the weights disagree with the config in oasis\.config"):
        load_checkpoint(bad)


def test_bad_json_and_invalid_fields(tiny_ckpt: Path, tmp_path: Path) -> None:
    cases = {
        "oasis.cameras": ("{not json", r"'oasis.cameras' is not valid JSON"),
        "oasis.config": (json.dumps({"heads": {"bogus": 1}}), r"not a valid OASIS config: .*bogus"),
        "oasis.action_space": (json.dumps({"frame": "tool", "rotation": "axis_angle"}), "frame must be 'ee' or 'base'"),
        "oasis.normalization": (Normalization.identity(6, 7).to_json(), "6-D actions and 7-D state, the config has 7"),
    }
    for key, (value, pattern) in cases.items():
        bad = with_metadata(tiny_ckpt, tmp_path / f"{key}.safetensors", **{key.replace(".", "__"): value})
        with pytest.raises(CheckpointError, match=pattern):
            load_checkpoint(bad)


def test_cameras_must_match_the_config_and_be_rigid(tiny_ckpt: Path, tmp_path: Path) -> None:
    _, metadata = read_raw(tiny_ckpt)
    cameras = json.loads(metadata["oasis.cameras"])
    renamed = dict(cameras, names=["left", "right"])
    with pytest.raises(CheckpointError, match="disagree with the config's cameras"):
        load_checkpoint(with_metadata(tiny_ckpt, tmp_path / "n.safetensors", oasis__cameras=json.dumps(renamed)))
    skewed = json.loads(metadata["oasis.cameras"])
    skewed["extrinsics"][cameras["trajectory_frame"]][0][0] = 3.0
    with pytest.raises(CheckpointError, match="not a rigid transform"):
        load_checkpoint(with_metadata(tiny_ckpt, tmp_path / "s.safetensors", oasis__cameras=json.dumps(skewed)))


def test_missing_tokenizer(tiny_ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="has no tokenizer"):
        load_checkpoint(with_metadata(tiny_ckpt, tmp_path / "notok.safetensors", oasis__tokenizer=None))
    with pytest.raises(CheckpointError, match=r"not a valid tokenizer\.json"):
        load_checkpoint(with_metadata(tiny_ckpt, tmp_path / "badtok.safetensors", oasis__tokenizer="{}"))


def test_tokenizer_larger_than_the_embedding(tiny_ckpt: Path, tmp_path: Path) -> None:
    vocab = OasisConfig.from_yaml(TINY_CONFIG).llm.vocab_size
    tokenizer = build_byte_tokenizer()
    tokenizer.add_special_tokens([f"<|extra_{i}|>" for i in range(vocab)])
    bad = with_metadata(tiny_ckpt, tmp_path / "bigtok.safetensors", oasis__tokenizer=tokenizer.to_str())
    with pytest.raises(CheckpointError, match=rf"token ids but the model embeds only {vocab}"):
        load_checkpoint(bad)


def test_save_refuses_an_invalid_description(tmp_path: Path) -> None:
    config = OasisConfig.from_yaml(TINY_CONFIG)
    model = build_random_model(config, seed=0)
    out = tmp_path / "never.safetensors"
    with pytest.raises(CheckpointError, match="trajectory_frame 'nowhere'"):
        save_checkpoint(
            out,
            model,
            config,
            tokenizer_json=build_byte_tokenizer().to_str(),
            normalization=Normalization.identity(),
            action_space=default_action_space(),
            cameras=dict(default_cameras(config), trajectory_frame="nowhere"),
            train={},
        )
    assert not out.exists() and not list(tmp_path.iterdir())

    wider = OasisConfig.from_dict({**config.to_dict(), "heads": {**config.to_dict()["heads"], "hidden_dim": 128}})
    with pytest.raises(CheckpointError, match="the weights disagree with the config"):
        save_checkpoint(
            out,
            model,
            wider,
            tokenizer_json=build_byte_tokenizer().to_str(),
            normalization=Normalization.identity(),
            action_space=default_action_space(),
            cameras=default_cameras(wider),
            train={},
        )
    assert not list(tmp_path.iterdir())


# --- inspect ---------------------------------------------------------------------------------------------


def test_inspect_reads_only_the_header(tiny_ckpt: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_model(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("inspect must not build a model")

    monkeypatch.setattr(oasis_module, "OASIS", no_model)
    info = inspect_checkpoint(tiny_ckpt)
    tensors, _ = read_raw(tiny_ckpt)
    assert info["num_params"] == sum(t.numel() for t in tensors.values())
    assert sum(info["params_by_part"].values()) == info["num_params"]
    llm = sum(t.numel() for n, t in tensors.items() if n.startswith("vlm.llm."))
    assert info["params_by_part"]["Qwen2 LLM (vlm.llm)"] == llm
    assert "other" not in info["params_by_part"]  # every tensor belongs to a named part
    assert info["sha256"] == hashlib.sha256(tiny_ckpt.read_bytes()).hexdigest()
    assert info["file_size"] == tiny_ckpt.stat().st_size
    assert info["model"] == OasisConfig.from_yaml(TINY_CONFIG).name
    assert info["tokenizer_vocab"] == build_byte_tokenizer().get_vocab_size(with_added_tokens=True)
    assert info["train"] == {"kind": "random-init", "seed": 3}
    json.dumps(info)  # the CLI prints it as JSON

    text = format_inspection(info)
    for needle in (info["sha256"], info["model"], "trajectory frame", "action mask", "random-init", "frame=ee"):
        assert needle in text
