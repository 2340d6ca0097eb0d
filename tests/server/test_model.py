"""The OASIS network at toy size: shapes through every part, the paper's parameter table, RoPE, loss, DA3."""

from __future__ import annotations

import copy
import functools
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from oasis_server.model.blocks import apply_rope, rope_tables
from oasis_server.model.config import OasisConfig
from oasis_server.model.depth import DepthAnything3, interpolate_pos_embed
from oasis_server.model.losses import oasis_loss
from oasis_server.model.oasis import OASIS, OasisOutput
from oasis_server.model.params import format_breakdown, param_breakdown
from oasis_server.model.unused import drop_unused
from oasis_server.model.vlm import tower_tokens

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "model"
B, V, T = 2, 2, 40  # batch, views, prompt length


@pytest.fixture(scope="module")
def tiny_cfg() -> OasisConfig:
    return OasisConfig.from_yaml(CONFIGS / "oasis-tiny.yaml")


@pytest.fixture(scope="module")
def tiny(tiny_cfg: OasisConfig) -> OASIS:
    torch.manual_seed(0)
    return OASIS(tiny_cfg).eval()


def inputs(cfg: OasisConfig, batch: int = B, seed: int = 0) -> dict[str, torch.Tensor | None]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    return {
        "vlm_pixels": torch.randn(batch, V, 6, s, s, generator=g),
        "depth_pixels": torch.randn(batch, len(cfg.depth_views), 3, s, s, generator=g),
        "input_ids": torch.randint(0, 256, (batch, T), generator=g),
        "attention_mask": None,
        "state": torch.rand(batch, 7, generator=g) * 2 - 1,
    }


# --- config ------------------------------------------------------------------------------------------------


def test_base_yaml_is_the_default_config_with_taps_spelled_out() -> None:
    base = OasisConfig.from_yaml(CONFIGS / "oasis-base.yaml")
    default = OasisConfig()
    assert base.featurizer.tap_index == default.featurizer.tap_index == 22
    assert base.fused_featurizer.tap_index == default.fused_featurizer.tap_index == 25
    spelled = default.replace(
        featurizer=default.featurizer.replace(tap=22),
        fused_featurizer=default.fused_featurizer.replace(tap=25),
        projector=default.projector.replace(hidden_dim=8704),
    )
    assert base == spelled


def test_config_round_trips_through_dict(tiny_cfg: OasisConfig) -> None:
    assert OasisConfig.from_dict(tiny_cfg.to_dict()) == tiny_cfg


def test_config_rejects_unknown_keys_by_name() -> None:
    with pytest.raises(ValueError, match=r"heads\.mlp_ratoi"):
        OasisConfig.from_dict({"heads": {"mlp_ratoi": 3.0}})
    with pytest.raises(ValueError, match="colour"):
        OasisConfig.from_dict({"colour": "red"})


def test_config_rejects_inconsistent_settings() -> None:
    with pytest.raises(ValueError, match="trajectory_frame 'top'"):
        OasisConfig.from_dict({"trajectory_frame": "top"})
    with pytest.raises(ValueError, match="depth.views"):
        OasisConfig.from_dict({"depth": {"views": ["nope"]}})
    with pytest.raises(ValueError, match="depth.taps"):
        OasisConfig.from_dict({"depth": {"taps": "T9"}})
    with pytest.raises(ValueError, match="prompt: expected one of \\['prismatic', 'instruction'\\], got 'chat'"):
        OasisConfig.from_dict({"prompt": "chat"})
    with pytest.raises(ValueError, match="llm.embedding_init_std must be positive, got 0"):
        OasisConfig.from_dict({"llm": {"embedding_init_std": 0}})


# --- parameter table ---------------------------------------------------------------------------------------


def test_param_breakdown_matches_the_paper_within_ten_percent() -> None:
    rows = param_breakdown(OasisConfig.from_yaml(CONFIGS / "oasis-base.yaml"))
    assert [r.name.split(" ")[0] for r in rows] == ["DA3METRIC-LARGE", "VLM", "Trajectory", "Linear", "Total"]
    for row in rows:
        assert 0.9 <= row.ratio <= 1.1, format_breakdown(rows)
    by_name = {r.name.split(" ")[0]: r.params for r in rows}
    assert round(by_name["DA3METRIC-LARGE"] / 1e5) == 3342  # REFERENCE §3: 334.2M
    assert abs(by_name["VLM"] - 1.2523e9) < 1e6  # REFERENCE §5: 303.2 + 427.7 + 27.4 + 494.0 M
    assert "DA3METRIC-LARGE" in format_breakdown(rows)


# --- VLM ---------------------------------------------------------------------------------------------------


def test_tower_tap_equals_timm_intermediate_layer(tiny: OASIS) -> None:
    pixels = torch.randn(3, 3, 56, 56)
    for tower, tap in ((tiny.vlm.featurizer, tiny.vlm.dino_tap), (tiny.vlm.fused_featurizer, tiny.vlm.siglip_tap)):
        with torch.no_grad():
            ours = tower_tokens(tower, tap, pixels)
            timm = tower.get_intermediate_layers(pixels, n={tap})[0]
        assert ours.shape == (3, 16, tower.embed_dim)  # prefix (cls + registers) dropped
        torch.testing.assert_close(ours, timm)


def test_vlm_shapes_and_patch_insertion(tiny: OASIS, tiny_cfg: OasisConfig) -> None:
    x = inputs(tiny_cfg)
    n_vis = V * tiny_cfg.tokens_per_image
    with torch.no_grad():
        patches = tiny.vlm.patch_embeddings(x["vlm_pixels"])
        h_l, h_v = tiny.vlm(x["vlm_pixels"], x["input_ids"])
        other_text = x["input_ids"].clone()
        other_text[:, 1:] = (other_text[:, 1:] + 7) % 256
        h_l2, h_v2 = tiny.vlm(x["vlm_pixels"], other_text)
    assert patches.shape == (B, n_vis, 64)
    assert h_l.shape == (B, T, 64) and h_v.shape == (B, n_vis, 64)
    # Causal with the patches right after token 0: the text after them cannot change the visual states.
    torch.testing.assert_close(h_v, h_v2)
    torch.testing.assert_close(h_l[:, 0], h_l2[:, 0])
    assert not torch.allclose(h_l[:, 1:], h_l2[:, 1:])


def test_feature_layer_zero_reads_the_input_embeddings(tiny_cfg: OasisConfig) -> None:
    cfg = tiny_cfg.replace(llm=tiny_cfg.llm.replace(feature_layer=0))
    torch.manual_seed(1)
    model = OASIS(cfg).eval()
    x = inputs(cfg)
    with torch.no_grad():
        h_l, h_v = model.vlm(x["vlm_pixels"], x["input_ids"])
        torch.testing.assert_close(h_l, model.vlm.llm.embed_tokens(x["input_ids"]))
        torch.testing.assert_close(h_v, model.vlm.patch_embeddings(x["vlm_pixels"]))


def _padded_and_alone(model: OASIS, cfg: OasisConfig) -> tuple[OasisOutput, OasisOutput]:
    """The second sample's outputs in a batch where its prompt is right-padded after 25 tokens, and run alone."""
    x = inputs(cfg)
    short = 25
    mask = torch.ones(B, T, dtype=torch.long)
    mask[1, short:] = 0
    with torch.no_grad():
        batched = model(x["vlm_pixels"], x["depth_pixels"], x["input_ids"], mask, x["state"])
        alone = model(x["vlm_pixels"][1:], x["depth_pixels"][1:], x["input_ids"][1:, :short], None, x["state"][1:])
    return batched, alone


@pytest.mark.parametrize("instruction_queries", [False, True])
def test_right_padding_leaves_each_prompt_unchanged(tiny_cfg: OasisConfig, instruction_queries: bool) -> None:
    cfg = tiny_cfg.replace(heads=tiny_cfg.heads.replace(instruction_queries=instruction_queries))
    torch.manual_seed(0)
    model = OASIS(cfg).eval()
    batched, alone = _padded_and_alone(model, cfg)
    torch.testing.assert_close(batched.actions[1:], alone.actions, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(batched.trajectory[1:], alone.trajectory, atol=1e-5, rtol=1e-4)


def test_instruction_queries_start_the_predictor_from_the_mean_language_state(tiny_cfg: OasisConfig) -> None:
    cfg = tiny_cfg.replace(heads=tiny_cfg.heads.replace(instruction_queries=True))
    torch.manual_seed(2)
    model = OASIS(cfg).eval()
    x = inputs(cfg)
    with torch.no_grad():
        out = model(**x)
        h3d, keep = model.encode(x["vlm_pixels"], x["depth_pixels"], x["input_ids"], None)
        offset = model.lang_proj(model.vlm(x["vlm_pixels"], x["input_ids"])[0]).mean(dim=1)
        trajectory, _ = model.predictor(h3d, keep, offset)
        plain, _ = model.predictor(h3d, keep)
    torch.testing.assert_close(out.trajectory, trajectory)
    assert not torch.allclose(out.trajectory, plain, atol=1e-3)  # the offset changes what the queries read


def test_state_queries_let_the_predictor_read_the_state(tiny_cfg: OasisConfig) -> None:
    x = inputs(tiny_cfg)
    moved = {**x, "state": x["state"] + 0.5}
    for on in (False, True):
        cfg = tiny_cfg.replace(heads=tiny_cfg.heads.replace(state_queries=on))
        torch.manual_seed(2)
        model = OASIS(cfg).eval()
        assert (model.predictor_state_proj is not None) == on  # a parameter only where the option is on
        with torch.no_grad():
            here, there = model(**x).trajectory, model(**moved).trajectory
        # The paper's predictor sees images and words only; with the option the state reaches the trajectory.
        assert torch.allclose(here, there) != on


def test_patch_token_starts_find_each_cameras_patch_tokens_in_h3d(tiny: OASIS, tiny_cfg: OasisConfig) -> None:
    x = inputs(tiny_cfg)
    with torch.no_grad():
        out = tiny(**x)
        _, h_v = tiny.vlm(x["vlm_pixels"], x["input_ids"])
        h_v = tiny.vis_proj(h_v)
        taps = [proj(f) for proj, f in zip(tiny.depth_proj, tiny.depth.features(x["depth_pixels"]))]
    n = tiny_cfg.tokens_per_image
    for k, camera in enumerate(tiny_cfg.cameras):
        starts = tiny.patch_token_starts(T, camera)
        assert len(starts) == 1 + len(tiny_cfg.depth.out_layers)  # the VLM's patches and every depth tap's
        assert torch.equal(out.h3d[:, starts[0] : starts[0] + n], h_v[:, k * n : (k + 1) * n])
        j = tiny_cfg.depth_views.index(camera)
        for tap, a in zip(taps, starts[1:]):
            assert torch.equal(out.h3d[:, a : a + n], tap[:, j * n : (j + 1) * n])
    # Depth on another grid is not on the camera's patches: only the VLM's run is given.
    coarse = tiny_cfg.replace(depth=tiny_cfg.depth.replace(patch_size=7, pos_grid=32))
    assert OASIS(coarse).patch_token_starts(T, tiny_cfg.cameras[0]) == [T]


def test_embedding_init_std_sets_the_word_embeddings_scale(tiny_cfg: OasisConfig) -> None:
    torch.manual_seed(0)
    default = OASIS(tiny_cfg).vlm.llm.embed_tokens.weight.detach()
    cfg = tiny_cfg.replace(llm=tiny_cfg.llm.replace(embedding_init_std=1.0))
    torch.manual_seed(0)
    unit = OASIS(cfg).vlm.llm.embed_tokens.weight.detach()
    assert float(default.std()) == pytest.approx(0.02, rel=0.1) and float(unit.std()) == pytest.approx(1.0, rel=0.1)


def _film_model(tiny_cfg: OasisConfig, seed: int, frozen_depth: bool = False) -> OASIS:
    cfg = tiny_cfg.replace(instruction_film=True, depth=tiny_cfg.depth.replace(frozen=frozen_depth))
    torch.manual_seed(seed)
    return OASIS(cfg).eval()


def test_instruction_film_starts_as_the_plain_model_and_then_conditions_the_patches(tiny_cfg: OasisConfig) -> None:
    model = _film_model(tiny_cfg, 5)
    assert set(model.film.maps) == {"featurizer", "fused_featurizer", "depth"}
    x = inputs(tiny_cfg)
    other_ids = x["input_ids"].clone()
    other_ids[:, 1:] = (other_ids[:, 1:] + 1) % 256  # other words after the first token, which the patches follow
    other_words = dict(x, input_ids=other_ids)
    with torch.no_grad():
        film_out = model(**x)
        film, model.film = model.film, None
        plain_out = model(**x)
        h_v = [model.vlm(x["vlm_pixels"], ids)[1] for ids in (x["input_ids"], other_words["input_ids"])]
        model.film = film
        torch.testing.assert_close(film_out.trajectory, plain_out.trajectory)  # zero-initialised: identity
        torch.testing.assert_close(h_v[0], h_v[1])  # causal: without FiLM the patches never see the words
        for layer in model.film.maps.values():
            torch.nn.init.normal_(layer.weight, std=0.1)
        cond = [model.instruction_condition(w["input_ids"], None) for w in (x, other_words)]
        conditioned = [
            model.vlm(w["vlm_pixels"], w["input_ids"], None, model.film, c)[1] for w, c in zip((x, other_words), cond)
        ]
        assert not torch.allclose(conditioned[0], conditioned[1], atol=1e-3)
        depth = [
            model.depth.features(x["depth_pixels"], functools.partial(model.film.modulate, "depth", cond=c))[0]
            for c in cond
        ]
        assert not torch.allclose(depth[0], depth[1], atol=1e-3)
        # The same words in another order condition the patches otherwise (a mean word embedding would not).
        swapped = x["input_ids"].clone()
        swapped[:, [2, 5]] = swapped[:, [5, 2]]
        assert not torch.equal(swapped, x["input_ids"])
        orders = [model.instruction_condition(ids, None) for ids in (x["input_ids"], swapped)]
        assert not torch.allclose(orders[0], orders[1], atol=1e-3)


def test_instruction_film_ignores_padding_and_skips_a_frozen_depth_model(tiny_cfg: OasisConfig) -> None:
    model = _film_model(tiny_cfg, 6)
    for layer in model.film.maps.values():
        torch.nn.init.normal_(layer.weight, std=0.1)
    batched, alone = _padded_and_alone(model, tiny_cfg)
    torch.testing.assert_close(batched.trajectory[1:], alone.trajectory, atol=1e-5, rtol=1e-4)
    assert set(_film_model(tiny_cfg, 6, frozen_depth=True).film.maps) == {"featurizer", "fused_featurizer"}


# --- DA3 ---------------------------------------------------------------------------------------------------


def test_pos_embed_interpolation_follows_dinov2() -> None:
    m, dim = 8, 4
    pos = torch.randn(1, 1 + m * m, dim)
    assert interpolate_pos_embed(pos, m, m) is pos  # the stored grid is used as is
    out = interpolate_pos_embed(pos, 4, 4)
    assert out.shape == (1, 17, dim)
    torch.testing.assert_close(out[:, 0], pos[:, 0])  # cls entry untouched
    grid = pos[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
    by_scale = F.interpolate(grid, scale_factor=(4.1 / m, 4.1 / m), mode="bicubic", antialias=False)
    by_size = F.interpolate(grid, size=(4, 4), mode="bicubic", antialias=False)
    torch.testing.assert_close(out[:, 1:], by_scale.permute(0, 2, 3, 1).reshape(1, 16, dim))
    assert not torch.allclose(out[:, 1:], by_size.permute(0, 2, 3, 1).reshape(1, 16, dim))  # size= is not it
    constant = torch.ones(1, 1 + m * m, dim)
    torch.testing.assert_close(interpolate_pos_embed(constant, 5, 3), torch.ones(1, 16, dim))


def test_da3_taps_are_normed_and_views_independent(tiny_cfg: OasisConfig) -> None:
    torch.manual_seed(2)
    da3 = DepthAnything3(tiny_cfg.depth).eval()
    pixels = torch.randn(1, 2, 3, 56, 56)
    changed = pixels.clone()
    changed[:, 1] = torch.randn(3, 56, 56)
    with torch.no_grad():
        taps = da3.backbone(pixels)
        taps_changed = da3.backbone(changed)
        depth, sky = da3(pixels)
    assert len(taps) == 4
    for (tokens, cls), (tokens2, _) in zip(taps, taps_changed):
        assert tokens.shape == (1, 2, 16, 32) and cls.shape == (1, 2, 32)
        mean, std = tokens.mean(-1), tokens.std(-1, unbiased=False)  # final norm at every tap (weight 1, bias 0)
        torch.testing.assert_close(mean, torch.zeros_like(mean), atol=1e-5, rtol=0)
        torch.testing.assert_close(std, torch.ones_like(std), atol=1e-2, rtol=0)
        torch.testing.assert_close(tokens[:, 0], tokens2[:, 0])  # no cross-view attention
    assert not torch.allclose(taps[0][1].std(-1), torch.ones(1, 2))  # cls is handed out un-normed
    assert depth.shape == sky.shape == (1, 2, 56, 56)
    # DA3's layout: 6 backbone tensors + 14 per block + 64 in the DPT head (406 at DA3METRIC-LARGE's 24 blocks)
    assert len(da3.state_dict()) == 6 + 14 * tiny_cfg.depth.depth + 64
    assert bool((depth > 0).all()) and bool((sky >= 0).all())  # exp / relu activations


def test_resampled_pos_embed_follows_weight_updates(tiny_cfg: OasisConfig) -> None:
    da3 = DepthAnything3(tiny_cfg.depth).eval()
    pixels = torch.randn(1, 1, 3, 56, 56)
    with torch.no_grad():
        before = da3.backbone(pixels)[0][0]
        da3.load_state_dict({**da3.state_dict(), "backbone.pos_embed": torch.randn_like(da3.backbone.pos_embed)})
        after = da3.backbone(pixels)[0][0]
    assert not torch.allclose(before, after)  # a stale cached resample would leave the output unchanged
    fresh = DepthAnything3(tiny_cfg.depth).eval()
    with torch.no_grad():
        fresh.load_state_dict(da3.state_dict())
        torch.testing.assert_close(fresh.backbone(pixels)[0][0], after)


@pytest.mark.parametrize(
    "taps, shapes",
    [
        ("T1", [(1, 32, 32)] * 4),
        ("T2", [(1, 2 * 256, 8), (1, 2 * 64, 16), (1, 2 * 16, 32), (1, 2 * 4, 32)]),
        ("T3", [(1, 2 * 1024, 16)]),  # refinenet1 upsamples x2: 8x the patch grid
    ],
)
def test_da3_feature_taps(tiny_cfg: OasisConfig, taps: str, shapes: list[tuple[int, ...]]) -> None:
    cfg = tiny_cfg.depth.replace(taps=taps)
    da3 = DepthAnything3(cfg).eval()
    with torch.no_grad():
        feats = da3.features(torch.randn(1, 2, 3, 56, 56))
    assert [tuple(f.shape) for f in feats] == shapes
    assert da3.tap_dims == [s[-1] for s in shapes]


@pytest.mark.parametrize("taps", ["T1", "T2", "T3"])
def test_dropping_the_modules_the_forward_never_runs_keeps_its_answers(tiny_cfg: OasisConfig, taps: str) -> None:
    data = tiny_cfg.to_dict()
    cfg = OasisConfig.from_dict({**data, "depth": {**data["depth"], "taps": taps}})
    torch.manual_seed(0)
    whole = OASIS(cfg).eval()
    served = copy.deepcopy(whole)
    dropped = drop_unused(served)
    x = inputs(cfg)
    with torch.no_grad():
        want, got = whole(**x), served(**x)
    torch.testing.assert_close(got.trajectory, want.trajectory, rtol=0, atol=0)
    torch.testing.assert_close(got.actions, want.actions, rtol=0, atol=0)
    assert sum(p.numel() for p in served.parameters()) == sum(p.numel() for p in whole.parameters()) - sum(
        dropped.values()
    )
    # the towers' blocks past their taps and SigLIP's pooling head, and of DA3 what the tap choice leaves unread
    assert {"vlm.featurizer.blocks[2:]", "vlm.fused_featurizer.blocks[2:]", "vlm.fused_featurizer.attn_pool"} <= set(
        dropped
    )
    head = sum(p.numel() for p in whole.depth.head.parameters())
    assert dropped.get("depth.head", 0) == (head if taps == "T1" else 0)
    if taps == "T2":
        assert dropped["depth.head.scratch"] == sum(p.numel() for p in whole.depth.head.scratch.parameters())
    if taps == "T3":
        assert "depth.head.scratch.output_conv1" in dropped and served.depth.head.scratch.refinenet1 is not None
    assert drop_unused(served) == {}  # nothing more to find the second time


# --- heads -------------------------------------------------------------------------------------------------


def test_rope_scores_depend_only_on_position_difference() -> None:
    g = torch.Generator().manual_seed(3)
    q, k = torch.randn(16, generator=g), torch.randn(16, generator=g)
    cos, sin = rope_tables(12, 16, 10_000.0, torch.device("cpu"), torch.float32)

    def score(m: int, n: int) -> torch.Tensor:
        return apply_rope(q, cos[m], sin[m]) @ apply_rope(k, cos[n], sin[n])

    torch.testing.assert_close(score(1, 4), score(6, 9))
    torch.testing.assert_close(score(7, 2), score(10, 5))
    assert not torch.allclose(score(1, 4), score(1, 5))
    torch.testing.assert_close(apply_rope(q, cos[5], sin[5]).norm(), q.norm())  # a rotation
    torch.testing.assert_close(apply_rope(q, cos[0], sin[0]), q)  # position 0 is the identity


def test_forward_shapes_and_query_order_matters(tiny: OASIS, tiny_cfg: OasisConfig) -> None:
    x = inputs(tiny_cfg)
    with torch.no_grad():
        out = tiny(**x)
        context, keep = tiny.encode(x["vlm_pixels"], x["depth_pixels"], x["input_ids"], None)
    assert isinstance(out, OasisOutput)
    assert out.trajectory.shape == (B, 8, 6)
    assert out.actions.shape == (B, 8, 7)
    assert out.traj_hidden.shape == (B, 8, 64)
    n_d = 4 * len(tiny_cfg.depth_views) * 16
    assert context.shape == (B, T + V * 16 + n_d, 64) and keep is None
    # Each of the H outputs is its own step: the learned queries differ and RoPE orders them.
    assert not torch.allclose(out.actions[:, 0], out.actions[:, 1])


def test_decoder_reads_the_state(tiny: OASIS, tiny_cfg: OasisConfig) -> None:
    x = inputs(tiny_cfg)
    with torch.no_grad():
        a = tiny(**x).actions
        x["state"] = -x["state"]
        b = tiny(**x).actions
    assert not torch.allclose(a, b)


def test_loss_is_weighted_l1_per_step(tiny_cfg: OasisConfig) -> None:
    traj = torch.zeros(1, 2, 6)
    actions = torch.zeros(1, 2, 7)
    out = OasisOutput(traj, actions, torch.zeros(1, 2, 4), torch.zeros(1, 3, 4))
    traj_target = torch.tensor([[[1.0, -1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 2]]])  # L1 per step: 2 and 2
    action_target = torch.tensor([[[0.5] * 7, [0.0] * 6 + [1.0]]])  # 3.5 and 1
    parts = oasis_loss(out, traj_target, action_target)
    torch.testing.assert_close(parts.trajectory, torch.tensor(2.0))
    torch.testing.assert_close(parts.actions, torch.tensor(2.25))
    torch.testing.assert_close(parts.total, torch.tensor(0.1 * 2.0 + 2.25))
    torch.testing.assert_close(oasis_loss(out, traj_target, action_target, lam=1.0).total, torch.tensor(4.25))
    with pytest.raises(ValueError, match="differ in shape"):
        oasis_loss(out, traj_target[:, :1], action_target)


def test_squared_error_loss_sums_squares_per_step() -> None:
    out = OasisOutput(torch.zeros(1, 2, 6), torch.zeros(1, 2, 7), torch.zeros(1, 2, 4), torch.zeros(1, 3, 4))
    traj_target = torch.tensor([[[1.0, -1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 2]]])  # squares per step: 2 and 4
    action_target = torch.tensor([[[0.5] * 7, [0.0] * 6 + [1.0]]])  # 1.75 and 1
    parts = oasis_loss(out, traj_target, action_target, lam=0.5, kind="mse")
    torch.testing.assert_close(parts.trajectory, torch.tensor(3.0))
    torch.testing.assert_close(parts.actions, torch.tensor(1.375))
    torch.testing.assert_close(parts.total, torch.tensor(0.5 * 3.0 + 1.375))
    halved = oasis_loss(out, traj_target, action_target, kind="mse", traj_scale=torch.tensor([2.0] * 6))
    torch.testing.assert_close(halved.trajectory, torch.tensor(3.0 / 4))  # errors halved, squares quartered
    torch.testing.assert_close(halved.actions, parts.actions)  # the actions are already in normalised units
    with pytest.raises(ValueError, match=r"one of \('l1', 'mse'\), got 'huber'"):
        oasis_loss(out, traj_target, action_target, kind="huber")  # type: ignore[arg-type]


def test_gradients_reach_every_trained_part_but_not_frozen_depth(tiny_cfg: OasisConfig) -> None:
    torch.manual_seed(4)
    model = OASIS(tiny_cfg).train()
    x = inputs(tiny_cfg, batch=1)
    out = model(**x)
    oasis_loss(out, torch.zeros(1, 8, 6), torch.zeros(1, 8, 7)).total.backward()
    assert all(p.grad is None for p in model.depth.parameters())
    for part in (
        model.vlm.projector,
        model.vlm.llm.layers[0],
        model.depth_proj,
        model.lang_proj,
        model.predictor.blocks[0],
        model.decoder.state_proj,
        model.decoder.head,
    ):
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in part.parameters())
