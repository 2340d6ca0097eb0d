"""Training batches: a dataset's samples as the model's tensors (normalised, augmented), and the dataset load."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from oasis_server.checkpoint.normalization import Normalization
from oasis_server.model.config import OasisConfig
from oasis_server.pixels import TowerInputs, resize_image
from oasis_server.tokenizer import (
    END_OF_TEXT,
    pad_prompts,
    prompt_ids,
)
from oasis_server.train.config import TrainConfig
from oasis_server.train.dataset import DemonstrationDataset, load_extrinsic

_NORM_EPS = 1e-8  # the epsilon of the checkpoint's (un)normalisation formulas


class BatchMaker:
    """Dataset samples -> the model's inputs and normalised targets, exactly as the Policy preprocesses.

    Images were resized to the model's size at load (with the Policy's own resize); here they are scaled to
    [0, 1] and normalised per tower, prompts are tokenised with the Policy's prompt and right-padded.
    """

    def __init__(
        self,
        dataset: DemonstrationDataset,
        config: OasisConfig,
        tokenizer: Any,
        normalization: Normalization,
        cameras: list[str],
        device: torch.device,
        shift_pixels: int = 0,
    ) -> None:
        self.dataset = dataset
        self.device = device
        self.shift_pixels = shift_pixels
        self.normalization = normalization
        self.images = torch.from_numpy(np.stack([dataset.images[c] for c in cameras], axis=1)).permute(0, 1, 4, 2, 3)
        self.tower_inputs = TowerInputs(config, device)
        pad = tokenizer.token_to_id(END_OF_TEXT)
        self.pad_id = 0 if pad is None else pad
        self.prompts = {i: prompt_ids(tokenizer, text, config.prompt) for i, text in dataset.tasks.items()}
        self.states = torch.from_numpy(normalization.normalize_state(dataset.states.astype(np.float32)))
        actions = dataset.actions.astype(np.float64)
        low, high = normalization.action_q01, normalization.action_q99
        scaled = 2.0 * (actions - low) / (high - low + _NORM_EPS) - 1.0
        normed = np.where(normalization.action_mask, np.clip(scaled, -1.0, 1.0), actions)
        self.actions = torch.from_numpy(normed.astype(np.float32))
        self.trajectories = torch.from_numpy(dataset.trajectories)

    def __call__(self, indices: list[int], generator: torch.Generator | None = None) -> dict[str, Any]:
        idx = torch.as_tensor(indices)
        pixels = self.images[idx].float().div_(255.0)  # (B, V, 3, S, S)
        if self.shift_pixels:
            pixels = _random_shift(pixels, self.shift_pixels, generator)
        pixels = pixels.to(self.device)
        vlm_pixels, depth = self.tower_inputs(pixels)
        ids, mask = pad_prompts([self.prompts[int(self.dataset.task_index[i])] for i in indices], self.pad_id)
        return {
            "inputs": (
                vlm_pixels,
                depth,
                ids.to(self.device),
                None if mask is None else mask.to(self.device),
                self.states[idx].to(self.device),
            ),
            "trajectory": self.trajectories[idx].to(self.device),
            "actions": self.actions[idx].to(self.device),
        }


def _random_shift(pixels: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """Translate each sample's views together by up to ``pad`` pixels (edge-replicated), DrQ-style."""
    b, v, c, h, w = pixels.shape
    padded = torch.nn.functional.pad(pixels.flatten(1, 2), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator)
    out = torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets.tolist())])
    return out.view(b, v, c, h, w)


def load_dataset(cfg: TrainConfig, config: OasisConfig) -> tuple[DemonstrationDataset, list[str]]:
    """The dataset with the model's cameras (renamed through ``camera_map``), resized to the model's size; and
    the dataset's names of the model's cameras, in the model's order."""
    strangers = sorted(set(cfg.camera_map) - set(config.cameras))
    if strangers:
        raise ValueError(
            f"camera_map (--camera-map MODEL=DATASET) names {strangers}, which are not cameras of the "
            f"model (it takes {list(config.cameras)})"
        )
    dataset_cameras = [cfg.camera_map.get(name, name) for name in config.cameras]
    extrinsic = load_extrinsic(cfg.extrinsic) if cfg.extrinsic else None
    dataset = DemonstrationDataset(
        cfg.dataset,
        cameras=dataset_cameras,
        trajectory_camera=cfg.camera_map.get(config.trajectory_frame, config.trajectory_frame),
        extrinsic=extrinsic,
        action_frame=cfg.action_frame,
        chunk_size=config.heads.chunk_size,
        resize=lambda image: resize_image(image, config.image_size).permute(1, 2, 0).numpy(),
        pose_source=cfg.pose_source,
        successful_only=cfg.episodes == "successful",
    )
    return dataset, dataset_cameras


def trajectory_scale(trajectories: np.ndarray) -> torch.Tensor:
    """(N, H, 6) camera-frame targets -> (6,) their spread per dim (std, at least 1 mm / 1 mrad)."""
    spread = trajectories.reshape(-1, trajectories.shape[-1]).astype(np.float64).std(axis=0)
    return torch.from_numpy(np.maximum(spread, 1e-3).astype(np.float32))
