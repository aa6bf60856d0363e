"""Which SYNC a TPDO1 answers: the master's rule, shared by the live cycle (drivers/cycle.py) and the
replay of a CAN log (bridge/replay.py), so that a log replays to the positions the master used.

Per drive slot, `got` says whether its TPDO1 for the current SYNC came, and `owed` how many earlier
SYNCs it left unanswered. A drive's frames keep their order on the bus, so:
- in a SYNC's window, its first TPDO1 answers an earlier SYNC while any is owed (late), else this SYNC;
  a second TPDO1 after this SYNC's is a duplicate;
- between windows a TPDO1 is late and pays one owed answer;
- a window that ends with only late answers takes the last as this SYNC's (the master flags it
  ambiguous: a frame may have been lost instead);
- a window without any answer leaves one more owed, at most OWED_MAX (older answers count as lost).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

OWED_MAX = 4   # unanswered SYNCs remembered per drive

DUPLICATE, LATE, ANSWER = 0, 1, 2   # what a TPDO1 in a SYNC's window is


def tpdo1_in_window(i: int, got: list[bool], owed: list[int]) -> int:
    """A TPDO1 of slot `i` in a SYNC's window: DUPLICATE, LATE (one owed answer paid) or ANSWER (`got[i]` set)."""
    if got[i]:
        return DUPLICATE
    if owed[i]:
        owed[i] -= 1
        return LATE
    got[i] = True
    return ANSWER


def tpdo1_between(i: int, owed: list[int]) -> None:
    """A TPDO1 of slot `i` between windows: late, and one owed answer paid if any was owed."""
    if owed[i]:
        owed[i] -= 1


def take_held(got: list[bool], owed: list[int], held: Iterable[int]) -> list[int]:
    """At a window's end, the slots of `held` (late answers this window) without this SYNC's answer:
    their last late answer is taken as this SYNC's (`got` set, nothing owed); returns those slots."""
    taken = [i for i in held if not got[i]]
    for i in taken:
        got[i] = True
        owed[i] = 0
    return taken


def owe_missing(got: Sequence[bool], owed: list[int], known: Sequence[bool] | None = None) -> None:
    """At a window's end, after `take_held`: each slot without an answer owes one more, at most
    OWED_MAX. `known`: only slots that ever answered (a replay that starts before a drive's first
    answer cannot tell what it owes)."""
    for i, ok in enumerate(got):
        if not ok and owed[i] < OWED_MAX and (known is None or known[i]):
            owed[i] += 1
