"""EMCY consumer: `[code u16][error register u8][5 bytes]` on 0x080+n decoded into events.

Code 0x0000 is "error reset / no error" (not a fault); any other code is a fault of that node.
"""
from __future__ import annotations

from collections.abc import Iterable

from drivers.events import Event, EventKind, EventStream
from drivers.protocol import EMCY_BASE, decode_emcy as _decode, emcy_text

__all__ = ["EMCY_BASE", "EmcyConsumer", "decode_emcy", "emcy_text"]


def decode_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """(code, error register, manufacturer bytes); a frame under 3 bytes reads as code 0xFFFF (malformed)."""
    if len(data) < 3:
        return 0xFFFF, 0, bytes(data)
    e = _decode(bytes(data[:8]))
    return e.code, e.register, e.data


class EmcyConsumer:
    """Decodes EMCY frames of the watched nodes into EMCY / EMCY_RESET events; keeps the last code."""

    def __init__(self, nodes: Iterable[int], events: EventStream) -> None:
        self._events = events
        self.last: dict[int, tuple[int, int] | None] = {n: None for n in nodes}
        self.count = 0

    def on_frame(self, node: int, data: bytes | bytearray, now: float) -> Event | None:
        """Handle one 0x080+node frame; returns the published event (None for unwatched nodes)."""
        if node not in self.last:
            return None
        self.count += 1
        code, reg, msef = decode_emcy(data)
        self.last[node] = (code, reg)
        if code == 0:
            return self._events.publish(Event(now, node, EventKind.EMCY_RESET, "error reset",
                                              {"code": 0, "register": reg}))
        return self._events.publish(Event(
            now, node, EventKind.EMCY, f"EMCY 0x{code:04X} {emcy_text(code)} (error register 0x{reg:02X})",
            {"code": code, "register": reg, "manufacturer": msef.hex()}))
