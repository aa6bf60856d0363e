"""The drives' start-up and leave, one sequence for every program that runs them: `cdpr run` and
`cdpr demo` (bridge/session.py), `cdpr commission` (tools/commission/connect.py) and the vcan tool
(tools/vcan/csp_master.py).

Start-up, step by step (CiA 301/402):
1. `boot`: NMT reset communication and the boot-ups (or, for drives that are booting now, their
   boot-ups alone);
2. `configure`: the PDO maps, heartbeats, SYNC, limits and homing objects, each read back
   (`Master.configure`), volatile unless stored;
3. `operational`: NMT start, so that SYNC runs the cycle, then cyclic synchronous position (0x6060 = 8)
   on every drive;
4. `enable`: operation enabled on every drive in parallel; a refusal names the fault events seen
   since the start-up began;
5. `home`: homing with the YAML's method (0x6098), in parallel.
`leave` is the way down for a deliberate end: disable (switch on disabled), then NMT pre-operational,
best effort, because the bus may be gone. Who releases the drives' 0x1016 watch of the master
afterwards is the caller's choice (a run keeps it where the bus cannot be trusted).

Each step is one call, so a caller can put its own checks between them (the session's supervisor
states and signal checks, commission's refusal of drives in FAULT).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

from drivers.cia402 import Mode, State
from drivers.errors import StateError
from drivers.events import Event
from drivers.master import ConfigureReport, Master, StateReport

#: fault events named in an enable refusal, at most
FAULTS_NAMED = 4


class StartUp:
    """The start-up steps on one master; it watches the drives' fault events from its creation, so that
    an enable refusal can say what the drives reported on the way."""

    def __init__(self, master: Master) -> None:
        self.master = master
        self.faults: list[Event] = []
        self._unsubscribe: Callable[[], None] | None = master.events.subscribe(self._on_event)

    def _on_event(self, e: Event) -> None:
        if e.is_fault:
            self.faults.append(e)

    def boot(self, *, reset: bool = True, addressed: bool = False) -> set[int]:
        """1. The drives' boot-ups: after NMT reset communication (`addressed`: one per node, for a bus
        with drives of other programs), or, without `reset`, the boot-ups of drives powering up now."""
        m = self.master
        return m.reset_communication(addressed=addressed) if reset else m.wait_boot()

    def configure(self, *, store: bool = False) -> ConfigureReport:
        """2. Configure every drive and read it back; `store`: also save to non-volatile memory."""
        return self.master.configure(store=store)

    def operational(self) -> list[int]:
        """3. NMT start and CSP on every drive; the nodes in FAULT or FAULT REACTION ACTIVE then."""
        m = self.master
        m.start()
        faulted = [n for n, s in zip(m.nodes, m.cycle.states) if s in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
        m.set_mode_all(Mode.CYCLIC_SYNC_POSITION)
        return faulted

    def enable(self, nodes: Sequence[int] | None = None) -> StateReport:
        """4. Operation enabled, in parallel; StateError naming the fault events seen since the start."""
        m = self.master
        try:
            return m.enable_all(nodes)
        except StateError as exc:
            seen = "; ".join(f"{e.time_s - m.clock.now():+.3f} s node {e.node} {e.kind.value}: {e.detail}"
                             for e in self.faults[:FAULTS_NAMED])
            raise StateError(f"enable (faults seen: {seen or 'none'})", exc.failed) from None

    def home(self) -> StateReport:
        """5. Homing of every drive with the settings' method, in parallel."""
        return self.master.home_all()

    def close(self) -> None:
        """Stop watching the fault events."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None


def leave(master: Master, log: Callable[[str], None]) -> None:
    """Disable every drive (switch on disabled, at most 0.5 s, unchecked) and go NMT
    pre-operational; a failure of either is logged, not raised: the drives' own watch of the master
    stops them where the bus is gone."""
    try:   # every drive, also one whose last statusword said disabled: a stale report is no proof
        master.disable_all(check=False, timeout_s=0.5)
    except Exception as exc:  # noqa: BLE001 - the bus may be dead: the drives' own watchdogs stop them
        log(f"disable failed: {exc}")
    try:
        master.stop()
    except Exception as exc:  # noqa: BLE001 - as above
        log(f"pre-operational failed: {exc}")
