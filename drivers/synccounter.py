"""Which buses run the SYNC counter, and each drive's TPDO2 start value on them (drivers/pdo.py).

A bus runs it only where every drive on it can take it: its EDS has 0x1019 and TPDO2's 0x18xx:6
writable, and the drive answers an upload of both (a drive without the EDS of its own is asked, not
assumed). A drive whose 0x1019 is 0 may take a SYNC with a data byte as a malformed one (CiA 301
consumers check the length), so a bus where one drive cannot is sent SYNC without the counter, and
none of its drives is given a start value. N (0x1019) is the longest TPDO2 period in SYNCs among
them, so a drive waits at most N SYNCs before it starts counting.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from drivers import od as odlib
from drivers.pdo import NodePlan, sync_counter_objects, sync_starts
from drivers.protocol import TT_SYNC_MAX

#: (node, index, sub) uploads → the ones that answered
Probe = Callable[[Sequence[tuple[int, int, int]]], set[tuple[int, int, int]]]


def _objects(plan: NodePlan) -> list[tuple[int, int]] | None:
    """The two objects the counter needs on this node, or None if it has no TPDO2 on a SYNC type."""
    aux = plan.layout.aux
    if aux is None or not 2 <= aux.trans_type <= TT_SYNC_MAX:
        return None
    return list(sync_counter_objects(aux.n))


def countable_buses(buses: Sequence[Sequence[int]], plans: Mapping[int, NodePlan],
                    ods: Mapping[int, odlib.DriveOd], probe: Probe) -> list[bool]:
    """Per bus (its node ids): whether every drive on it has the counter and a spreadable TPDO2."""
    wanted: list[list[tuple[int, int, int]] | None] = []
    for nodes in buses:
        objs = [(n, _objects(plans[n])) for n in nodes]
        ok = bool(nodes) and all(o is not None and odlib.sync_countable(ods[n], plans[n].layout.aux.n)  # type: ignore[union-attr]  # o set ⇒ aux set
                                 for n, o in objs)
        wanted.append([(n, i, s) for n, o in objs for i, s in (o or [])] if ok else None)
    answered = probe([k for w in wanted if w for k in w])
    return [w is not None and all(k in answered for k in w) for w in wanted]


def sync_plan(buses: Sequence[Sequence[int]], plans: Mapping[int, NodePlan],
              countable: Sequence[bool]) -> tuple[int, dict[int, tuple[int, int]]]:
    """(N, {node: (N, TPDO2 start value)}) for the drives of the countable buses; N = 0: none."""
    types = [_tpdo2_type(plans[n]) for nodes, ok in zip(buses, countable) if ok for n in nodes]
    if not types:
        return 0, {}
    overflow = max(types)
    out: dict[int, tuple[int, int]] = {}
    for nodes, ok in zip(buses, countable):
        if ok:
            tt = _tpdo2_type(plans[nodes[0]])
            same = all(_tpdo2_type(plans[n]) == tt for n in nodes)
            starts = sync_starts(nodes, tt) if same else {n: 1 for n in nodes}
            out.update({n: (overflow, starts[n]) for n in nodes})
    return overflow, out


def _tpdo2_type(plan: NodePlan) -> int:
    """TPDO2's transmission type of a drive on a countable bus (countable: its plan maps TPDO2)."""
    aux = plan.layout.aux
    if aux is None:
        raise ValueError(f"node {plan.node}: no TPDO2 in its plan, so its bus cannot count SYNCs")
    return int(aux.trans_type)
