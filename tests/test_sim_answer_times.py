"""The simulator's own account of how late it answered each SYNC (drivers/sim/network.py `AnswerTimes`):
on a busy host a starved simulator thread, not a drive, is what makes TPDOs miss their deadline, and
the demo's summary says so (tests/host_stall.py takes such a stop as the host's)."""
from __future__ import annotations

import time
import uuid

import can

from drivers import protocol as p
from drivers.sim.network import SimNetwork
from drivers.sim.testing import default_params
from tests.host_stall import guest_stop, host_stop


def _answers_with_stalls(stall_at: set[int], n_sync: int = 12, budget_s: float = 0.03) -> SimNetwork:
    """A threaded simulator of 2 drives on a virtual bus; before answering the SYNCs in `stall_at` it
    sleeps 80 ms (a thread starved by its host). The budget is wide so that this host's own stalls of a
    few ms do not count."""
    ch = f"answers-{uuid.uuid4().hex[:8]}"
    sim_bus, master = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    net = SimNetwork(sim_bus, default_params([1, 2]))
    seen = {"n": 0}
    on_sync = net.fleet[0].on_sync

    def slow(out, *counter):
        seen["n"] += 1
        if seen["n"] in stall_at:
            time.sleep(0.08)
        on_sync(out, *counter)

    net.fleet[0].on_sync = slow
    net.answers.budget_s = budget_s
    net.start()
    try:
        for _ in range(n_sync):
            master.send(can.Message(arbitration_id=p.SYNC_COB_ID, data=b"", is_extended_id=False))
            time.sleep(0.1)
    finally:
        net.stop()
        sim_bus.shutdown()
        master.shutdown()
    return net


def test_late_answers_are_counted_from_the_sync_timestamp() -> None:
    net = _answers_with_stalls({4, 9})
    a = net.answers
    assert a.count == 12 and a.late == 2, (a.count, a.late)
    assert 0.08 <= a.worst_s < 0.5
    text = a.describe()
    assert text is not None and "answered 12 SYNCs" in text and "2 after the 30.0 ms TPDO deadline" in text
    assert "the host's doing, not a drive's" in text


def test_no_budget_no_count_and_an_on_time_simulator_says_zero() -> None:
    net = _answers_with_stalls(set(), n_sync=5)
    assert net.answers.late == 0 and net.answers.count == 5
    assert "0 after the" in (net.answers.describe() or "") and "host" not in (net.answers.describe() or "")
    quiet = SimNetwork(can.Bus(interface="virtual", channel=f"q-{uuid.uuid4().hex[:8]}"), default_params([1]))
    quiet.answers.note(time.time() - 1.0)          # no budget set: nothing measured
    assert quiet.answers.count == 0 and quiet.answers.describe() is None
    quiet.bus.shutdown()


def test_host_stop_takes_missing_tpdos_as_the_hosts_only_with_late_answers() -> None:
    row = "  simulated drives  answered 450 SYNCs, worst 31.2 ms after the SYNC, {} after the 8.0 ms TPDO deadline"
    stop = "\nstopped: tpdo_missing on node 2 at cycle 293: 3 TPDO1 in a row missing"
    assert host_stop(3, row.format(4) + stop) is not None
    assert host_stop(3, row.format(0) + stop) is None               # on time: a real missing drive
    assert host_stop(0, row.format(4) + stop) is None               # not stopped at all
    assert host_stop(3, "result  STOPPED: sync_stall: no SYNC for 46 ms") == "sync_stall"
    assert host_stop(3, "stopped: following_error on node 3") is None
    assert host_stop(3, stop, sim_late=1) is not None and host_stop(3, stop, sim_late=0) is None
    refusal = ("cdpr demo: error: identify: node 1: only 57 of the 200 SYNCs in motion brought its TPDO1 in time "
               "and undisturbed ({} late SYNC(s), 0 disturbed moment(s)): too little to fit, run it again")
    assert host_stop(1, "x\n" + refusal.format(11) + "\n") == "identify refused: 11 late SYNCs on this host"
    assert host_stop(1, refusal.format(0)) is None                  # no late SYNC: not the host's
    assert host_stop(2, refusal.format(11)) is None and host_stop(1, "cdpr demo: error: identify: node 4 did "
                                                                      "not move") is None


def test_guest_stop_names_the_three_stops_a_starved_guest_makes() -> None:
    assert guest_stop(3, "x\nstopped: sync_stall at cycle 9: no SYNC for 120 ms\n").startswith("stopped: sync_stall")
    assert guest_stop(3, "stopped: fk_residual on node 7") is None
    assert guest_stop(1, "cdpr run: start-up refused: node 3 left operation enabled: the master stalled 0.31 s")
    one = ("cdpr commission identify: node 4: only 43 of the 100 SYNCs in motion brought its TPDO1 in time and "
           "undisturbed ({} late SYNC(s), 0 disturbed moment(s)): too little to fit, run it again")
    assert guest_stop(1, "identify: nodes 1-16, SYNC 20 ms\n" + one.format(24)) == one.format(24)   # as CI printed it
    assert guest_stop(1, one.format(0)) is None                      # no late SYNC: not the guest's
    assert guest_stop(1, "cdpr commission: error: identify: too few samples (3 late SYNC(s), 40 SYNC(s) without "
                         "a TPDO): run it again")
    assert guest_stop(1, "cdpr commission identify: node 4 did not move: 0.0000 mm peak to peak reported") is None
    assert guest_stop(2, one.format(24)) is None and guest_stop(0, "stopped: sync_stall") is None
    assert guest_stop(1, "cdpr commission: error: node 1: SDO 0x6064:0 timed out (3 attempts of 300 ms)")
    assert guest_stop(1, "cdpr commission: error: enable failed on 2 drive(s): node 8: switched on")
    assert guest_stop(1, "cdpr run: error: start-up failed: enable (faults seen: none) failed on 16 drive(s)")
    assert guest_stop(1, "cdpr commission: error: node 1: SDO 0x6064:0 aborted: object does not exist") is None
    summary = ("  cycles                           372\n"
               "  missed cycles                    358 (late {}, overrun 358, missing TPDOs 2)\n"
               "stopped: following_error on node 1 at cycle 330 (t=20.975 s): rope 1: actual 209.725 mm is 0.014 mm\n")
    assert guest_stop(3, summary.format(312)).startswith("stopped: following_error on node 1 at cycle 330")
    assert "312 of 372 SYNCs late" in guest_stop(3, summary.format(312))
    assert guest_stop(3, summary.format(150)) is None               # most SYNCs on time: the drive's own
    assert guest_stop(0, summary.format(312)) is None               # not stopped
