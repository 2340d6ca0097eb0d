"""Server settings: one frozen dataclass, validated when built."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

MIB = 1 << 20


# How an openpi client's numbers read. oasis: our 7 state values (base-frame position, axis-angle, gripper 0
# open..1 closed) and the reply's gripper as the checkpoint declares it. libero: LIBERO's 8 state values
# (end-effector position, axis-angle, the two finger joints of its Panda gripper) and the reply's gripper in
# LIBERO's convention, -1 open .. +1 closed.
OPENPI_LAYOUTS = ("oasis", "libero")
OPENPI_FILE_KEYS = ("images", "state", "layout", "prompt")  # prompt is optional

# openpi's DROID example sends joint positions and executes every chunk as 10 joint velocities + a gripper
# position: nothing in an end-effector policy's output may be executed that way.
DROID_REFUSAL = (
    "openpi's DROID example cannot be served: it sends joint positions and executes 10x8 chunks of joint "
    "velocities + gripper position, while this server takes an end-effector pose and returns end-effector "
    "motions; drive a DROID Franka with oasis-robot --robot franka instead"
)
DROID_STATE_KEY = "observation/joint_position"  # DROID's joint positions: no end-effector pose


@dataclass(frozen=True)
class OpenpiKeys:
    """Which keys of an openpi observation map feed the policy, and how state and gripper read (``layout``).

    ``images`` pairs openpi keys with the served cameras in order (the first key feeds the first camera of the
    checkpoint). The defaults are openpi's LIBERO example (preset ``libero``).
    """

    name: str = "libero"  # the preset, or "file NAME" for a layout read from a file
    images: tuple[str, ...] = ("observation/image", "observation/wrist_image")
    state: str = "observation/state"
    layout: str = "libero"  # one of OPENPI_LAYOUTS
    prompt: str = "prompt"

    def __post_init__(self) -> None:
        keys = [*self.images, self.state, self.prompt]
        if not self.images or not all(isinstance(k, str) and k for k in keys):
            raise ValueError("'images' (a list), 'state' and 'prompt' must be non-empty strings")
        if len(set(keys)) != len(keys):
            raise ValueError(f"each key may feed one input only, got {keys}")
        if self.state == DROID_STATE_KEY:
            raise ValueError(f"'state': '{DROID_STATE_KEY}' holds DROID's joint positions, not a pose")
        if self.layout not in OPENPI_LAYOUTS:
            raise ValueError(f"'layout' must be one of {list(OPENPI_LAYOUTS)}, got {self.layout!r}")

    @classmethod
    def from_spec(cls, spec: str) -> OpenpiKeys:
        """A preset (``libero``) or a YAML/JSON file with ``images``, ``state``, ``layout`` and ``prompt``."""
        if spec == "droid":
            raise ValueError(DROID_REFUSAL)
        if spec in OPENPI_PRESETS:
            return OPENPI_PRESETS[spec]
        path = Path(spec)
        if not path.is_file():
            raise ValueError(f"'{spec}' is neither a preset ({', '.join([*OPENPI_PRESETS, 'droid'])}) nor a file")
        try:
            layout = yaml.safe_load(path.read_text())
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            reason = " ".join(str(exc).split())  # YAML's messages span lines: the error stays one line
            raise ValueError(f"{path}: not a readable YAML/JSON file: {reason}") from None
        expected = "expected a map with images (list), state, layout (oasis|libero) and optionally prompt"
        if not isinstance(layout, dict):
            raise ValueError(f"{path}: {expected}, got {type(layout).__name__}")
        unknown = sorted(str(k) for k in layout if k not in OPENPI_FILE_KEYS)
        missing = [k for k in OPENPI_FILE_KEYS[:3] if k not in layout]
        if unknown or missing:
            problem = f"unknown key '{unknown[0]}'" if unknown else f"missing '{missing[0]}'"
            raise ValueError(f"{path}: {problem} ({expected})")
        if not isinstance(layout["images"], list):
            raise ValueError(f"{path}: 'images' must be a list of keys, got {type(layout['images']).__name__}")
        try:
            return cls(name=f"file {path.name}", **{**layout, "images": tuple(layout["images"])})
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    def describe(self, cameras: list[str]) -> dict[str, Any]:
        """The layout as the hello (and so ``/metadata``) lists it: which key feeds which input."""
        return {
            "keys": self.name,
            "images": dict(zip(self.images, cameras, strict=False)),
            "state": self.state,
            "layout": self.layout,
            "prompt": self.prompt,
        }


OPENPI_PRESETS = {"libero": OpenpiKeys()}


def token_or_env(token: str | None) -> str | None:
    """The token a server was given, else ``OASIS_TOKEN`` from the environment; None (no auth) when neither."""
    return token or os.environ.get("OASIS_TOKEN") or None


@dataclass(frozen=True)
class ServerSettings:
    """Everything ``oasis-serve`` can be told, with the defaults of the CLI."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    insecure: bool = False  # allow a non-loopback bind without a token
    rate_hz: float = 20.0  # at most this many streaming inferences per session per second
    max_sessions: int = 8
    max_batch: int = 8
    max_frame_bytes: int = 8 * MIB
    max_image_side: int = 4096  # pixels; a JPEG claiming more is refused before it is decoded
    max_sync_pending: int = 8  # sync frames of one session waiting for their replies
    drain_timeout_s: float = 10.0  # SIGTERM: how long the sessions get to close
    request_timeout_s: float = 10.0  # a connection's request (or WebSocket upgrade) must be complete by then
    max_connections_per_ip: int = 32  # open connections from one client address; robots behind a NAT share one
    openpi: OpenpiKeys = field(default_factory=OpenpiKeys)
    instance: str | None = None  # which server of several this is (a fleet's replica), after the hello's name

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port {self.port} is not in 0..65535")
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        for name in ("max_sessions", "max_batch", "max_frame_bytes", "max_image_side", "max_sync_pending"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"request_timeout_s must be positive, got {self.request_timeout_s}")
        if self.max_connections_per_ip < 1:
            raise ValueError(f"max_connections_per_ip must be at least 1, got {self.max_connections_per_ip}")
        if self.token is not None and not self.token:
            raise ValueError("token must not be empty (leave it unset for no auth)")

    def check_bind_safety(self) -> None:
        """Refuse to expose an unauthenticated server beyond this machine unless told ``insecure``."""
        if self.token is None and not self.insecure and not is_loopback(self.host):
            raise ValueError(
                f"refusing to bind {self.host} without a token: anyone on the network could drive the robot. "
                "Set --token (or OASIS_TOKEN), bind 127.0.0.1, or pass --insecure"
            )


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a hostname other than localhost may resolve anywhere
