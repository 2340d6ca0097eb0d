"""Camera frames -> the model's pixel inputs, the same arithmetic for serving and training.

Serving (``FrameUploader``): a batch's uint8 frames are copied once into a staging buffer (pinned host memory on
CUDA, so the copy to the device runs asynchronously), go to the device in one transfer per frame size, and are
resized there; ``TowerInputs`` normalises them per tower on the device. Training resizes its stored frames with
``resize_image`` and normalises with the same ``TowerInputs``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from oasis_server.model.config import OasisConfig

_STAGING_BUFFERS = 8  # distinct (frames, height, width) staging shapes kept; serving sees one or two


def resize_pixels(chw: torch.Tensor, size: int, exact_uint8: bool | None = None) -> torch.Tensor:
    """(N, 3, H, W) uint8 -> (N, 3, size, size) float32 levels 0..255: bicubic with antialias, no crop.

    The CPU has an antialiased bicubic kernel for uint8 (it matches PIL to 1 LSB); CUDA's takes floats only, so
    there (``exact_uint8`` False, the default off the CPU) the result is rounded back to whole levels: the model
    sees what the uint8 kernel gives, within 1 LSB.
    """
    if chw.shape[-2:] == (size, size):
        return chw.float()
    if exact_uint8 if exact_uint8 is not None else chw.device.type == "cpu":
        return F.interpolate(chw, size=(size, size), mode="bicubic", antialias=True).float()
    resized = F.interpolate(chw.float(), size=(size, size), mode="bicubic", antialias=True)
    return resized.round_().clamp_(0.0, 255.0)


def resize_image(image: np.ndarray, size: int) -> torch.Tensor:
    """HxWx3 uint8 -> (3, size, size) uint8 on the CPU (training's frames, resized once at load)."""
    chw = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)
    return resize_pixels(chw[None], size, exact_uint8=True)[0].to(torch.uint8)


class FrameUploader:
    """A batch's camera frames -> (B, V, 3, S, S) float32 pixels in [0, 1] on ``device``."""

    def __init__(self, size: int, device: torch.device) -> None:
        self.size = size
        self.device = device
        self._pin = device.type == "cuda"
        self._staging: OrderedDict[tuple[int, int, int], torch.Tensor] = OrderedDict()

    def _staging_buffer(self, count: int, height: int, width: int) -> torch.Tensor:
        """A reusable (count, H, W, 3) uint8 host buffer. Reuse is safe: each inference ends by copying its outputs
        to the host, which waits for every transfer queued before it, this buffer's included."""
        key = (count, height, width)
        buffer = self._staging.get(key)
        if buffer is None:
            buffer = torch.empty((count, height, width, 3), dtype=torch.uint8, pin_memory=self._pin)
            self._staging[key] = buffer
            if len(self._staging) > _STAGING_BUFFERS:
                self._staging.popitem(last=False)
        else:
            self._staging.move_to_end(key)
        return buffer

    def __call__(self, frames: Sequence[Sequence[np.ndarray]]) -> torch.Tensor:
        """``frames[b][v]``: HxWx3 uint8 arrays (any size, strides or writability; checked by the caller)."""
        b, v = len(frames), len(frames[0])
        images = [image for views in frames for image in views]
        by_size: dict[tuple[int, int], list[int]] = {}
        for i, image in enumerate(images):
            by_size.setdefault(image.shape[:2], []).append(i)
        pixels = None
        for (height, width), indices in by_size.items():
            staging = self._staging_buffer(len(indices), height, width)
            np.stack([images[i] for i in indices], out=staging.numpy())  # the one host copy
            chw = staging.to(self.device, non_blocking=self._pin).permute(0, 3, 1, 2)
            resized = resize_pixels(chw, self.size)
            if len(by_size) == 1:
                pixels = resized
                break
            if pixels is None:
                pixels = torch.empty((len(images), 3, self.size, self.size), device=self.device)
            pixels[indices] = resized
        assert pixels is not None
        return pixels.div_(255.0).view(b, v, 3, self.size, self.size)


class TowerInputs:
    """[0, 1] pixels (B, V, 3, S, S) -> the model's pixel inputs, normalised per tower as each was trained: the VLM's
    (B, V, 6, S, S) (DINO's then SigLIP's statistics) and the depth model's views (B, V_d, 3, S, S). Serving and
    training both call this one."""

    def __init__(self, config: OasisConfig, device: torch.device | str = "cpu") -> None:
        def stats(values: list[float]) -> torch.Tensor:
            return torch.tensor(values, dtype=torch.float32, device=device).view(1, 1, 3, 1, 1)

        self.dino = (stats(config.featurizer.mean), stats(config.featurizer.std))
        self.siglip = (stats(config.fused_featurizer.mean), stats(config.fused_featurizer.std))
        self.da3 = (stats(config.depth.mean), stats(config.depth.std))
        self.depth_views = [config.cameras.index(v) for v in config.depth_views]

    def __call__(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dino = (pixels - self.dino[0]) / self.dino[1]
        siglip = (pixels - self.siglip[0]) / self.siglip[1]
        depth = (pixels[:, self.depth_views] - self.da3[0]) / self.da3[1]
        return torch.cat([dino, siglip], dim=2), depth
