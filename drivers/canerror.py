"""CAN error states in tiers: what an error frame or the controller's state means for the run.

A CAN controller moves between error-active, error-warning (a counter ≥ 96), error-passive (a
counter ≥ 128) and bus-off (transmit counter ≥ 256), driven by its transmit and receive error
counters (TEC, REC; ISO 11898-1). This module keeps that state for one bus and says what
each change is worth:

- error-warning, the return to error-active, a controller restart, single bus errors: an event and
  a counter, no stop (a long cable or one noisy frame does this; the frames still get through);
- error-passive sustained longer than `passive_limit_s`: a fault (`bus_error`), stopped on the
  synchronised ramp, since frames still get through but the bus is degrading;
- bus-off: a fault (`bus_off`); the controller no longer takes part in the bus, so from then on the
  master sends nothing on it and the drives' own watches (heartbeat consumer 0x1016, SYNC loss)
  stop them on their quick-stop profile.

Where the state is read from:
- SocketCAN error frames (`can/error.h`): the class in the CAN id, the controller detail in data[1],
  the counters in data[6]/data[7] (class CAN_ERR_CNT). Only frames of a socketcan bus are decoded
  this way: other interfaces' error frames are counted as bus errors, never given SocketCAN meanings;
- python-can's `bus.state` where the interface reports one (`BusState.ACTIVE`, `PASSIVE`, `ERROR` =
  bus-off). `BusState` has no warning state, so there the warning tier cannot be seen.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import can

# SocketCAN error classes (linux/can/error.h), in the CAN id of an error frame
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# controller detail, data[1] of a CAN_ERR_CRTL frame
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

ERROR_CLASS_TEXT = {
    CAN_ERR_TX_TIMEOUT: "TX timeout", CAN_ERR_LOSTARB: "lost arbitration", CAN_ERR_CRTL: "controller problem",
    CAN_ERR_PROT: "protocol violation", CAN_ERR_TRX: "transceiver status", CAN_ERR_ACK: "no ACK on transmission",
    CAN_ERR_BUSOFF: "bus-off", CAN_ERR_BUSERROR: "bus error", CAN_ERR_RESTARTED: "controller restarted",
}
CONTROLLER_TEXT = {
    CAN_ERR_CRTL_RX_OVERFLOW: "RX buffer overflow", CAN_ERR_CRTL_TX_OVERFLOW: "TX buffer overflow",
    CAN_ERR_CRTL_RX_WARNING: "RX error warning", CAN_ERR_CRTL_TX_WARNING: "TX error warning",
    CAN_ERR_CRTL_RX_PASSIVE: "RX error-passive", CAN_ERR_CRTL_TX_PASSIVE: "TX error-passive",
    CAN_ERR_CRTL_ACTIVE: "back to error-active",
}


class Tier(enum.IntEnum):
    """The controller's error state, worst last."""

    ACTIVE = 0
    WARNING = 1
    PASSIVE = 2
    BUS_OFF = 3


@dataclass(frozen=True)
class ErrorReading:
    """What one error frame says: the tier it reports (None: no change said), counters, and text."""

    tier: Tier | None
    tec: int | None
    rec: int | None
    restarted: bool
    text: str


def describe_socketcan_error(msg: can.Message) -> str:
    """Text of a SocketCAN error frame: its classes and, for controller problems, the detail."""
    cls = msg.arbitration_id & 0x1FFFFFFF
    parts = [t for bit, t in ERROR_CLASS_TEXT.items() if cls & bit]
    if cls & CAN_ERR_CRTL and len(msg.data) > 1:
        parts += [t for bit, t in CONTROLLER_TEXT.items() if msg.data[1] & bit]
    if cls & CAN_ERR_CNT and len(msg.data) >= 8:
        parts.append(f"TEC {msg.data[6]} REC {msg.data[7]}")
    return ", ".join(parts) or f"error frame 0x{cls:X}"


def _controller_tier(detail: int) -> Tier | None:
    """The tier a CAN_ERR_CRTL detail byte reports, worst first; None when it reports none."""
    if detail & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
        return Tier.PASSIVE
    if detail & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
        return Tier.WARNING
    if detail & CAN_ERR_CRTL_ACTIVE:
        return Tier.ACTIVE
    return None


def decode_socketcan_error(msg: can.Message) -> ErrorReading:
    """A SocketCAN error frame as a tier change, counters and text (can/error.h meanings)."""
    cls = msg.arbitration_id & 0x1FFFFFFF
    data = bytes(msg.data)
    tier: Tier | None = None
    if cls & CAN_ERR_BUSOFF:
        tier = Tier.BUS_OFF
    elif cls & CAN_ERR_CRTL and len(data) > 1:
        tier = _controller_tier(data[1])
    tec, rec = (data[6], data[7]) if cls & CAN_ERR_CNT and len(data) >= 8 else (None, None)
    return ErrorReading(tier, tec, rec, bool(cls & CAN_ERR_RESTARTED), describe_socketcan_error(msg))


def tier_of_bus_state(state: Any) -> Tier | None:
    """python-can's `BusState` as a tier (ERROR is bus-off); None for anything else."""
    name = getattr(state, "name", None)
    return {"ACTIVE": Tier.ACTIVE, "PASSIVE": Tier.PASSIVE, "ERROR": Tier.BUS_OFF}.get(name or "")


@dataclass
class BusHealth:
    """Counters of one bus's error states over a run (the summary's and telemetry's `bus errors` row)."""

    error_frames: int = 0
    bus_errors: int = 0          # error frames that report no tier change (protocol, ACK, ...)
    warnings: int = 0            # entries into error-warning
    passive: int = 0             # entries into error-passive
    back_to_active: int = 0
    restarts: int = 0
    bus_off: int = 0
    tec_max: int = 0
    rec_max: int = 0

    def brief(self) -> str:
        """The running counters, short (carried in every bus-state event for telemetry)."""
        return (f"{self.error_frames} error frames, {self.warnings} warning, {self.passive} passive, "
                f"{self.bus_off} bus-off")

    def text(self) -> str:
        """One line for the summary."""
        counters = f", TEC max {self.tec_max}, REC max {self.rec_max}" if self.tec_max or self.rec_max else ""
        return (f"{self.error_frames} error frames: {self.warnings} warning, {self.passive} passive, "
                f"{self.bus_off} bus-off, {self.back_to_active} back to active, {self.restarts} restarts, "
                f"{self.bus_errors} other{counters}")


@dataclass(frozen=True)
class TierChange:
    """What `BusErrorState` reports to its owner: the new tier, why, and whether it is a fault now."""

    tier: Tier
    text: str
    fault: str | None            # None, "bus_error" (error-passive past its limit) or "bus_off"


class BusErrorState:
    """The error tier of one bus, from its error frames and/or `bus.state`, with the passive timer.

    `on_error_frame` and `on_bus_state` return the changes worth an event; `check(now)` returns the
    `bus_error` fault once error-passive has lasted longer than `passive_limit_s`. Cheap, no I/O:
    called on the bus owner's thread.
    """

    def __init__(self, passive_limit_s: float, *, socketcan: bool) -> None:
        self.passive_limit_s = float(passive_limit_s)
        self.socketcan = socketcan
        self.tier = Tier.ACTIVE
        self.passive_since: float | None = None
        self.passive_faulted = False
        self.health = BusHealth()
        self._last_state: Tier | None = Tier.ACTIVE

    def on_error_frame(self, msg: can.Message, now: float) -> list[TierChange]:
        """One error frame: counted; on socketcan decoded into a tier change (others: a bus error)."""
        h = self.health
        h.error_frames += 1
        if not self.socketcan:
            h.bus_errors += 1
            return [TierChange(self.tier, f"error frame 0x{msg.arbitration_id:X} (interface-specific)", None)]
        r = decode_socketcan_error(msg)
        if r.tec is not None:
            h.tec_max, h.rec_max = max(h.tec_max, r.tec), max(h.rec_max, r.rec or 0)
        out = []
        if r.restarted:
            out.extend(self.restarted(r.text, now))
        if r.tier is not None:
            out.extend(self._enter(r.tier, r.text, now))
        elif not r.restarted:
            h.bus_errors += 1
            out.append(TierChange(self.tier, r.text, None))
        return out

    def on_bus_state(self, state: Any, now: float) -> list[TierChange]:
        """python-can's `bus.state`, polled: only a change since the last poll counts (interfaces that
        do not report a state always say ACTIVE, which must not undo what error frames said), and it
        has no warning state."""
        tier = tier_of_bus_state(state)
        changed, self._last_state = tier != self._last_state, tier
        if not changed or tier is None or tier == self.tier or (tier == Tier.ACTIVE and self.tier == Tier.WARNING):
            return []
        return self._enter(tier, f"controller state {getattr(state, 'name', state)}", now)

    def restarted(self, text: str, now: float) -> list[TierChange]:
        """The controller was restarted (after bus-off): error-active again, counted as a restart."""
        self.health.restarts += 1
        return self._enter(Tier.ACTIVE, text, now, restarted=True)

    def check(self, now: float) -> list[TierChange]:
        """The passive timer: `bus_error` once error-passive has lasted past its limit."""
        if self.passive_since is None or self.passive_faulted:
            return []
        lasted = now - self.passive_since
        if lasted < self.passive_limit_s:
            return []
        self.passive_faulted = True
        return [TierChange(Tier.PASSIVE, f"error-passive for {lasted * 1e3:.0f} ms (limit "
                                         f"{self.passive_limit_s * 1e3:.0f} ms)", "bus_error")]

    def _enter(self, tier: Tier, text: str, now: float, restarted: bool = False) -> list[TierChange]:
        h = self.health
        if self.tier == Tier.BUS_OFF and not restarted:
            return []          # bus-off ends only with a restart
        if tier == self.tier:
            return []
        old, self.tier = self.tier, tier
        if tier == Tier.PASSIVE:
            h.passive += 1
            self.passive_since, self.passive_faulted = now, False
        else:
            self.passive_since = None
        if tier == Tier.WARNING:
            h.warnings += 1
        elif tier == Tier.ACTIVE and old != Tier.BUS_OFF:
            h.back_to_active += 1
        elif tier == Tier.BUS_OFF:
            h.bus_off += 1
            return [TierChange(tier, text, "bus_off")]
        return [TierChange(tier, text, None)] + self.check(now)
