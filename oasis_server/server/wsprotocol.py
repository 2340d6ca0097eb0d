"""uvicorn's websockets-sansio protocol, except that a connection it fails ends with a close the client can read."""

from __future__ import annotations

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

# How long a failed connection goes on reading (and discarding) the client's bytes so that it can read the
# close frame; the client's TCP close normally ends it sooner.
LINGER_S = 2.0


class LingeringCloseProtocol(WebSocketsSansIOProtocol):
    """Fails a connection (a frame over ``ws_max_size``: 1009; one breaking the protocol: 1002) with a lingering close.

    uvicorn closes the socket right after the close frame, with the rest of the client's oversized frame unread;
    the kernel then answers the client's next bytes with a TCP reset, which mostly destroys the close frame
    before the client reads it. Here the close frame is followed by a half-close, and the client's bytes are
    read and dropped until it closes too or ``LINGER_S`` pass.
    """

    lingering = False

    def data_received(self, data: bytes) -> None:
        if not self.lingering:
            super().data_received(data)

    def handle_parser_exception(self) -> None:
        close = self.conn.close_sent
        assert close is not None, "the WebSocket layer failed the connection without a close frame"
        self.queue.put_nowait({"type": "websocket.disconnect", "code": close.code, "reason": close.reason})
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        self.lingering = True
        if self.transport.can_write_eof():
            self.transport.write_eof()
        if self.read_paused:
            self.read_paused = False
            self.transport.resume_reading()
        # connection_lost (the client's close) cancels the timer; the app returning leaves it running
        self.close_timer = self.loop.call_later(LINGER_S, self.transport.close)
