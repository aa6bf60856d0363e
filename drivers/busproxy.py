"""A python-can bus in front of another bus object: the one base of the project's bus wrappers.

`ProxyBus` is a `can.BusABC` whose back end is another bus object, `inner`. Its `recv` is python-can's
own, so the timeout and the filtering are done once, there. A wrapper overrides the small hooks only,
as python-can's back ends do: `send(msg, timeout)` and `_recv_internal(timeout)`, each calling the
proxy's own to reach `inner`. What a wrapper does not override (`state`, `channel_info`, `fileno`, a
back end's own attributes such as `socket`) is the inner bus's.

The wrappers built on it: the CAN log's copy of every frame (bridge/buslog.py `LoggedBus`), the
injected send failures and the lockstep rig of the tests (bridge/demo.py `FlakyBus`, `LockstepBus`),
and the commissioning scan's note of every heartbeat (tools/commission/connect.py `WatchBus`).
"""
from __future__ import annotations

from typing import Any

import can


class ProxyBus(can.BusABC):
    """Every frame to and from `inner`, through `send` and `_recv_internal` (see the module doc).

    `owns_inner`: `shutdown` shuts `inner` down too (a proxy put in front of a bus for a while, such as
    a fault injector, does not). A proxy never warns at garbage collection: the bus to close is `inner`,
    which python-can watches itself."""

    def __init__(self, inner: can.BusABC, *, owns_inner: bool = True) -> None:
        self.inner = inner
        self.owns_inner = owns_inner
        super().__init__(channel=self.channel_info)

    @property
    def channel_info(self) -> str:  # type: ignore[override]  # a class attribute in BusABC, the inner bus's here
        """The inner bus's description."""
        return str(getattr(self.inner, "channel_info", "bus"))

    @property
    def state(self) -> can.BusState:
        """The inner bus's state (python-can's, where its back end reports one)."""
        return self.inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.inner.state = new_state

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the inner bus."""
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """One frame from the inner bus (which filtered it already), or None after `timeout`."""
        return self.inner.recv(timeout), True

    def fileno(self) -> int:
        """The inner bus's file descriptor."""
        return self.inner.fileno()

    def shutdown(self) -> None:
        """Mark this proxy shut down; shut `inner` down too when it owns it."""
        if self._is_shutdown:
            return
        super().shutdown()
        if self.owns_inner:
            self.inner.shutdown()

    def __getattr__(self, name: str) -> Any:
        if name == "inner":        # not set yet (a failed __init__): no recursion through it
            raise AttributeError(name)
        return getattr(self.inner, name)

    def __del__(self) -> None:
        """Nothing: the inner bus is what needs closing, and python-can warns of that one itself."""
