"""What every part of a simulated drive shares: its identity and wiring, the object dictionary, the NMT
state, the fault-injection flags and the objects of the table kept as attributes.

`SimDrive` (slave.py) stacks its parts on this one state: `Cia402Slave` (cia402_slave.py: the 402 power
machine, modes, motion), `PdoSlave` (pdo_slave.py: the PDOs that carry its objects, SYNC), `NmtSlave`
(nmt_slave.py: boot, NMT, heartbeat). Each part calls only itself and the parts below it; declaring
the shared attributes here lets each module type-check on its own."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers import protocol as p

if TYPE_CHECKING:
    from drivers.sim import objects as ob
    from drivers.sim.lss_slave import LssSlave
    from drivers.sim.motion import Axis
    from drivers.sim.sdo_server import SdoServer
    from drivers.sim.slave import SimDriveParams

SendFn = Callable[[int, bytes], None]
EventFn = Callable[[int, str, str], None]  # (node, kind, text)
NODE_ID_UNCONFIGURED = 0xFF  # drivers.lss: no node id, LSS only


class DriveBase:
    """The state of one simulated drive that its parts share (set by `SimDrive.__init__` and the boot)."""

    # identity and wiring
    node: int
    params: SimDriveParams
    lss: LssSlave                   # LSS (CiA 305): the stored and pending node ids and bit timing
    default_serial: int             # 0x1018:4 when params.serial is 0: the first node id, kept
    vendor: ob.Vendor
    entries: dict[tuple[int, int], ob.Entry]   # the object table the SDO server serves
    object_index: dict[int, ob.Obj]
    attr_entries: dict[tuple[int, int], str]
    send: SendFn
    clock: Callable[[], float]
    on_event: EventFn | None
    on_reroute: Callable[[], None] | None
    axis: Axis
    sdo: SdoServer
    od: dict[tuple[int, int], int | str]               # the objects not kept as attributes
    stored: dict[tuple[int, int], int | str] | None    # 0x1010 "save"
    nmt: p.NmtState
    # fault-injection flags
    heartbeat_silent: bool
    tpdo_silent: bool
    sdo_delay_s: float
    powered: bool

    # objects of the table that only `_boot_defaults` (setattr from `attr_entries`) and SDO writes set
    abort_connection_option: int
    cycle_period_us: int
    disable_operation_option: int
    error_behaviour: int
    fault_reaction_option: int
    following_error_timeout_ms: int
    following_error_window: int
    heartbeat_ms: int
    home_offset: int
    homing_acceleration: int
    homing_method: int
    homing_speed_switch: int
    homing_speed_zero: int
    interp_exponent: int
    interp_mantissa: int
    limit_max: int
    limit_min: int
    max_profile_velocity: int
    mode: int
    position_window: int
    profile_acceleration: int
    profile_deceleration: int
    profile_velocity: int
    quick_stop_deceleration: int
    quick_stop_option: int
    shutdown_option: int
    sync_loss_periods: int
    sync_overflow: int = 0   # 0x1019 (a drive type without it: SYNC without a counter)

    @property
    def configured(self) -> bool:
        """False at node id 0xFF: the drive waits for LSS and sends nothing."""
        return self.node != NODE_ID_UNCONFIGURED

    def _event(self, kind: str, text: str) -> None:
        if self.on_event:
            self.on_event(self.node, kind, text)
