"""The SDO frame codec of CiA 301: one vocabulary for both ends of a transfer.

The master's client (drivers/sdo.py), the simulated drive's server (drivers/sim/sdo_server.py) and the
replay's reading of SDO traffic (bridge/replay.py) build and take apart frames here only. Every SDO
frame is 8 bytes. Byte 0 holds the command specifier (bits 7..5) and flags. An initiate or abort frame
carries the multiplexer (index u16, sub u8) in bytes 1..3 and 4 data bytes; a segment frame carries up
to 7 data bytes after byte 0. Block transfer is not used by this project.
"""
from __future__ import annotations

import struct

# client command specifiers (ccs), bits 7..5 of byte 0 of a request
CCS_DOWNLOAD_SEGMENT = 0
CCS_DOWNLOAD_INITIATE = 1
CCS_UPLOAD_INITIATE = 2
CCS_UPLOAD_SEGMENT = 3
CS_ABORT = 4                      # either direction
CCS_BLOCK_UPLOAD = 5
CCS_BLOCK_DOWNLOAD = 6
# server command specifiers (scs) of a response
SCS_UPLOAD_SEGMENT = 0
SCS_DOWNLOAD_SEGMENT = 1
SCS_UPLOAD_INITIATE = 2
SCS_DOWNLOAD_INITIATE = 3
SCS_BLOCK_DOWNLOAD = 5
SCS_BLOCK_UPLOAD = 6
# flag bits of byte 0
EXPEDITED = 0x02                  # initiate: the data is in this frame
SIZE_INDICATED = 0x01             # initiate: the size is given (expedited: in bits 3..2; else bytes 4..7)
TOGGLE = 0x10                     # segment: alternates from 0 with every segment
NO_MORE_SEGMENTS = 0x01           # segment: the last one

FRAME_LEN = 8
SEGMENT_MAX = 7                   # data bytes in one segment
EXPEDITED_MAX = 4                 # data bytes in one expedited initiate

_HDR = struct.Struct("<BHB")      # byte 0, index, sub
_INIT = struct.Struct("<BHB4s")   # byte 0, index, sub, 4 data bytes
_ABORT = struct.Struct("<BHBI")   # byte 0, index, sub, abort code
_SIZE = struct.Struct("<I")


# --- taking frames apart ---------------------------------------------------------------------------
def command(data: bytes | bytearray) -> int:
    """The command specifier (bits 7..5 of byte 0)."""
    return data[0] >> 5


def multiplexer(data: bytes | bytearray) -> tuple[int, int]:
    """`(index, sub)` of an initiate or abort frame."""
    _, index, sub = _HDR.unpack_from(data)
    return index, sub


def is_expedited(data: bytes | bytearray) -> bool:
    """An initiate frame whose data is in the frame itself."""
    return bool(data[0] & EXPEDITED)


def expedited_data(data: bytes | bytearray) -> bytes:
    """The 1..4 data bytes of an expedited initiate frame (all 4 when its size is not indicated)."""
    n = EXPEDITED_MAX - ((data[0] >> 2) & 0x3) if data[0] & SIZE_INDICATED else EXPEDITED_MAX
    return bytes(data[4:4 + n])


def indicated_size(data: bytes | bytearray) -> int | None:
    """The size a segmented initiate frame announces in bytes 4..7, or None when it announces none."""
    return _SIZE.unpack_from(data, 4)[0] if data[0] & SIZE_INDICATED else None


def toggle(data: bytes | bytearray) -> int:
    """The toggle bit (0 or 1) of a segment frame or segment request."""
    return (data[0] >> 4) & 1


def segment_data(data: bytes | bytearray) -> tuple[bytes, bool]:
    """`(data bytes, last)` of a segment frame (its unused bytes in bits 3..1)."""
    n = SEGMENT_MAX - ((data[0] >> 1) & 0x7)
    return bytes(data[1:1 + n]), bool(data[0] & NO_MORE_SEGMENTS)


def decode_abort(data: bytes | bytearray) -> tuple[int, int, int]:
    """`(index, sub, abort code)` of an abort frame."""
    _, index, sub, code = _ABORT.unpack_from(data)
    return index, sub, code


# --- building frames: the client's requests --------------------------------------------------------
def upload_request(index: int, sub: int) -> bytes:
    """Initiate upload: read index:sub."""
    return _INIT.pack(CCS_UPLOAD_INITIATE << 5, index, sub, bytes(4))


def expedited_download(index: int, sub: int, data: bytes) -> bytes:
    """Initiate download carrying 1..4 bytes: write them to index:sub."""
    return _expedited(CCS_DOWNLOAD_INITIATE, index, sub, data)


def download_initiate(index: int, sub: int, size: int) -> bytes:
    """Initiate a segmented download of `size` bytes to index:sub."""
    return _INIT.pack((CCS_DOWNLOAD_INITIATE << 5) | SIZE_INDICATED, index, sub, _SIZE.pack(size))


def upload_segment_request(toggle_bit: int) -> bytes:
    """Ask for the next segment of an upload."""
    return bytes(((CCS_UPLOAD_SEGMENT << 5) | (toggle_bit << 4),)) + bytes(7)


def download_segment(toggle_bit: int, chunk: bytes, last: bool) -> bytes:
    """One segment of a download: up to 7 bytes."""
    return _segment(CCS_DOWNLOAD_SEGMENT, toggle_bit, chunk, last)


# --- building frames: the server's responses -------------------------------------------------------
def expedited_upload_response(index: int, sub: int, data: bytes) -> bytes:
    """Initiate upload response carrying the 1..4 bytes read."""
    return _expedited(SCS_UPLOAD_INITIATE, index, sub, data)


def upload_initiate_response(index: int, sub: int, size: int) -> bytes:
    """Initiate upload response of a segmented upload of `size` bytes."""
    return _INIT.pack((SCS_UPLOAD_INITIATE << 5) | SIZE_INDICATED, index, sub, _SIZE.pack(size))


def upload_segment(toggle_bit: int, chunk: bytes, last: bool) -> bytes:
    """One segment of an upload: up to 7 bytes."""
    return _segment(SCS_UPLOAD_SEGMENT, toggle_bit, chunk, last)


def download_response(index: int, sub: int) -> bytes:
    """Initiate download confirmation."""
    return _INIT.pack(SCS_DOWNLOAD_INITIATE << 5, index, sub, bytes(4))


def download_segment_response(toggle_bit: int) -> bytes:
    """A download segment confirmed."""
    return bytes(((SCS_DOWNLOAD_SEGMENT << 5) | (toggle_bit << 4),)) + bytes(7)


def abort(index: int, sub: int, code: int) -> bytes:
    """Abort transfer (either direction) with a CiA 301 abort code (drivers/protocol.py has their texts)."""
    return _ABORT.pack(CS_ABORT << 5, index, sub, code)


def _expedited(specifier: int, index: int, sub: int, data: bytes) -> bytes:
    n = len(data)
    if not 1 <= n <= EXPEDITED_MAX:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {n}")
    cs = (specifier << 5) | ((EXPEDITED_MAX - n) << 2) | EXPEDITED | SIZE_INDICATED
    return _INIT.pack(cs, index, sub, bytes(data).ljust(4, b"\0"))


def _segment(specifier: int, toggle_bit: int, chunk: bytes, last: bool) -> bytes:
    n = len(chunk)
    if n > SEGMENT_MAX:
        raise ValueError(f"an SDO segment carries 0..7 bytes, got {n}")
    cs = (specifier << 5) | (toggle_bit << 4) | ((SEGMENT_MAX - n) << 1) | (NO_MORE_SEGMENTS if last else 0)
    return bytes((cs,)) + bytes(chunk).ljust(SEGMENT_MAX, b"\0")
