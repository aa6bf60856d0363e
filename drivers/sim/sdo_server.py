"""SDO server of the simulated drive: expedited and segmented upload/download (CiA 301), with
abort codes, and an optional response delay for the slow-SDO fault."""
from __future__ import annotations

from typing import TYPE_CHECKING

from drivers import protocol as p, sdo_codec as sc
from drivers.sim import objects as ob

if TYPE_CHECKING:
    from drivers.sim.slave import SimDrive

_STRINGS = frozenset({ob.VISIBLE_STRING, ob.OCTET_STRING, ob.DOMAIN})


def encode_value(entry: ob.Entry, value: int | str) -> bytes:
    """Bytes of a value as the entry's data type (strings latin-1)."""
    if entry.dtype in _STRINGS:
        return value.encode("latin-1") if isinstance(value, str) else bytes(value)
    return ob.STRUCTS[entry.dtype].pack(int(value))


def decode_value(entry: ob.Entry, data: bytes, size_known: bool) -> tuple[int | str | None, int]:
    """`(value, 0)` or `(None, abort_code)` for raw SDO data written to `entry`."""
    if entry.dtype in _STRINGS:
        return data.decode("latin-1"), 0
    st = ob.STRUCTS[entry.dtype]
    if len(data) != st.size:
        if not size_known and len(data) > st.size:
            data = data[:st.size]
        elif len(data) > st.size:
            return None, p.SDO_ABORT_LENGTH_HIGH
        else:
            return None, p.SDO_ABORT_LENGTH_LOW
    return st.unpack(data)[0], 0


class SdoServer:
    """The drive's SDO server state: one transfer at a time, responses on 0x580 + node."""

    def __init__(self, drive: SimDrive) -> None:
        self.drive = drive
        self.delayed: list[tuple[float, bytes]] = []
        self.reset()

    def reset(self) -> None:
        """Drop any transfer in progress (reset, abort)."""
        self.mode = ""  # "", "upload", "download"
        self.key = (0, 0)
        self.buf = b""
        self.pos = 0
        self.toggle = 0
        self.size = 0

    def _send(self, data: bytes) -> None:
        self.drive.send(p.sdo_tx_cob_id(self.drive.node), data)

    def _abort(self, index: int, sub: int, code: int) -> None:
        self.reset()
        self._send(sc.abort(index, sub, code))

    def on_request(self, data: bytes) -> None:
        """A request frame from the client; handled now or after the injected delay."""
        delay = self.drive.sdo_delay_s
        if delay > 0:
            self.delayed.append((self.drive.clock() + delay, bytes(data)))
            return
        self.handle(data)

    def tick(self, now: float) -> None:
        """Answer delayed requests that are due."""
        if not self.delayed:
            return
        due = [d for d in self.delayed if d[0] <= now]
        if due:
            self.delayed = [d for d in self.delayed if d[0] > now]
            for _, data in due:
                self.handle(data)

    def handle(self, data: bytes) -> None:
        """Serve one SDO request frame."""
        if len(data) != sc.FRAME_LEN:
            return  # CiA 301: SDO frames are always 8 bytes; ignore others
        ccs = sc.command(data)
        if ccs == sc.CS_ABORT:
            self.reset()
            return
        if ccs == sc.CCS_UPLOAD_INITIATE:
            self._upload_initiate(data)
        elif ccs == sc.CCS_UPLOAD_SEGMENT:
            self._upload_segment(data)
        elif ccs == sc.CCS_DOWNLOAD_INITIATE:
            self._download_initiate(data)
        elif ccs == sc.CCS_DOWNLOAD_SEGMENT:
            self._download_segment(data)
        else:
            self._abort(*sc.multiplexer(data), p.SDO_ABORT_COMMAND)

    def _entry(self, data: bytes, refused: tuple[str, ...], code: int) -> ob.Entry | None:
        """The entry an initiate request names; None after aborting when it does not exist, or when its
        access is one of `refused` (then with `code`)."""
        index, sub = sc.multiplexer(data)
        entry = self.drive.entries.get((index, sub))
        if entry is None:
            self._abort(index, sub, p.SDO_ABORT_NO_SUBINDEX if index in self.drive.object_index
                        else p.SDO_ABORT_NO_OBJECT)
            return None
        if entry.access in refused:
            self._abort(index, sub, code)
            return None
        return entry

    def _upload_initiate(self, data: bytes) -> None:
        entry = self._entry(data, ("wo",), p.SDO_ABORT_WRITE_ONLY)
        if entry is None:
            return
        index, sub = entry.index, entry.sub
        raw = encode_value(entry, self.drive.read_value((index, sub)))
        self.reset()
        if 0 < len(raw) <= sc.EXPEDITED_MAX:
            self._send(sc.expedited_upload_response(index, sub, raw))
            return
        self.mode, self.key, self.buf, self.pos, self.toggle = "upload", (index, sub), raw, 0, 0
        self._send(sc.upload_initiate_response(index, sub, len(raw)))

    def _segment_toggle(self, data: bytes, mode: str) -> int | None:
        """The toggle bit of a segment request of a `mode` transfer in progress; None (aborted) when no
        such transfer runs or the toggle is not the one due."""
        index, sub = self.key
        if self.mode != mode:
            self._abort(index, sub, p.SDO_ABORT_COMMAND)
            return None
        toggle = sc.toggle(data)
        if toggle != self.toggle:
            self._abort(index, sub, p.SDO_ABORT_TOGGLE)
            return None
        return toggle

    def _upload_segment(self, data: bytes) -> None:
        toggle = self._segment_toggle(data, "upload")
        if toggle is None:
            return
        chunk = self.buf[self.pos:self.pos + sc.SEGMENT_MAX]
        self.pos += len(chunk)
        last = self.pos >= len(self.buf)
        self._send(sc.upload_segment(toggle, chunk, last))
        self.toggle ^= 1
        if last:
            self.reset()

    def _download_initiate(self, data: bytes) -> None:
        entry = self._entry(data, ("ro", "const"), p.SDO_ABORT_READ_ONLY)
        if entry is None:
            return
        index, sub = entry.index, entry.sub
        self.reset()
        if sc.is_expedited(data):
            self._finish_write(entry, sc.expedited_data(data), bool(data[0] & sc.SIZE_INDICATED))
            return
        size = sc.indicated_size(data)
        self.mode, self.key, self.buf, self.toggle = "download", (index, sub), b"", 0
        self.size = -1 if size is None else size
        self._send(sc.download_response(index, sub))

    def _download_segment(self, data: bytes) -> None:
        toggle = self._segment_toggle(data, "download")
        if toggle is None:
            return
        index, sub = self.key
        chunk, last = sc.segment_data(data)
        self.buf += chunk
        self.toggle ^= 1
        if last:
            buf, size = self.buf, self.size
            entry = self.drive.entries[(index, sub)]
            self.reset()
            if size >= 0 and size != len(buf):
                self._abort(index, sub, p.SDO_ABORT_LENGTH_MISMATCH)
                return
            code = self._write(entry, buf, True)
            if code:
                self._abort(index, sub, code)
                return
        self._send(sc.download_segment_response(toggle))

    def _write(self, entry: ob.Entry, raw: bytes, size_known: bool) -> int:
        value, code = decode_value(entry, raw, size_known)
        if code:
            return code
        return self.drive.write_value(entry, value)  # type: ignore[arg-type]  # not None: code is 0

    def _finish_write(self, entry: ob.Entry, raw: bytes, size_known: bool) -> None:
        code = self._write(entry, raw, size_known)
        if code:
            self._abort(entry.index, entry.sub, code)
        else:
            self._send(sc.download_response(entry.index, entry.sub))
