"""What a trained model's checkpoint records about its cameras: names, trajectory frame, extrinsic, intrinsics."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from oasis_server.model.config import OasisConfig
from oasis_server.train.dataset import DemonstrationDataset


def scale_intrinsics(intrinsics: np.ndarray, height: int, width: int, size: int) -> np.ndarray:
    """K of a (height x width) image resized (no crop) to size x size, pixel centres kept aligned."""
    sx, sy = size / width, size / height
    k = np.asarray(intrinsics, dtype=np.float64).copy()
    k[0, 0] *= sx
    k[1, 1] *= sy
    k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


def camera_record(config: OasisConfig, dataset: DemonstrationDataset, dataset_cameras: Sequence[str]) -> dict[str, Any]:
    """The checkpoint's ``oasis.cameras``: names, trajectory frame, its training extrinsic, intrinsics at image_size.

    Only cameras with a fixed pose get an extrinsic (a wrist camera moves with the hand).
    """
    by_name = {cam.name: cam for cam in dataset.cameras}
    extrinsics: dict[str, list[list[float]]] = {}
    intrinsics: dict[str, list[list[float]]] = {}
    for model_name, dataset_name in zip(config.cameras, dataset_cameras):
        cam = by_name[dataset_name]
        if model_name == config.trajectory_frame:
            extrinsics[model_name] = np.asarray(dataset.extrinsic, dtype=np.float64).tolist()
        elif cam.extrinsic is not None:
            extrinsics[model_name] = cam.extrinsic.tolist()
        if cam.intrinsics is not None:
            intrinsics[model_name] = scale_intrinsics(cam.intrinsics, cam.height, cam.width, config.image_size).tolist()
    return {
        "names": list(config.cameras),
        "trajectory_frame": config.trajectory_frame,
        "extrinsics": extrinsics,
        "intrinsics": intrinsics,
    }
