"""The inference server: FastAPI routes (app), sessions and their mailboxes (mailbox), the inference worker
(worker), what the handlers share (context), the connection loop and its writer (connection), the native
protocol (native) and the openpi-compatible endpoint (openpi) with their observation checks (observation) and
Rerun glue (visualise), connection limits (limits, wsprotocol) and the settings (config). Import ``app`` for
the runner; this package itself stays light so the CLI can refuse bad arguments before torch is imported."""

from oasis_server.server.config import OpenpiKeys, ServerSettings

__all__ = ["OpenpiKeys", "ServerSettings"]
