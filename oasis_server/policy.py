"""Policy: numpy in, numpy out. The only door from the server to the model.

The interface (Observation, PolicyOutput, PolicyMetadata, PolicyLike) comes first; `Policy` implements it
for OASIS: the frames resized and normalised per tower on the device (oasis_server.pixels), one forward pass
per batch, un-normalised actions and absolute base-frame targets composed from the state.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from typing import Any, Protocol

import numpy as np
import torch
from tokenizers import Tokenizer

from oasis_client import se3
from oasis_server.buckets import COMPILE_MODES, PROMPT_BUCKETS, batch_buckets, bucket
from oasis_server.checkpoint.format import load_checkpoint
from oasis_server.images import check_image
from oasis_server.model.config import OasisConfig
from oasis_server.model.oasis import OASIS
from oasis_server.model.unused import drop_unused as drop_unused_modules
from oasis_server.pixels import FrameUploader, TowerInputs
from oasis_server.tokenizer import END_OF_TEXT, pad_prompts, prompt_ids, tokenizer_from_json

log = logging.getLogger("oasis_server.policy")


@dataclass
class Observation:
    """One frame as the policy sees it."""

    images: dict[str, np.ndarray]  # camera name -> HxWx3 uint8 (any size; resized in preprocess)
    state: np.ndarray  # float32 (state_dim,): position (3), axis-angle (3), gripper (1); base frame
    instruction: str


@dataclass
class PolicyOutput:
    """One action chunk."""

    actions: np.ndarray  # float32 (H, action_dim): 6-DoF relative motion + gripper, un-normalised
    trajectory: np.ndarray  # float32 (H, 6): camera-frame end-effector poses (position, axis-angle)
    targets: np.ndarray  # float32 (H, 7): absolute base-frame poses composed from state + actions, + gripper
    preprocess_ms: float = 0.0
    model_ms: float = 0.0  # the batch's forward time (shared by every item of a batch)
    postprocess_ms: float = 0.0


@dataclass
class PolicyMetadata:
    """What a client needs to know about the served policy (becomes the hello)."""

    name: str
    sha256: str
    params: int
    cameras: list[str]
    image_size: tuple[int, int]
    chunk_size: int
    state_dim: int
    action_dim: int
    action_space: dict[str, Any]  # {frame: "ee"|"base", rotation: "axis_angle", gripper: {open, close}}
    trajectory_frame: str
    extrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 4x4 world_from_camera
    intrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 3x3 K at image_size
    # The checkpoint's oasis.monitor ({signal, slow_above, hold_above, ...}); empty when not calibrated
    monitor: dict[str, Any] = field(default_factory=dict)


class PolicyLike(Protocol):
    """Anything the server can serve: the real Policy, or a benchmark stand-in."""

    metadata: PolicyMetadata

    def infer(self, batch: list[Observation]) -> list[PolicyOutput]: ...


# --- implementation ---------------------------------------------------------------------------------------

GRIPPER = -1  # the gripper is the last action / state entry


class Normalizer(Protocol):
    """What the Policy needs of the checkpoint's normalisation (REFERENCE §2 formulas)."""

    def normalize_state(self, state: np.ndarray) -> np.ndarray: ...

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray: ...


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """ "auto" = the first CUDA device when there is one, else the CPU."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def resolve_dtype(dtype: str | torch.dtype, device: torch.device) -> torch.dtype:
    """ "auto" = bf16 on CUDA (as upstream serves), fp32 on CPU (bf16 matmuls are slow there)."""
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    names = {
        "float32": torch.float32,
        "fp32": torch.float32,
        "bfloat16": torch.bfloat16,
        "bf16": torch.bfloat16,
        "float16": torch.float16,
        "fp16": torch.float16,
    }
    if dtype not in names:
        raise ValueError(f"unknown dtype {dtype!r}; use one of auto, {', '.join(names)}")
    return names[dtype]


def _cast_parameters(model: torch.nn.Module, device: torch.device, dtype: torch.dtype) -> None:
    """Move everything to `device` but cast only parameters: buffers such as Qwen2's RoPE `inv_freq` stay
    fp32, as they are upstream (`model.to(bf16)` would round the frequencies and skew long-range positions).
    A parameter at a time, cast on the way: the device never holds more than the cast weights and one tensor."""
    for p in model.parameters():
        p.data = p.data.to(device=device, dtype=dtype)
    model.to(device)


def resolve_compile(mode: str) -> str | None:
    """torch.compile's ``mode`` for ``--compile`` (None: eager). Off is the default on every device until a GPU
    measurement (benchmarks/model_gpu.py) names the best mode; on a CPU compiling takes minutes."""
    if mode not in COMPILE_MODES:
        raise ValueError(f"unknown compile mode {mode!r}; use one of {', '.join(COMPILE_MODES)}")
    return None if mode == "off" else mode


FORWARD_INPUTS = ("vlm_pixels", "depth_pixels", "input_ids", "attention_mask", "state")  # OASIS.forward's


def compiled_frames() -> int:
    """Frames torch.compile (dynamo) has compiled in this process so far: a forward of a new shape adds one."""
    if "torch._dynamo" not in sys.modules:  # never compiled; importing dynamo would stall /metrics a second
        return 0
    from torch._dynamo.utils import counters

    return int(counters["frames"]["ok"])


def _check_image(name: str, image: Any, index: int) -> np.ndarray:
    """The shared image check (oasis_server.images), its error naming the observation and the image."""
    try:
        return check_image(image)
    except ValueError as e:
        raise ValueError(f"observation {index}: image {name!r} must be an HxWx3 uint8 array ({e})") from None


class Policy:
    """OASIS behind numpy: preprocess -> one forward pass per batch -> un-normalised actions and targets."""

    def __init__(
        self,
        model: OASIS,
        config: OasisConfig,
        tokenizer: Tokenizer,
        normalization: Normalizer,
        action_space: Mapping[str, Any] | None = None,
        cameras: Mapping[str, Any] | None = None,
        sha256: str = "",
        name: str | None = None,
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "auto",
        compile_mode: str | None = None,
        prompt_cache_size: int = 64,
        max_batch: int = 8,
        prompt_buckets: Sequence[int] = PROMPT_BUCKETS,
        bucketed: bool | None = None,
        drop_unused: bool = False,
        monitor: Mapping[str, Any] | None = None,
    ) -> None:
        """Takes `model` over: it is moved to `device` and its parameters cast to `dtype`.

        `cameras` is the checkpoint's camera record ({names, trajectory_frame, extrinsics, intrinsics});
        `compile_mode` (one of COMPILE_MODES; None = "off") wraps the forward in torch.compile. When `bucketed`
        (default: when compiling) every forward has one of the shapes `warmup` compiles: prompts padded to the
        template's length + one of `prompt_buckets` instruction tokens, batches to `batch_buckets(max_batch)`.
        Eager skips the padding by default: there it only costs compute, for the same answers. With `drop_unused`
        the modules the forward never runs are removed before the model goes to the device (oasis_server.model.
        unused; the model serves the same answers but is no longer whole: for a model the Policy loaded itself).
        `monitor` is the checkpoint's consistency-monitor calibration (``oasis.monitor``), passed on in `metadata`.
        """
        if model.config.to_dict() != config.to_dict():
            raise ValueError("Policy: the model was built from a different config than the one given")
        if max_batch < 1 or not prompt_buckets or list(prompt_buckets) != sorted(set(prompt_buckets)):
            raise ValueError(f"Policy: max_batch {max_batch} must be >= 1, prompt_buckets {prompt_buckets} ascending")
        self.config = config
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.model = model.eval()
        params = sum(p.numel() for p in model.parameters())
        self.dropped = drop_unused_modules(model) if drop_unused else {}
        if self.dropped:
            log.info(
                "not loaded to %s (never run by the forward): %s",
                self.device,
                ", ".join(f"{name} {n / 1e6:.1f}M" for name, n in self.dropped.items()),
            )
        _cast_parameters(self.model, self.device, self.dtype)
        self.tokenizer = tokenizer
        self.compile_mode = None if compile_mode == "off" else compile_mode
        self.bucketed = self.compile_mode is not None if bucketed is None else bucketed
        self._template = len(prompt_ids(tokenizer, "", config.prompt))  # the prompt's tokens around the instruction
        self._instruction_buckets = tuple(prompt_buckets)
        self.prompt_buckets = tuple(self._template + n for n in prompt_buckets)  # prompt lengths in tokens
        self.batch_buckets = batch_buckets(max_batch)
        self._beyond: set[tuple[int, int]] = set()  # shapes past the buckets seen so far
        self._warmed = False  # warmup() has run every bucket
        self._forward = self.model
        if self.compile_mode is not None:
            # Static shapes, a graph per bucket (dynamo's automatic dynamic shapes would recompile at the second
            # shape seen); its recompile limit must hold them all, or past it dynamo runs the forward eagerly.
            limit = len(self.prompt_buckets) * len(self.batch_buckets) + 8
            torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, limit)
            self._forward = torch.compile(self.model, mode=self.compile_mode, dynamic=False)
        self.normalization = normalization
        self.action_space = dict(
            action_space or {"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}}
        )
        if self.action_space.get("frame") not in ("ee", "base"):
            raise ValueError(f"action_space.frame must be 'ee' or 'base', got {self.action_space.get('frame')!r}")
        pad = tokenizer.token_to_id(END_OF_TEXT)
        self._pad_id = 0 if pad is None else pad
        self._prompts: OrderedDict[str, list[int]] = OrderedDict()
        self._prompt_cache_size = prompt_cache_size
        self._upload = FrameUploader(config.image_size, self.device)
        self._tower_inputs = TowerInputs(config, self.device)
        cams = dict(cameras or {})
        size = config.image_size
        self._metadata = PolicyMetadata(
            name=name or config.name,
            sha256=sha256,
            params=params,
            cameras=list(config.cameras),
            image_size=(size, size),
            chunk_size=config.heads.chunk_size,
            state_dim=config.heads.state_dim,
            action_dim=config.heads.action_dim,
            action_space=self.action_space,
            trajectory_frame=config.trajectory_frame,
            extrinsics={k: np.asarray(v, dtype=float).tolist() for k, v in cams.get("extrinsics", {}).items()},
            intrinsics={k: np.asarray(v, dtype=float).tolist() for k, v in cams.get("intrinsics", {}).items()},
            monitor=dict(monitor or {}),
        )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | PathLike[str],
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "auto",
        compile_mode: str | None = None,
        max_batch: int = 8,
        prompt_buckets: Sequence[int] = PROMPT_BUCKETS,
    ) -> Policy:
        """Load and validate a checkpoint (oasis_server.checkpoint.format), then serve it on `device` in `dtype`
        (the other arguments as for `Policy`). The weights are read to the host; only those the forward runs go
        to the device."""
        resolved = resolve_device(device)
        ckpt = load_checkpoint(path, device="cpu")
        return cls(
            ckpt.model,
            ckpt.config,
            tokenizer_from_json(ckpt.tokenizer_json),
            ckpt.normalization,
            action_space=ckpt.action_space,
            cameras=ckpt.cameras,
            sha256=ckpt.sha256,
            name=ckpt.name,
            device=resolved,
            dtype=dtype,
            compile_mode=compile_mode,
            max_batch=max_batch,
            prompt_buckets=prompt_buckets,
            drop_unused=True,
            monitor=ckpt.monitor,
        )

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def prompt(self, instruction: str) -> list[int]:
        """Cached token ids of the prompt for `instruction` (it repeats every frame of an episode)."""
        ids = self._prompts.get(instruction)
        if ids is None:
            ids = prompt_ids(self.tokenizer, instruction, self.config.prompt)
            self._prompts[instruction] = ids
            if len(self._prompts) > self._prompt_cache_size:
                self._prompts.popitem(last=False)
        else:
            self._prompts.move_to_end(instruction)
        return ids

    def warmup(self, iterations: int = 2) -> None:
        """Run dummy frames so allocation, autotuning and compilation happen before serving: when bucketed, each
        (prompt bucket x batch bucket) shape `iterations` times, so nothing compiles once serving."""
        size = self.config.image_size
        dummy = Observation(
            images={c: np.zeros((size, size, 3), np.uint8) for c in self.config.cameras},
            state=np.zeros(self.config.heads.state_dim, np.float32),
            instruction="warm up",
        )
        ids = self.prompt(dummy.instruction)
        shapes = [(b, n) for n in self.prompt_buckets for b in self.batch_buckets] if self.bucketed else [(1, len(ids))]
        self._warmed = False
        rng = np.random.default_rng(0)
        for batch, length in shapes:
            prompt = (ids + [self._pad_id] * length)[:length]  # a prompt of the bucket's length: only shapes matter
            started = time.perf_counter()
            for _ in range(iterations):
                self._infer([dummy] * batch, [prompt] * batch)
            if self.compile_mode is not None:
                # Once more as serving sees it: rows that differ, the shorter prompts padded (masked) to the bucket.
                # A compiled forward has compiled once more after a warm-up of identical rows only (1 run in 4).
                varied = [
                    Observation(
                        images={c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in self.config.cameras},
                        state=rng.uniform(-0.5, 0.5, self.config.heads.state_dim).astype(np.float32),
                        instruction=dummy.instruction,
                    )
                    for _ in range(batch)
                ]
                self._infer(varied, [prompt] + [ids] * (batch - 1))
            log.info("warm-up: batch %d, prompt %d tokens: %.1f s", batch, length, time.perf_counter() - started)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        if self.compile_mode is not None and "TORCH_LOGS" not in os.environ:
            # From now on a recompile is a missed bucket: dynamo's log names the guard that failed (TORCH_LOGS
            # set by the user stays as set).
            torch._logging.set_logs(recompiles=True)
        self._warmed = True

    def infer(self, batch: list[Observation]) -> list[PolicyOutput]:
        """One forward pass for all of `batch`; timings are the batch's (shared by its items)."""
        return self._infer(batch)

    def _infer(self, batch: list[Observation], prompts: list[list[int]] | None = None) -> list[PolicyOutput]:
        """`infer`, with `prompts` (token ids) in place of the instructions' where given (the warm-up's)."""
        if not batch:
            return []
        start = time.perf_counter()
        with torch.inference_mode():
            inputs, states = self.preprocess(batch, prompts)
            ready = time.perf_counter()
            compiled = compiled_frames() if self.compile_mode is not None else 0
            out = self._forward(*inputs)
            if self.compile_mode is not None and self._warmed and compiled_frames() != compiled:
                # What /metrics counts as compiles_after_ready, with the shapes that caused it.
                shapes = {name: tuple(x.shape) for name, x in zip(FORWARD_INPUTS, inputs) if x is not None}
                log.warning("compiled a new graph after the warm-up, for inputs %s", shapes)
            n = len(batch)  # the rows past it pad the batch to a bucket
            # one copy to the host for both heads' outputs; it waits for the device
            both = torch.cat([out.trajectory[:n], out.actions[:n]], dim=-1).float().cpu().numpy()
            trajectory, actions = both[..., : out.trajectory.shape[-1]], both[..., out.trajectory.shape[-1] :]
        done = time.perf_counter()
        raw_actions, targets = self._postprocess(states, actions)
        end = time.perf_counter()
        pre_ms, model_ms, post_ms = (ready - start) * 1e3, (done - ready) * 1e3, (end - done) * 1e3
        return [
            PolicyOutput(
                actions=raw_actions[i],
                trajectory=trajectory[i].copy(),
                targets=targets[i],
                preprocess_ms=pre_ms,
                model_ms=model_ms,
                postprocess_ms=post_ms,
            )
            for i in range(len(batch))
        ]

    def _check_states(self, batch: list[Observation]) -> np.ndarray:
        want = self.config.heads.state_dim
        states = []
        for i, obs in enumerate(batch):
            state = np.asarray(obs.state, dtype=np.float32)
            if state.shape != (want,):
                raise ValueError(f"observation {i}: state must have shape ({want},), got {state.shape}")
            if not np.all(np.isfinite(state)):
                raise ValueError(f"observation {i}: state has non-finite values {state.tolist()}")
            if not isinstance(obs.instruction, str):
                raise ValueError(f"observation {i}: instruction must be a str, got {type(obs.instruction).__name__}")
            states.append(state)
        return np.stack(states)

    def preprocess(
        self, batch: list[Observation], prompts: list[list[int]] | None = None
    ) -> tuple[tuple[torch.Tensor | None, ...], np.ndarray]:
        """Validate and convert -> (OASIS.forward arguments on the device, raw states (B, 7)).

        The frames go to the device as they came (uint8, one copy) and are resized and normalised there. When
        bucketed, the forward's batch is padded with copies of the last row (their outputs are never read) and the
        prompts to a bucket's length, always with a mask (None would be another graph). Raises ValueError naming
        the observation and the problem (missing camera, bad image or state).
        """
        states = self._check_states(batch)
        frames = []
        for i, obs in enumerate(batch):
            missing = [c for c in self.config.cameras if c not in obs.images]
            if missing:
                raise ValueError(
                    f"observation {i}: missing camera {missing[0]!r} (has {sorted(obs.images)}; "
                    f"the model needs {self.config.cameras})"
                )
            frames.append([_check_image(c, obs.images[c], i) for c in self.config.cameras])
        pixels = self._upload(frames)  # (B, V, 3, S, S) in [0, 1]; on CUDA the copy runs while the host tokenises
        prompts = prompts or [self.prompt(obs.instruction) for obs in batch]
        normed = np.stack([self.normalization.normalize_state(s) for s in states]).astype(np.float32)
        length = None
        if self.bucketed:
            longest = max(map(len, prompts))
            length = self._template + bucket(longest - self._template, self._instruction_buckets)
            rows = bucket(len(batch), self.batch_buckets)
            beyond = length > self.prompt_buckets[-1] or rows > self.batch_buckets[-1]
            if self.compile_mode is not None and beyond and (rows, length) not in self._beyond:
                self._beyond.add((rows, length))  # compiled once, so said once
                log.warning("batch %d, prompt %d tokens: beyond the warmed-up buckets, compiling", rows, length)
            extra = rows - len(batch)
            pixels = torch.cat([pixels, pixels[-1:].expand(extra, *pixels.shape[1:])])
            prompts = prompts + prompts[-1:] * extra
            normed = np.concatenate([normed, np.repeat(normed[-1:], extra, axis=0)])

        vlm_pixels, depth_pixels = (x.to(self.dtype) for x in self._tower_inputs(pixels))

        ids, mask = pad_prompts(prompts, self._pad_id, length)
        attention_mask = None if mask is None else mask.to(self.device)

        state = torch.from_numpy(normed).to(self.device, dtype=self.dtype)
        return (vlm_pixels, depth_pixels, ids.to(self.device), attention_mask, state), states

    def _postprocess(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (B, H, 7) -> raw actions with the gripper clipped to [0, 1], and absolute targets."""
        raw = np.stack([self.normalization.unnormalize_actions(a) for a in actions]).astype(np.float32)
        raw[..., GRIPPER] = np.clip(raw[..., GRIPPER], 0.0, 1.0)
        start = se3.pose_to_matrix(states[:, :6].astype(np.float64))  # (B, 4, 4)
        poses = se3.apply_actions(start, raw[..., :6].astype(np.float64), frame=self.action_space["frame"])
        targets = np.concatenate([se3.matrix_to_pose(poses), raw[..., GRIPPER:]], axis=-1).astype(np.float32)
        return raw, targets
