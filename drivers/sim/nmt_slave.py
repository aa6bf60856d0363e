"""NMT and error control of a simulated drive: power-up and the two resets (defaults, stored values,
boot-up frame), the NMT state machine, the heartbeat producer (0x1017) and consumers (0x1016) with the
abort-connection reaction, the SYNC-loss watch, and `tick`, the timers between frames."""
from __future__ import annotations

from typing import Any

from drivers import cia402 as c, protocol as p
from drivers.cia402 import State
from drivers.sim import objects as ob
from drivers.sim.cia402_slave import ENABLED_LIKE
from drivers.sim.pdo_slave import PdoSlave, _Rpdo, _Tpdo

#: the NMT state each state-changing command leads to (the resets reboot instead)
_STATE_AFTER: dict[int, p.NmtState] = {p.NmtCommand.START: p.NmtState.OPERATIONAL,
                                       p.NmtCommand.STOP: p.NmtState.STOPPED,
                                       p.NmtCommand.ENTER_PREOPERATIONAL: p.NmtState.PREOPERATIONAL}


class NmtSlave(PdoSlave):
    """The drive's NMT slave: `boot` (power-up, reset node, reset communication), `on_nmt` for the
    master's commands, heartbeats out and watched, and `tick(now)` for everything timed."""

    consumers: list[list[Any]]      # 0x1016 watch: [node, timeout_s, last_seen|None, expired]
    hb_next: float                  # clock time of the next heartbeat (0x1017)

    # --- boot and reset ------------------------------------------------------------------------
    def _boot_defaults(self, comm_only: bool = False) -> None:
        """Every object at its default (identity from the params, then the stored values), the process
        data and drive-internal state reset; `comm_only` (reset communication): the communication objects
        (0x1000-0x1FFF) only, the rest kept."""
        node = self.node
        prm = self.params
        values: dict[tuple[int, int], int | str] = {}
        for key, e in self.entries.items():
            if comm_only and not 0x1000 <= key[0] < 0x2000:
                continue
            values[key] = ob.default_value(e, node)
        values[(0x1018, 1)] = prm.vendor_id
        values[(0x1018, 2)] = prm.product_code
        values[(0x1018, 3)] = prm.revision
        values[(0x1018, 4)] = prm.serial or self.default_serial
        if not comm_only:
            values[(0x1017, 0)] = prm.heartbeat_ms
            values[(0x607F, 0)] = int(prm.vmax)
            values[(0x6085, 0)] = int(prm.amax)
            values[(0x6083, 0)] = int(min(prm.amax, 13107200))
            values[(0x6084, 0)] = int(min(prm.amax, 13107200))
            values[(0x609A, 0)] = int(min(prm.amax, 1310720))
            values[(0x6081, 0)] = int(min(prm.vmax, 1310720))
            values.update(prm.extra_defaults)
        else:
            values[(0x1017, 0)] = prm.heartbeat_ms
        if self.stored:
            values.update({k: v for k, v in self.stored.items() if not comm_only or 0x1000 <= k[0] < 0x2000})
        if not comm_only:
            self.od = {}
        for key, v in values.items():
            attr = self.attr_entries.get(key)
            if attr:
                setattr(self, attr, v)
            else:
                self.od[key] = v
        if comm_only:
            return
        # process data and drive-internal state
        self.statusword = 0
        self.controlword = 0
        self.prev_controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.mode_display = 0
        self.position_actual = 0
        self.position_demand = 0
        self.velocity_actual = 0
        self.torque_actual = 0
        self.following_error = 0
        self.target_position = 0
        self.digital_inputs = 0
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.encoder_offset = 0
        self.axis.freeze()
        self.motion_time = 0.0
        self.fe_since = None
        self.slow_down = None
        self.limit_active = False
        self.pp_active = False
        self.pp_target = 0.0
        self.pp_ack = False
        self.pp_reached = True
        self.homing_phase = ""
        self.homing_attained = False
        self.homing_error = False

    def boot(self, comm_only: bool = False) -> None:
        """Power-up / reset node (or reset communication): the node id LSS says (drivers/sim/lss_slave.py),
        defaults (plus stored values), 402 transitions 0 and 1, NMT pre-operational, boot-up frame
        0x700+n [0x00] (none while unconfigured)."""
        self.node = self.lss.reset(power_up=not comm_only)
        self._boot_defaults(comm_only=comm_only)
        if not comm_only:
            self.state, t0 = c.on_power_up()
            self._event("402", c.transition_text(t0))
            self.state, t1 = c.on_init_complete(self.state)
            if t1 is not None:
                self._event("402", c.transition_text(t1))
        self.nmt = p.NmtState.PREOPERATIONAL
        self.rpdos = [_Rpdo(n) for n in range(1, 5)]
        self.tpdos = [_Tpdo(n) for n in range(1, 5)]
        for n in range(1, 5):
            self._rebuild_rpdo(n)
            self._rebuild_tpdo(n)
        now = self.clock()
        self.last_sync = None
        self.sync_lost = False
        self.last_motion_wall = now
        self.consumers = []
        self._rebuild_consumers()
        self.hb_next = now + self.heartbeat_ms / 1000.0
        self.sdo.reset()
        self._update_outputs()
        if self.configured:
            self.send(p.heartbeat_cob_id(self.node), b"\x00")
            self._event("nmt", "boot-up")
        else:
            self._event("nmt", "unconfigured (node id 0xFF): LSS only")
        if self.on_reroute:
            self.on_reroute()

    # --- NMT ------------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> None:
        """Apply an NMT command addressed to this node (or to all)."""
        if command == p.NmtCommand.RESET_NODE:
            self.boot()
            return
        if command == p.NmtCommand.RESET_COMMUNICATION:
            self.boot(comm_only=True)
            return
        if not self.configured:
            return
        new = _STATE_AFTER.get(command)
        if new is None or new == self.nmt:
            return
        old = self.nmt
        self.nmt = new
        self._event("nmt", f"{old.name.lower()} -> {new.name.lower()}")
        if old == p.NmtState.OPERATIONAL and self.state is State.OPERATION_ENABLED:
            self._take(State.QUICK_STOP_ACTIVE, 11)  # lost its cyclic master: stop on the ramp
        if new == p.NmtState.OPERATIONAL:
            self._restart_sync()

    # --- heartbeat -------------------------------------------------------------------------------
    def _rebuild_consumers(self) -> None:
        """The 0x1016 watch from the object dictionary; a node still watched keeps when it was last seen."""
        old = {entry[0]: entry for entry in getattr(self, "consumers", [])}
        out = []
        for sub in range(1, 5):
            node, ms = p.decode_consumer_heartbeat(int(self.od.get((0x1016, sub), 0)))
            if node and ms:
                prev = old.get(node)
                out.append([node, ms / 1000.0, prev[2] if prev else None, False])
        self.consumers = out

    def consumer_nodes(self) -> list[int]:
        """Nodes whose heartbeat this drive watches (0x1016)."""
        return [entry[0] for entry in self.consumers]

    def on_heartbeat(self, node: int, data: bytes) -> None:
        """A heartbeat of `node` seen on the bus: re-arm its 0x1016 consumer entry."""
        now = self.clock()
        for entry in self.consumers:
            if entry[0] == node:
                entry[2] = now
                entry[3] = False

    def abort_connection(self, data: bytes) -> None:
        """A communication error (a 0x1016 consumer timed out): EMCY 0x8130, then what 0x6007 (abort
        connection option) says: 0 nothing, 1 fault (the fault reaction), 2 disable voltage, 3 quick stop;
        and what 0x1029:1 (error behaviour) says of the NMT state: 0 pre-operational, 1 none, 2 stopped."""
        option = int(self.abort_connection_option)
        if option:
            self.error_code = p.EMCY_HEARTBEAT
        if option == 1:
            self.fault(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=data)
        else:
            self._emcy(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=data, fault=False)
            if option == 2 and self.state in ENABLED_LIKE:
                self._take(State.SWITCH_ON_DISABLED, 9)       # torque off at once
            elif option == 3 and self.state is State.OPERATION_ENABLED:
                self._take(State.QUICK_STOP_ACTIVE, 11)
            self._update_outputs()
        if self.nmt == p.NmtState.OPERATIONAL and int(self.error_behaviour) in (0, 2):
            self.on_nmt(p.NmtCommand.ENTER_PREOPERATIONAL if int(self.error_behaviour) == 0 else p.NmtCommand.STOP)

    # --- timers ----------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Timers at clock time `now`: heartbeat producer, 0x1016 consumers, SYNC-loss watch,
        motion between SYNCs (PP, homing, stop ramps without a SYNC), event TPDOs, delayed SDO."""
        if not self.powered or not self.configured:
            return
        if self.heartbeat_ms and now >= self.hb_next:
            period = self.heartbeat_ms / 1000.0
            self.hb_next = self.hb_next + period if now - self.hb_next < period else now + period
            if not self.heartbeat_silent:
                self.send(p.heartbeat_cob_id(self.node), p.encode_heartbeat(self.nmt))
        for entry in self.consumers:
            seen = entry[2]
            if seen is not None and not entry[3] and now - seen > entry[1]:
                entry[3] = True
                self._event("heartbeat", f"consumer timeout: node {entry[0]} silent for > {entry[1] * 1000:.0f} ms")
                self.abort_connection(bytes([entry[0]]))
        if (self.nmt == p.NmtState.OPERATIONAL and self.last_sync is not None and not self.sync_lost
                and self.sync_loss_periods and self.cycle_period_us
                and self.state is State.OPERATION_ENABLED
                and now - self.last_sync > self.sync_loss_periods * self.cycle_period_us / 1e6):
            self.sync_lost = True
            self._event("sync", f"SYNC lost: none for > {self.sync_loss_periods} x {self.cycle_period_us} us")
            self.fault(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=b"SYNC")
        dt = self.interpolation_period_s
        if now - self.last_motion_wall > 2.0 * dt:
            steps = min(int((now - self.last_motion_wall) / dt), 1000)
            moving = self.state in ENABLED_LIKE
            for _ in range(steps if moving else 0):
                self._integrate(dt)
            self.last_motion_wall += steps * dt
            if now - self.last_motion_wall > 2.0 * dt:
                self.last_motion_wall = now
        self._event_tpdos(now)
        self.sdo.tick(now)
