"""Policy (numpy in, numpy out) around a tiny random OASIS, and the prompt tokenizer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from oasis_client import se3
from oasis_server.buckets import batch_buckets, bucket
from oasis_server.checkpoint.header import file_sha256
from oasis_server.checkpoint.normalization import Normalization
from oasis_server.checkpoint.random_init import init_checkpoint
from oasis_server.model.config import OasisConfig
from oasis_server.model.oasis import OASIS
from oasis_server.pixels import FrameUploader, resize_image, resize_pixels
from oasis_server.policy import Observation, Policy, PolicyLike, resolve_compile
from oasis_server.tokenizer import (
    IM_START,
    PROMPT_TEMPLATE,
    build_byte_tokenizer,
    pad_prompts,
    prompt_ids,
    tokenizer_from_json,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "model"
CAMERAS = ("third_person", "wrist")


@pytest.fixture(scope="module")
def cfg() -> OasisConfig:
    return OasisConfig.from_yaml(CONFIGS / "oasis-tiny.yaml")


def tiny_model(cfg: OasisConfig, seed: int = 0) -> OASIS:
    torch.manual_seed(seed)
    return OASIS(cfg)


def make_policy(cfg: OasisConfig, normalization: Normalization | None = None, **kwargs: object) -> Policy:
    return Policy(
        tiny_model(cfg), cfg, build_byte_tokenizer(), normalization or Normalization.identity(), device="cpu", **kwargs
    )


@pytest.fixture(scope="module")
def policy(cfg: OasisConfig) -> Policy:
    return make_policy(cfg)


def observation(seed: int, size: tuple[int, int] = (56, 56), instruction: str = "pick up the bowl") -> Observation:
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (*size, 3), dtype=np.uint8) for c in CAMERAS}
    state = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-1, 1, 3), [rng.uniform()]]).astype(np.float32)
    return Observation(images=images, state=state, instruction=instruction)


# --- tokenizer ---------------------------------------------------------------------------------------------


def test_byte_tokenizer_layout_and_prompt() -> None:
    tok = build_byte_tokenizer()
    assert tok.get_vocab_size() == 259
    assert [tok.token_to_id(t) for t in ("<|endoftext|>", IM_START, "<|im_end|>")] == [256, 257, 258]
    ids = prompt_ids(tok, "Put The Bowl on the plate")
    assert ids[0] == 257  # no BOS: the prompt opens with <|im_start|>
    text = PROMPT_TEMPLATE.format(instruction="put the bowl on the plate")
    assert tok.decode(ids, skip_special_tokens=False) == text  # lower-cased instruction, exact template
    assert len(ids) == len(text.encode()) - 3 * len(IM_START) - 2 * len("<|im_end|>") + 5  # bytes + 5 specials
    assert prompt_ids(tokenizer_from_json(tok.to_str()), "Put The Bowl on the plate") == ids
    assert prompt_ids(tok, "café") != prompt_ids(tok, "cafe")  # multi-byte characters survive


def test_tokenizer_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="tokenizer.json"):
        tokenizer_from_json("{not json")
    from tokenizers import Tokenizer, models

    bare = Tokenizer(models.WordLevel({"a": 0}, unk_token="a"))
    with pytest.raises(ValueError, match="im_start"):
        prompt_ids(bare, "anything")


# --- policy outputs ----------------------------------------------------------------------------------------


def test_policy_is_policy_like_and_describes_itself(policy: Policy, cfg: OasisConfig) -> None:
    served: PolicyLike = policy  # what the server holds
    meta = served.metadata
    assert meta.name == "oasis-tiny" and meta.cameras == list(CAMERAS)
    assert meta.image_size == (56, 56) and meta.chunk_size == 8 and (meta.state_dim, meta.action_dim) == (7, 7)
    assert meta.params == sum(p.numel() for p in policy.model.parameters())
    assert meta.trajectory_frame == "third_person" and meta.action_space["frame"] == "ee"


def test_outputs_have_the_wire_shapes_and_timings(policy: Policy) -> None:
    (out,) = policy.infer([observation(0)])
    assert out.actions.shape == (8, 7) and out.actions.dtype == np.float32
    assert out.trajectory.shape == (8, 6) and out.trajectory.dtype == np.float32
    assert out.targets.shape == (8, 7) and out.targets.dtype == np.float32
    assert out.preprocess_ms > 0 and out.model_ms > 0 and out.postprocess_ms > 0
    assert policy.infer([]) == []


def test_batch_of_n_equals_n_batches_of_one(policy: Policy) -> None:
    batch = [
        observation(1),
        observation(2, instruction="open the top drawer and put the bowl inside"),
        observation(3, instruction="stack"),
    ]
    together = policy.infer(batch)
    for obs, joint in zip(batch, together):
        (alone,) = policy.infer([obs])
        np.testing.assert_allclose(joint.actions, alone.actions, atol=1e-5)
        np.testing.assert_allclose(joint.trajectory, alone.trajectory, atol=1e-5)
        np.testing.assert_allclose(joint.targets, alone.targets, atol=1e-5)
    assert not np.allclose(together[0].actions, together[1].actions)


def test_camera_frames_of_any_size_are_resized(policy: Policy) -> None:
    big = observation(4, size=(480, 640))
    small = Observation(
        {c: resize_image(big.images[c], 56).permute(1, 2, 0).numpy() for c in CAMERAS}, big.state, big.instruction
    )
    read_only = {c: img.copy() for c, img in big.images.items()}
    for img in read_only.values():
        img.flags.writeable = False  # decoded wire arrays arrive read-only
    (a,), (b,), (c,) = (
        policy.infer([big]),
        policy.infer([small]),
        policy.infer([Observation(read_only, big.state, big.instruction)]),
    )
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.actions, c.actions)
    flipped_view = Observation({k: v[::-1, ::-1] for k, v in big.images.items()}, big.state, big.instruction)
    flipped_copy = Observation({k: v[::-1, ::-1].copy() for k, v in big.images.items()}, big.state, big.instruction)
    np.testing.assert_array_equal(policy.infer([flipped_view])[0].actions, policy.infer([flipped_copy])[0].actions)


def test_resize_matches_pil_bicubic() -> None:
    image = np.random.default_rng(5).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    ours = resize_image(image, 56).permute(1, 2, 0).numpy().astype(int)
    pil = np.asarray(Image.fromarray(image).resize((56, 56), Image.BICUBIC)).astype(int)
    assert np.abs(ours - pil).max() <= 1
    same = resize_image(image[:56, :56], 56)
    np.testing.assert_array_equal(same.permute(1, 2, 0).numpy(), image[:56, :56])


def test_the_devices_float_resize_rounds_to_what_the_uint8_kernel_gives() -> None:
    frames = torch.from_numpy(np.random.default_rng(6).integers(0, 256, (3, 3, 240, 320), dtype=np.uint8))
    exact = resize_pixels(frames, 56, exact_uint8=True)
    rounded = resize_pixels(frames, 56, exact_uint8=False)  # CUDA's path, run here on the CPU
    assert torch.equal(rounded, rounded.round()) and 0 <= rounded.min() and rounded.max() <= 255
    assert (rounded - exact).abs().max() <= 1
    assert abs((rounded - exact).mean()) < 0.01  # no bias: the uint8 kernel's fixed point rounds either way


def test_frames_of_mixed_sizes_are_uploaded_and_resized_each_as_alone() -> None:
    rng = np.random.default_rng(8)
    frames = [
        [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), rng.integers(0, 256, (56, 56, 3), dtype=np.uint8)],
        [rng.integers(0, 256, (120, 90, 3), dtype=np.uint8)[::-1], rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)],
    ]
    upload = FrameUploader(56, torch.device("cpu"))
    pixels = upload(frames)
    assert pixels.shape == (2, 2, 3, 56, 56) and pixels.dtype == torch.float32
    for b, views in enumerate(frames):
        for v, image in enumerate(views):
            torch.testing.assert_close(pixels[b, v], resize_image(image, 56).float() / 255, rtol=0, atol=0)
    again = upload(frames[:1])  # staging buffers are reused per shape; a smaller batch gets its own
    torch.testing.assert_close(again[0], pixels[0], rtol=0, atol=0)


def normalization() -> Normalization:
    return Normalization(
        action_q01=np.array([-0.01, -0.02, -0.03, -0.1, -0.2, -0.3, 0.0]),
        action_q99=np.array([0.01, 0.04, 0.03, 0.1, 0.1, 0.3, 1.0]),
        action_mask=np.array([True] * 6 + [False]),
        state_q01=np.array([0.2, -0.4, 0.0, -3.0, -3.0, -3.0, 0.0]),
        state_q99=np.array([0.8, 0.4, 0.6, 3.0, 3.0, 3.0, 1.0]),
    )


def set_constant_actions(policy: Policy, normalised: np.ndarray) -> None:
    head = policy.model.decoder.head
    with torch.no_grad():
        head.weight.zero_()
        head.bias.copy_(torch.as_tensor(normalised, dtype=head.bias.dtype))


def test_normalisation_round_trip(cfg: OasisConfig) -> None:
    norm = normalization()
    pol = make_policy(cfg, norm)
    raw = np.array([0.005, 0.0, -0.02, 0.05, -0.1, 0.2], dtype=np.float64)
    q01, q99 = norm.action_q01[:6].astype(np.float64), norm.action_q99[:6].astype(np.float64)
    normalised = 2 * (raw - q01) / (q99 - q01 + 1e-8) - 1
    set_constant_actions(pol, np.append(normalised, 0.75))
    seen: list[torch.Tensor] = []
    hook = pol.model.decoder.state_proj.register_forward_hook(lambda m, args, out: seen.append(args[0].clone()))
    obs = observation(6)
    (out,) = pol.infer([obs])
    hook.remove()
    np.testing.assert_allclose(out.actions[:, :6], np.broadcast_to(raw, (8, 6)), atol=1e-6)
    np.testing.assert_allclose(out.actions[:, 6], 0.75, atol=1e-6)  # mask False: gripper passes through
    s01, s99 = norm.state_q01.astype(np.float64), norm.state_q99.astype(np.float64)
    expected_state = np.clip(2 * (obs.state - s01) / (s99 - s01 + 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(seen[0][0].numpy(), expected_state, atol=1e-6)


@pytest.mark.parametrize("gripper, clipped", [(3.0, 1.0), (-2.0, 0.0)])
def test_gripper_is_clipped_to_its_range(cfg: OasisConfig, gripper: float, clipped: float) -> None:
    pol = make_policy(cfg)
    set_constant_actions(pol, np.array([0.0] * 6 + [gripper]))
    (out,) = pol.infer([observation(7)])
    np.testing.assert_array_equal(out.actions[:, 6], clipped)
    np.testing.assert_array_equal(out.targets[:, 6], clipped)


@pytest.mark.parametrize("frame", ["ee", "base"])
def test_targets_compose_the_state_with_the_actions(cfg: OasisConfig, frame: str) -> None:
    pol = make_policy(
        cfg, action_space={"frame": frame, "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}}
    )
    set_constant_actions(pol, np.array([0.2, -0.1, 0.3, 0.4, -0.2, 0.1, 1.0]))  # identity stats: raw units
    obs = observation(8)
    (out,) = pol.infer([obs])
    start = se3.pose_to_matrix(obs.state[:6].astype(np.float64))
    expected = se3.matrix_to_pose(se3.apply_actions(start, out.actions[:, :6].astype(np.float64), frame=frame))
    np.testing.assert_allclose(out.targets[:, :6], expected, atol=1e-5)
    np.testing.assert_array_equal(out.targets[:, 6], out.actions[:, 6])
    # And back: the relative motion between consecutive targets is the action chunk.
    chain = np.concatenate([start[None], se3.pose_to_matrix(out.targets[:, :6].astype(np.float64))])
    np.testing.assert_allclose(se3.relative_actions(chain, frame=frame), out.actions[:, :6], atol=1e-4)


# --- errors, caching, dtype, checkpoints -------------------------------------------------------------------


def test_bad_observations_raise_value_errors_that_name_the_problem(policy: Policy) -> None:
    obs = observation(9)
    cases = [
        (Observation({"third_person": obs.images["third_person"]}, obs.state, "x"), "missing camera 'wrist'"),
        (Observation(obs.images, obs.state[:6], "x"), r"state must have shape \(7,\), got \(6,\)"),
        (Observation(obs.images, np.full(7, np.nan, np.float32), "x"), "non-finite"),
        (
            Observation({**obs.images, "wrist": obs.images["wrist"].astype(np.float32)}, obs.state, "x"),
            "image 'wrist' must be an HxWx3 uint8",
        ),
        (Observation({**obs.images, "wrist": obs.images["wrist"][..., 0]}, obs.state, "x"), "HxWx3"),
        (Observation(obs.images, obs.state, None), "instruction must be a str"),  # type: ignore[arg-type]
    ]
    for bad, message in cases:
        with pytest.raises(ValueError, match=message):
            policy.infer([obs, bad])


def test_prompts_are_tokenised_once_and_the_cache_is_bounded(cfg: OasisConfig) -> None:
    pol = make_policy(cfg, prompt_cache_size=2)
    first = pol.prompt("Lift the red block")
    assert pol.prompt("Lift the red block") is first
    pol.prompt("b")
    pol.prompt("c")  # evicts the least recently used entry
    again = pol.prompt("Lift the red block")
    assert again == first and again is not first


def test_bf16_keeps_rope_buffers_fp32_and_stays_close_to_fp32(cfg: OasisConfig) -> None:
    fp32 = make_policy(cfg)
    bf16 = make_policy(cfg, dtype="bfloat16")
    assert bf16.model.vlm.llm.embed_tokens.weight.dtype == torch.bfloat16
    assert all(b.dtype == torch.float32 for b in bf16.model.buffers() if b.is_floating_point())
    obs = observation(10)
    (a,), (b,) = fp32.infer([obs]), bf16.infer([obs])
    assert np.abs(a.actions - b.actions).max() < 0.1
    with pytest.raises(ValueError, match="unknown dtype"):
        make_policy(cfg, dtype="float8")


def test_from_checkpoint_serves_the_saved_weights(cfg: OasisConfig, tmp_path: Path) -> None:
    path = init_checkpoint(CONFIGS / "oasis-tiny.yaml", tmp_path / "tiny.safetensors", seed=3)
    loaded = Policy.from_checkpoint(path, device="cpu")
    assert loaded.metadata.sha256 == file_sha256(path)
    assert set(loaded.metadata.extrinsics) == set(CAMERAS)
    assert np.asarray(loaded.metadata.extrinsics["third_person"]).shape == (4, 4)
    loaded.warmup(iterations=1)
    from oasis_server.checkpoint.random_init import build_random_model

    direct = Policy(build_random_model(cfg, 3), cfg, build_byte_tokenizer(), Normalization.identity(), device="cpu")
    obs = observation(11)
    np.testing.assert_array_equal(loaded.infer([obs])[0].actions, direct.infer([obs])[0].actions)
    # what the forward never runs stayed off the device; the hello still counts the checkpoint's parameters
    assert "depth.head" in loaded.dropped and not direct.dropped
    assert loaded.metadata.params == direct.metadata.params
    assert sum(p.numel() for p in loaded.model.parameters()) == loaded.metadata.params - sum(loaded.dropped.values())


def test_policy_refuses_a_model_built_from_another_config(cfg: OasisConfig) -> None:
    other = OasisConfig.from_dict({**cfg.to_dict(), "name": "renamed"})
    with pytest.raises(ValueError, match="different config"):
        Policy(tiny_model(cfg), other, build_byte_tokenizer(), Normalization.identity(), device="cpu")


# --- shape buckets (what a compiled forward needs; checked eagerly here, compiled in test_compile) -----------


def test_bucket_sizes() -> None:
    assert [batch_buckets(n) for n in (1, 2, 4, 6, 8)] == [(1,), (1, 2), (1, 2, 4), (1, 2, 4, 6), (1, 2, 4, 8)]
    assert [bucket(n, (4, 8)) for n in (1, 4, 5, 8, 9, 17)] == [4, 4, 8, 8, 16, 24]
    ids, mask = pad_prompts([[1, 2], [3, 4]], pad_id=0, length=4)  # equal lengths: a mask all the same
    assert ids.tolist() == [[1, 2, 0, 0], [3, 4, 0, 0]] and mask.tolist() == [[1, 1, 0, 0], [1, 1, 0, 0]]
    assert pad_prompts([[1, 2], [3, 4]], pad_id=0)[1] is None
    with pytest.raises(ValueError, match="does not fit"):
        pad_prompts([[1, 2, 3]], pad_id=0, length=2)


def forward_shapes(pol: Policy) -> list[tuple[int, int, bool]]:
    """Wrap the policy's forward to record each call's (batch, prompt length, has a mask)."""
    seen: list[tuple[int, int, bool]] = []
    forward = pol._forward

    def spy(*inputs: torch.Tensor | None) -> object:
        _, _, input_ids, attention_mask, _ = inputs
        assert input_ids is not None
        seen.append((*input_ids.shape, attention_mask is not None))
        return forward(*inputs)

    pol._forward = spy
    return seen


def test_buckets_pad_prompts_and_batches_and_the_answers_stay_the_same(cfg: OasisConfig) -> None:
    plain = make_policy(cfg)
    bucketed = make_policy(cfg, bucketed=True, max_batch=4, prompt_buckets=(16, 32))
    template = len(plain.prompt(""))
    assert bucketed.prompt_buckets == (template + 16, template + 32) and bucketed.batch_buckets == (1, 2, 4)
    seen = forward_shapes(bucketed)
    batch = [observation(20, instruction="stack"), observation(21, instruction="put the bowl on the plate ok")]
    for frames in (batch[:1], batch, [*batch, observation(22)]):  # forwards of 1, 2 and 4 rows
        for got, want in zip(bucketed.infer(frames), plain.infer(frames), strict=True):
            np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(got.trajectory, want.trajectory, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(got.targets, want.targets, rtol=1e-5, atol=1e-5)
    # "stack" fits the first prompt bucket; the 28-byte instruction needs the second.
    assert seen == [(1, template + 16, True), (2, template + 32, True), (4, template + 32, True)]
    assert len(bucketed.infer(batch[:1] * 3)) == 3  # the padding rows' outputs are dropped


def test_bucketed_warmup_runs_every_prompt_and_batch_bucket(cfg: OasisConfig) -> None:
    pol = make_policy(cfg, bucketed=True, max_batch=2, prompt_buckets=(16, 32))
    seen = forward_shapes(pol)
    pol.warmup(iterations=1)
    assert sorted(seen) == sorted((b, n, True) for n in pol.prompt_buckets for b in (1, 2))
    eager = make_policy(cfg)
    assert not eager.bucketed and eager.compile_mode is None
    seen = forward_shapes(eager)
    eager.warmup(iterations=1)
    assert seen == [(1, len(eager.prompt("warm up")), False)]


def test_compile_modes(cfg: OasisConfig) -> None:
    assert resolve_compile("off") is None
    assert resolve_compile("default") == "default"
    assert resolve_compile("max-autotune") == "max-autotune"
    with pytest.raises(ValueError, match="unknown compile mode"):
        resolve_compile("fast")
    compiled = make_policy(cfg, compile_mode="default")  # compiles lazily: nothing runs here
    assert compiled.bucketed and compiled.batch_buckets == (1, 2, 4, 8) and compiled._forward is not compiled.model


def test_a_prompt_past_the_largest_bucket_pads_to_a_multiple_of_it(cfg: OasisConfig) -> None:
    plain = make_policy(cfg)
    bucketed = make_policy(cfg, bucketed=True, max_batch=2, prompt_buckets=(8,))
    seen = forward_shapes(bucketed)
    obs = observation(23, instruction="twenty bytes long ok")
    (got,), (want,) = bucketed.infer([obs]), plain.infer([obs])
    assert seen == [(1, len(plain.prompt("")) + 24, True)]  # 20 instruction tokens -> 3 x 8
    np.testing.assert_allclose(got.actions, want.actions, rtol=1e-5, atol=1e-5)
