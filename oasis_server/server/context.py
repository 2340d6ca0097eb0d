"""The serving context: what every connection handler shares (settings, session slots, counters, the worker,
the visualiser), created by the app."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from oasis_client import wire
from oasis_server.policy import PolicyMetadata
from oasis_server.server.config import ServerSettings
from oasis_server.server.mailbox import ServingCounters, SessionTable
from oasis_server.server.monitoring import ConsistencyMetrics
from oasis_server.server.worker import InferenceWorker

if TYPE_CHECKING:
    from oasis_server.viz import InferenceViz


@dataclass
class ServingContext:
    """What every connection handler shares. Created by the app; ``worker`` and ``hello`` exist once ready."""

    settings: ServerSettings
    table: SessionTable
    counters: ServingCounters
    ready: asyncio.Event
    stopping: asyncio.Event
    metadata: PolicyMetadata | None = None
    hello: wire.ServerHello | None = None
    worker: InferenceWorker | None = None
    viz: InferenceViz | None = None  # Rerun visualiser; None when --rerun is off
    viz_step: int = 0  # the next inference's number on the recording's "step" timeline (event loop only)
    compiled_at_ready: int = 0  # torch.compile's frame count once warm (what compiles later is a missed bucket)
    consistency: ConsistencyMetrics = field(default_factory=ConsistencyMetrics)  # the chunks' figures, for /metrics

    async def wait_ready(self) -> bool:
        """Wait until the model is warm (True) or the server is stopping (False)."""
        if not self.ready.is_set() and not self.stopping.is_set():
            waiters = [asyncio.ensure_future(self.ready.wait()), asyncio.ensure_future(self.stopping.wait())]
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            for waiter in waiters:
                waiter.cancel()
        return self.ready.is_set() and not self.stopping.is_set()
