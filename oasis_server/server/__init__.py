"""The inference server: FastAPI routes (app), sessions and their mailboxes (session), the inference worker
(worker), the openpi-compatible endpoint (openpi) and the settings (config). Import ``app`` for the runner;
this package itself stays light so the CLI can refuse bad arguments before torch is imported."""

from oasis_server.server.config import OpenpiKeys, ServerSettings

__all__ = ["OpenpiKeys", "ServerSettings"]
