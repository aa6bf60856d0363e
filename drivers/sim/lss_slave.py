"""The LSS slave (CiA 305) of a simulated drive: answers the master's 0x7E5 requests on 0x7E4, its LSS
address being the drive's identity 0x1018:1-4.

Node ids: the *stored* one (non-volatile: what the drive powers up and resets with), the *pending* one
(set by configure node id, 0x11) and the *active* one (`drive.node`, what it answers at). A reset
communication makes the pending id active; power-up and NMT reset node load the stored id first, so
a configured id that was not stored (0x17) is lost at the next reset node. A drive at 0xFF is
unconfigured: it sends nothing and answers LSS only, and Fastscan only; given an id, it starts with it
when switched back to waiting state (CiA 305). As in CANopenNode, only unconfigured slaves answer
Fastscan, so one that was given an id drops out of the next scan. Bit timing likewise: configure bit
timing (0x13) sets the pending bitrate (refused, error 1, for one outside `SimDriveParams.bitrates`),
activate (0x15) makes it the active one, store (0x17) the one the drive powers up with.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from drivers import lss
from drivers.lss import CONFIGURATION_STATE, NODE_ID_UNCONFIGURED, WAITING_STATE, LssAddress

if TYPE_CHECKING:
    from drivers.sim.slave import SimDrive, SimDriveParams

__all__ = ["LssSlave", "at_one_node_id"]


class LssSlave:
    """LSS state of one simulated drive; `on_request(data)` returns the answer frame or None."""

    def __init__(self, drive: SimDrive, node_id: int) -> None:
        lss.check_node_id(node_id)
        self.drive = drive
        self.stored_node_id = node_id
        self.pending_node_id = node_id
        self.state = WAITING_STATE
        self._selective: list[int | None] = [None] * 4
        self._fast_scan_sub = 0
        prm = drive.params
        self.stored_bitrate = self.bitrate = self.pending_bitrate = int(prm.bitrate)
        self.bitrates = tuple(prm.bitrates or lss.BIT_TIMING_TABLE)

    def reset(self, power_up: bool) -> int:
        """Reset communication (or, `power_up`, reset node / power on): back to waiting state; returns
        the node id to become active."""
        if power_up:
            self.pending_node_id = self.stored_node_id
            self.bitrate = self.pending_bitrate = self.stored_bitrate
        self.state = WAITING_STATE
        self._selective = [None] * 4
        self._fast_scan_sub = 0
        return self.pending_node_id

    @property
    def address(self) -> LssAddress:
        """The drive's identity 0x1018:1-4."""
        v, p, r, s = (int(self.drive.read_value((0x1018, k))) for k in (1, 2, 3, 4))
        return LssAddress(v, p, r, s)

    @property
    def unconfigured(self) -> bool:
        """No active and no pending node id: the only slaves that answer Fastscan."""
        return self.drive.node == NODE_ID_UNCONFIGURED and self.pending_node_id == NODE_ID_UNCONFIGURED

    def on_request(self, data: bytes) -> bytes | None:
        """One master request (0x7E5); the answer to send on 0x7E4, or None."""
        if not data or not self.drive.powered:
            return None
        cs = data[0]
        if cs == lss.CS_SWITCH_STATE_GLOBAL:
            self._switch_global(data[1] if len(data) > 1 else -1)
            return None
        if self.state == WAITING_STATE:
            if cs in lss.SELECTIVE_CS:
                return self._selective_part(cs, data)
            if cs == lss.CS_FAST_SCAN and self.unconfigured and len(data) >= 8:
                return self._fast_scan(data)
            return None
        return self._configuration_request(cs, data)

    def _switch_global(self, mode: int) -> None:
        if mode == CONFIGURATION_STATE:
            self.state = CONFIGURATION_STATE
        elif mode == WAITING_STATE:
            leaving = self.state == CONFIGURATION_STATE
            self.state = WAITING_STATE
            self._fast_scan_sub = 0
            if leaving and self.drive.node == NODE_ID_UNCONFIGURED and self.pending_node_id != NODE_ID_UNCONFIGURED:
                self.drive.boot(comm_only=True)     # an unconfigured slave given an id starts with it

    def _selective_part(self, cs: int, data: bytes) -> bytes | None:
        k = lss.SELECTIVE_CS.index(cs)
        self._selective[k] = lss.decode_u32(data)[1]
        if k < 3:
            return None
        chosen, self._selective = self._selective, [None] * 4
        if tuple(chosen) != tuple(self.address):
            return None
        self.state = CONFIGURATION_STATE
        return lss.encode_bytes(lss.CS_SWITCH_STATE_SELECTIVE_RESPONSE)

    def _fast_scan(self, data: bytes) -> bytes | None:
        id_number, bit_checked, lss_sub, lss_next = lss.decode_fast_scan(data)
        yes = lss.encode_bytes(lss.CS_IDENTIFY_SLAVE)
        if bit_checked == lss.FASTSCAN_CONFIRM:
            self._fast_scan_sub = 0
            return yes
        if bit_checked > 31 or lss_sub > 3 or lss_next > 3 or lss_sub != self._fast_scan_sub:
            return None
        if not lss.fast_scan_matches(self.address, id_number, bit_checked, lss_sub):
            return None
        if bit_checked == 0:
            self._fast_scan_sub = lss_next
            if lss_next < lss_sub:          # all four parts matched: this slave is the one found
                self.state = CONFIGURATION_STATE
        return yes

    def _configuration_request(self, cs: int, data: bytes) -> bytes | None:
        if cs == lss.CS_CONFIGURE_NODE_ID:
            node_id = data[1] if len(data) > 1 else 0
            try:
                lss.check_node_id(node_id)
            except ValueError:
                return lss.encode_bytes(cs, 1)
            self.pending_node_id = node_id
            self.drive._event("lss", f"pending node id {node_id}")
            return lss.encode_bytes(cs, lss.ERROR_NONE)
        if cs == lss.CS_STORE_CONFIGURATION:
            self.stored_node_id = self.pending_node_id
            self.stored_bitrate = self.pending_bitrate
            self.drive._event("lss", f"node id {self.stored_node_id}, {self.stored_bitrate} bit/s stored")
            return lss.encode_bytes(cs, lss.ERROR_NONE)
        if cs == lss.CS_CONFIGURE_BIT_TIMING:
            bitrate = lss.decode_configure_bit_timing(data)
            if bitrate is None or bitrate not in self.bitrates:
                return lss.encode_bytes(cs, 1)  # bit timing not supported
            self.pending_bitrate = bitrate
            self.drive._event("lss", f"pending bit timing {bitrate} bit/s")
            return lss.encode_bytes(cs, lss.ERROR_NONE)
        if cs == lss.CS_ACTIVATE_BIT_TIMING:
            # a virtual wire has no bit timing: the switch is immediate (the delays are the master's to keep)
            self.bitrate = self.pending_bitrate
            self.drive._event("lss", f"bit timing {self.bitrate} bit/s active")
            return None
        if cs in lss.INQUIRE_CS:
            return lss.encode_u32(cs, self.address[lss.INQUIRE_CS.index(cs)])
        if cs == lss.CS_INQUIRE_NODE_ID:
            return lss.encode_bytes(cs, self.drive.node)
        return None


def at_one_node_id(params: Mapping[int, SimDriveParams], node_id: int = NODE_ID_UNCONFIGURED,
                   serials: Mapping[int, int] | None = None, revisions: Mapping[int, int] | None = None
                   ) -> list[tuple[int, SimDriveParams]]:
    """Drives as they come from the factory, for `SimNetwork`: every one of `params` (carriage node →
    params) at `node_id` (0xFF: unconfigured), with serial number `serials[n]` (default: n, distinct)
    and revision `revisions[n]` where given. After LSS gives each the node id its serial has in the
    YAML, drive n answers at n."""
    lss.check_node_id(node_id)
    out = []
    for n, prm in sorted(params.items()):
        prm.serial = int((serials or {}).get(n, n))
        if revisions and n in revisions:
            prm.revision = int(revisions[n])
        out.append((node_id, prm))
    found = [prm.serial for _, prm in out]
    if len(set(found)) != len(found) or 0 in found:
        raise ValueError(f"drives at one node id need distinct, non-zero serial numbers, got {found}")
    return out
