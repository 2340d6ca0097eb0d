"""Server settings: one frozen dataclass, validated when built."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field

MIB = 1 << 20


@dataclass(frozen=True)
class OpenpiKeys:
    """Which keys of an openpi observation map feed the policy.

    ``images`` pairs openpi keys with the served cameras in order (the first key feeds the first camera of the
    checkpoint); the defaults are openpi's LIBERO keys.
    """

    images: tuple[str, ...] = ("observation/image", "observation/wrist_image")
    state: str = "observation/state"
    prompt: str = "prompt"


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
