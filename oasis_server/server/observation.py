"""A decoded obs frame checked against the served model (cameras, images, state) and turned into the policy's
Observation; both endpoints use it, so a malformed observation is refused the same way on each."""

from __future__ import annotations

import numpy as np

from oasis_client import wire
from oasis_client.wire import ErrorCode, ProtocolError
from oasis_server.images import check_image, decode_jpeg
from oasis_server.policy import Observation, PolicyMetadata


def observation_from_obs(obs: wire.Obs, instruction: str, metadata: PolicyMetadata, max_side: int) -> Observation:
    """Check a decoded obs frame against the served model and turn it into what the policy eats."""
    missing = [name for name in metadata.cameras if name not in obs.images]
    unknown = [name for name in obs.images if name not in metadata.cameras]
    if missing or unknown:
        problem = f"missing camera(s) {missing}" if missing else f"unknown camera(s) {unknown}"
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"{problem}; this model takes {metadata.cameras}", obs.seq)
    images: dict[str, np.ndarray] = {}
    for name, image in obs.images.items():
        if isinstance(image, wire.Jpeg):
            try:
                image = decode_jpeg(image.data, max_side)
            except ValueError as e:
                raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image '{name}': {e}", obs.seq) from None
        try:
            images[name] = check_image(image, max_side)
        except ValueError as e:
            raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image '{name}' {e}", obs.seq) from None
    if obs.state.shape != (metadata.state_dim,):
        raise ProtocolError(
            ErrorCode.BAD_OBSERVATION,
            f"state must have {metadata.state_dim} values [x, y, z, rx, ry, rz, gripper], got {obs.state.shape[0]}",
            obs.seq,
        )
    return Observation(images=images, state=obs.state, instruction=instruction)


def images_as_received(obs: wire.Obs, observation: Observation) -> dict[str, np.ndarray | bytes]:
    """What the visualiser logs: a JPEG's own bytes, else the checked array the policy sees (no copy)."""
    return {
        name: image.data if isinstance(image, wire.Jpeg) else observation.images[name]
        for name, image in obs.images.items()
    }
