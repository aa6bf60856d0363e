"""Heartbeat consumer (per-node timeout, boot-up detection) and the master's heartbeat producer.

The canopen package has no heartbeat-timeout callback, so this watches every node's
0x700+n frames against its consumer time (2.5 × drives.heartbeat_ms) on the injectable clock.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable

from drivers.events import Event, EventKind, EventStream
from drivers.nmt import HEARTBEAT_BASE, NmtState, state_name


class HeartbeatConsumer:
    """Tracks each watched node's last heartbeat and NMT state; publishes changes, losses and boot-ups."""

    def __init__(self, nodes: Iterable[int], timeout_s: float, events: EventStream) -> None:
        self.nodes = tuple(nodes)
        self.timeout_s = timeout_s
        self._events = events
        self.last_seen: dict[int, float | None] = {n: None for n in self.nodes}
        self.state: dict[int, int | None] = {n: None for n in self.nodes}
        self.lost: set[int] = set()
        self.bootups: dict[int, int] = {n: 0 for n in self.nodes}
        self.watching = True
        self.running: set[int] = set()  # nodes started by the master: a boot-up there is a fault
        self._next_expiry = float("inf")

    def on_frame(self, node: int, data: bytes | bytearray, now: float) -> Event | None:
        """Handle one 0x700+node frame received at `now`; returns the event it caused, if any."""
        if node not in self.last_seen or len(data) < 1:
            return None
        st = data[0] & 0x7F
        self.last_seen[node] = now
        expiry = now + self.timeout_s
        if expiry < self._next_expiry:
            self._next_expiry = expiry
        prev = self.state[node]
        self.state[node] = st
        ev: Event | None = None
        if node in self.lost:
            self.lost.discard(node)
            ev = self._events.publish(Event(now, node, EventKind.HEARTBEAT_BACK, f"heartbeat back ({state_name(st)})"))
        if st == NmtState.BOOTUP:
            self.bootups[node] += 1
            fault = node in self.running
            self.running.discard(node)
            detail = "boot-up while running: node rebooted, its state is lost" if fault else "boot-up"
            return self._events.publish(Event(now, node, EventKind.BOOTUP, detail, {"fault": fault}))
        if prev != st:
            ev = self._events.publish(Event(now, node, EventKind.NMT_STATE,
                                            f"{state_name(prev) if prev is not None else 'unknown'} -> "
                                            f"{state_name(st)}",
                                            {"state": st}))
        return ev

    def check(self, now: float) -> list[Event]:
        """Publish HEARTBEAT_LOST for every watched node silent past its consumer time."""
        if not self.watching or now < self._next_expiry:
            return []
        out: list[Event] = []
        nxt = float("inf")
        for n, t in self.last_seen.items():
            if t is None:
                continue
            exp = t + self.timeout_s
            if now >= exp:
                if n not in self.lost:
                    self.lost.add(n)
                    out.append(self._events.publish(Event(
                        now, n, EventKind.HEARTBEAT_LOST,
                        f"no heartbeat for {(now - t) * 1000:.0f} ms (consumer time {self.timeout_s * 1000:.0f} ms)")))
            elif exp < nxt:
                nxt = exp
        self._next_expiry = nxt
        return out

    def seen(self) -> set[int]:
        """Nodes that sent at least one heartbeat or boot-up."""
        return {n for n, t in self.last_seen.items() if t is not None}

    def forget(self, node: int) -> None:
        """Stop expecting heartbeats from node until it sends one again (e.g. after a reset)."""
        self.last_seen[node] = None
        self.lost.discard(node)


class HeartbeatProducer:
    """The master's own heartbeat (0x700 + master_node_id), sent when due by whoever pumps the bus."""

    def __init__(self, node_id: int, period_s: float, send: Callable[[int, bytes], object],
                 state: int = NmtState.OPERATIONAL) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"master_node_id must be 1..127, got {node_id}")
        self.cob_id = HEARTBEAT_BASE + node_id
        self.period_s = period_s
        self.state = int(state)
        self._send = send
        self.next_due: float | None = None
        self.enabled = period_s > 0
        self.sent = 0
        self.last_sent_at: float | None = None
        self._longest_silence_s = 0.0   # since the last take_silence()

    def service(self, now: float) -> bool:
        """Send one heartbeat if due (no burst catch-up after a stall); True if one was sent."""
        if not self.enabled:
            return False
        if self.next_due is not None and now < self.next_due:
            return False
        self._send(self.cob_id, bytes((self.state,)))
        self.sent += 1
        if self.last_sent_at is not None:
            self._longest_silence_s = max(self._longest_silence_s, now - self.last_sent_at)
        self.last_sent_at = now
        nd = (self.next_due or now) + self.period_s
        self.next_due = nd if nd > now else now + self.period_s
        return True

    def forget(self) -> None:
        """A new start (enabled again, a run begins): earlier silences are none of the drives' concern now."""
        self.last_sent_at = None
        self._longest_silence_s = 0.0

    def take_silence(self, now: float) -> float:
        """The longest time without our heartbeat since the previous call, the one still open at `now`
        included (0 before the first heartbeat): what the drives' 0x1016 consumers have had to bear."""
        open_s = now - self.last_sent_at if self.enabled and self.last_sent_at is not None else 0.0
        longest, self._longest_silence_s = max(self._longest_silence_s, open_s), 0.0
        return longest
