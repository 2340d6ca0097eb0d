"""Connection limits uvicorn lacks: a deadline for each request, and a cap on connections per client address.

uvicorn's only timer on a connection is its keep-alive timeout, which starts after a response and stops at the
first byte of the next request: a client that sends part of a request (or of a WebSocket upgrade) and then
nothing is held forever, and any client could open connections until the process runs out of file descriptors.
:func:`guarded_protocols` returns uvicorn's h11 protocol and the lingering-close WebSocket protocol
(:mod:`oasis_server.server.wsprotocol`) with both limits added.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from oasis_server.server.wsprotocol import LingeringCloseProtocol

log = logging.getLogger("oasis_server.limits")

_REFUSAL_BODY = b"too many connections from this address (--max-connections-per-ip)\n"
# The answer to a connection over the per-address cap, whatever its request.
TOO_MANY_CONNECTIONS = (
    b"HTTP/1.1 429 Too Many Requests\r\nContent-Type: text/plain; charset=utf-8\r\nConnection: close\r\n"
    b"Content-Length: %d\r\n\r\n%s" % (len(_REFUSAL_BODY), _REFUSAL_BODY)
)
REFUSED_LINGER_S = 1.0  # a refused connection waits this long at most for its request before it is closed
# The client's request is still arriving while h11 is in one of these states.
_RECEIVING = (h11.IDLE, h11.SEND_BODY)


class ConnectionCounter:
    """Open connections per client address; ``admit`` refuses one more than ``limit``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._open: dict[str, set[asyncio.BaseTransport]] = {}
        self._crowded: set[str] = set()  # addresses warned about, until they drop below the limit

    def admit(self, address: str, transport: asyncio.BaseTransport) -> bool:
        connections = self._open.setdefault(address, set())
        if len(connections) < self.limit:
            connections.add(transport)
            return True
        if address not in self._crowded:
            # Once per crowding: robots behind one NAT share an address, so this may be the fleet, not an attack.
            self._crowded.add(address)
            log.warning("refusing connections from %s: %d open already (--max-connections-per-ip)", address, self.limit)
        return False

    def release(self, address: str, transport: asyncio.BaseTransport) -> None:
        """Idempotent: an upgraded connection is released by its WebSocket protocol, not the HTTP one."""
        connections = self._open.get(address, set())
        connections.discard(transport)
        if len(connections) < self.limit:
            self._crowded.discard(address)
        if not connections:
            self._open.pop(address, None)


def guarded_protocols(
    request_timeout_s: float, max_per_address: int
) -> tuple[type[H11Protocol], type[LingeringCloseProtocol]]:
    """HTTP and WebSocket protocol classes for one server, sharing one :class:`ConnectionCounter`.

    A connection must deliver a complete request (a WebSocket: its whole upgrade request) within
    ``request_timeout_s`` of opening, or of the first byte of its next request on a kept-alive connection, else
    it is closed without an answer. A connection from an address that has ``max_per_address`` open already gets
    a 429 as soon as (the first part of) its request arrives, and is closed; without a request within
    ``REFUSED_LINGER_S`` it is closed without one.
    """
    counter = ConnectionCounter(max_per_address)

    class GuardedH11Protocol(H11Protocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._deadline: asyncio.TimerHandle | None = None
            self._refused = False

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if self.client is None or counter.admit(self.client[0], transport):
                self._arm(request_timeout_s)
                return
            # Answered once the request has arrived (or closed after a moment without it): closing with the
            # request unread would reset the connection, and the client might never see the answer.
            self._refused = True
            self._arm(min(REFUSED_LINGER_S, request_timeout_s))

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            if self.client is not None:
                counter.release(self.client[0], self.transport)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if self._refused:
                self.transport.write(TOO_MANY_CONNECTIONS)  # whatever the request was: it is dropped unparsed
                self.transport.close()
                return
            super().data_received(data)
            upgraded = self.transport.get_protocol() is not self
            if upgraded or self.conn.their_state not in _RECEIVING:
                self._disarm()  # the request is complete (or the connection is done): the app has it now
            elif self._deadline is None:
                self._arm(request_timeout_s)  # the first bytes of the next request on a kept-alive connection

        def _arm(self, delay_s: float) -> None:
            self._deadline = self.loop.call_later(delay_s, self._timed_out)

        def _disarm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _timed_out(self) -> None:
            self._deadline = None
            if not self.transport.is_closing():
                self.transport.close()

    class GuardedWebSocketProtocol(LingeringCloseProtocol):
        """Releases the address's slot that the HTTP protocol took before the upgrade."""

        def connection_lost(self, exc: Exception | None) -> None:
            if self.client is not None:
                counter.release(self.client[0], self.transport)
            super().connection_lost(exc)

    return GuardedH11Protocol, GuardedWebSocketProtocol
