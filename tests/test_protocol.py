"""Tests of drivers.protocol: COB-IDs, classify, NMT/heartbeat/EMCY/PDO codecs, SDO helpers, abort texts."""
from __future__ import annotations

import struct

import pytest
from hypothesis import given, strategies as st

from drivers import protocol as p, sdo_codec as sc

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


def test_cob_id_helpers_follow_predefined_connection_set() -> None:
    assert p.emcy_cob_id(5) == 0x085
    assert [p.tpdo_cob_id(n, 3) for n in (1, 2, 3, 4)] == [0x183, 0x283, 0x383, 0x483]
    assert [p.rpdo_cob_id(n, 16) for n in (1, 2, 3, 4)] == [0x210, 0x310, 0x410, 0x510]
    assert (p.sdo_tx_cob_id(1), p.sdo_rx_cob_id(1), p.heartbeat_cob_id(127)) == (0x581, 0x601, 0x77F)


@given(st.integers(1, 127))
def test_classify_roundtrips_every_node_id(node: int) -> None:
    assert p.classify(p.emcy_cob_id(node)) == (p.Kind.EMCY, node)
    assert p.classify(p.heartbeat_cob_id(node)) == ("heartbeat", node)
    assert p.classify(p.sdo_tx_cob_id(node)) == (p.Kind.SDO_TX, node)
    assert p.classify(p.sdo_rx_cob_id(node)) == (p.Kind.SDO_RX, node)
    for n in range(1, 5):
        assert p.classify(p.tpdo_cob_id(n, node)) == (p.TPDO_KINDS[n - 1], node)
        assert p.classify(p.rpdo_cob_id(n, node)) == (p.RPDO_KINDS[n - 1], node)


def test_classify_fixed_ids_and_unknowns() -> None:
    assert p.classify(0x000) == (p.Kind.NMT, 0)
    assert p.classify(0x080) == (p.Kind.SYNC, 0)
    assert p.classify(0x100) == (p.Kind.TIME, 0)
    for cob in (0x180, 0x200, 0x580, 0x700, 0x7FF, 0x800, -1, 0x1FFFFFFF):
        assert p.classify(cob) == (p.Kind.UNKNOWN, 0)


def test_nmt_codec() -> None:
    assert p.encode_nmt(p.NmtCommand.START, 0) == b"\x01\x00"
    assert p.encode_nmt(p.NmtCommand.RESET_COMMUNICATION, 7) == b"\x82\x07"
    assert p.decode_nmt(b"\x80\x10") == (0x80, 16)
    with pytest.raises(ValueError, match="0x03"):
        p.encode_nmt(0x03, 1)
    with pytest.raises(ValueError, match="128"):
        p.encode_nmt(p.NmtCommand.STOP, 128)
    with pytest.raises(ValueError, match="2 bytes"):
        p.decode_nmt(b"\x01")


def test_heartbeat_codec() -> None:
    for state in p.NmtState:
        assert p.decode_heartbeat(p.encode_heartbeat(state)) is state
    assert p.encode_heartbeat(0x7F) == b"\x7f"
    assert p.decode_heartbeat(b"\x85") is p.NmtState.OPERATIONAL  # toggle bit ignored
    with pytest.raises(ValueError, match="0x42"):
        p.decode_heartbeat(b"\x42")
    with pytest.raises(ValueError):
        p.encode_heartbeat(0x42)


def test_emcy_codec_layout_and_texts() -> None:
    data = p.encode_emcy(0x8611, 0x21, b"\x01\x02")
    assert data == b"\x11\x86\x21\x01\x02\x00\x00\x00"
    e = p.decode_emcy(data)
    assert (e.code, e.register, e.data) == (0x8611, 0x21, b"\x01\x02\x00\x00\x00")
    assert e.text == "following error"
    assert p.decode_emcy(b"\x30\x81\x11").code == 0x8130  # short frame padded
    assert "0x8199" in p.emcy_text(0x8199) and "communication" in p.emcy_text(0x8199)
    with pytest.raises(ValueError):
        p.encode_emcy(0x10000)
    with pytest.raises(ValueError, match="3 bytes"):
        p.decode_emcy(b"\x00")


@given(st.integers(0, 0xFFFF), st.integers(-2**31, 2**31 - 1), st.integers(-2**15, 2**15 - 1))
def test_fixed_pdo_codecs_roundtrip(word: int, pos: int, torque: int) -> None:
    assert p.unpack_rpdo1(p.pack_rpdo1(word, pos)) == (word, pos)
    assert p.unpack_tpdo1(p.pack_tpdo1(word, pos)) == (word, pos)
    assert p.unpack_tpdo2(p.pack_tpdo2(pos, torque)) == (pos, torque)
    assert p.pack_rpdo1(word, pos) == struct.pack("<Hi", word, pos)


def test_generic_pdo_codec_matches_fixed_and_rejects_bad_maps() -> None:
    codec = p.PdoCodec([(0x6041, 0, 16, False), (0x6064, 0, 32, True)])
    assert codec.size == 6
    assert codec.pack(0x0237, -5) == p.pack_tpdo1(0x0237, -5)
    assert codec.decode(p.pack_tpdo1(0x27, 123)) == {(0x6041, 0): 0x27, (0x6064, 0): 123}
    assert p.unpack_pdo([(0x6060, 0, 8, True)], b"\xff") == (-1,)
    assert p.pack_pdo([(0x6040, 0, 16, False)], [0x0F]) == b"\x0f\x00"
    with pytest.raises(ValueError, match="12 bits"):
        p.PdoCodec([(0x6040, 0, 12, False)])
    with pytest.raises(ValueError, match="more than 64"):
        p.PdoCodec([(0x6064, 0, 32, True)] * 3)
    with pytest.raises(ValueError, match="needs 6"):
        codec.decode(b"\x00" * 5)


def test_map_entry_and_consumer_heartbeat_encoding() -> None:
    assert p.encode_map_entry(0x6040, 0, 16) == 0x60400010
    assert p.decode_map_entry(0x607A0020) == (0x607A, 0, 32)
    assert p.encode_consumer_heartbeat(127, 250) == 0x007F00FA
    assert p.decode_consumer_heartbeat(0x007F00FA) == (127, 250)
    with pytest.raises(ValueError):
        p.encode_map_entry(0x6040, 0, 0)


def test_sdo_frames() -> None:
    req = sc.upload_request(0x1018, 1)
    assert req == b"\x40\x18\x10\x01\x00\x00\x00\x00"
    assert sc.command(req) == sc.CCS_UPLOAD_INITIATE
    dl = sc.expedited_download(0x1017, 0, struct.pack("<H", 100))
    assert dl == b"\x2b\x17\x10\x00\x64\x00\x00\x00"  # 0x2B: expedited, size, 2 bytes
    assert sc.expedited_upload_response(0x1000, 0, struct.pack("<I", 0x20192))[0] == 0x43
    assert sc.download_response(0x6040, 0)[0] == 0x60
    ab = sc.abort(0x1234, 5, p.SDO_ABORT_NO_OBJECT)
    assert sc.command(ab) == sc.CS_ABORT
    assert sc.decode_abort(ab) == (0x1234, 5, 0x06020000)
    assert sc.multiplexer(ab) == (0x1234, 5)
    with pytest.raises(ValueError, match="1..4"):
        sc.expedited_download(0x1000, 0, b"12345")


def test_sdo_codec_agrees_with_canopens_constants() -> None:
    """The specifiers and flags are canopen's (an implementation this project did not write)."""
    from canopen.sdo import constants as k

    pairs = [(sc.CCS_DOWNLOAD_SEGMENT, k.REQUEST_SEGMENT_DOWNLOAD), (sc.CCS_DOWNLOAD_INITIATE, k.REQUEST_DOWNLOAD),
             (sc.CCS_UPLOAD_INITIATE, k.REQUEST_UPLOAD), (sc.CCS_UPLOAD_SEGMENT, k.REQUEST_SEGMENT_UPLOAD),
             (sc.CS_ABORT, k.REQUEST_ABORTED), (sc.SCS_UPLOAD_SEGMENT, k.RESPONSE_SEGMENT_UPLOAD),
             (sc.SCS_DOWNLOAD_SEGMENT, k.RESPONSE_SEGMENT_DOWNLOAD), (sc.SCS_UPLOAD_INITIATE, k.RESPONSE_UPLOAD),
             (sc.SCS_DOWNLOAD_INITIATE, k.RESPONSE_DOWNLOAD)]
    assert all(ours << 5 == theirs for ours, theirs in pairs), pairs
    assert (sc.EXPEDITED, sc.SIZE_INDICATED, sc.TOGGLE, sc.NO_MORE_SEGMENTS) == \
        (k.EXPEDITED, k.SIZE_SPECIFIED, k.TOGGLE_BIT, k.NO_MORE_DATA)


@pytest.mark.parametrize("n", [0, 1, 6, 7])
def test_sdo_segments_round_trip(n: int) -> None:
    chunk = bytes(range(1, n + 1))
    for build, ccs in ((sc.download_segment, sc.CCS_DOWNLOAD_SEGMENT), (sc.upload_segment, sc.SCS_UPLOAD_SEGMENT)):
        for toggle in (0, 1):
            for last in (False, True):
                f = build(toggle, chunk, last)
                assert len(f) == 8 and sc.command(f) == ccs and sc.toggle(f) == toggle
                assert sc.segment_data(f) == (chunk, last)
    with pytest.raises(ValueError, match="0..7"):
        sc.download_segment(0, bytes(8), True)


def test_sdo_initiate_frames_round_trip() -> None:
    for n in (1, 2, 3, 4):
        data = bytes(range(10, 10 + n))
        for f in (sc.expedited_download(0x2000, 3, data), sc.expedited_upload_response(0x2000, 3, data)):
            assert sc.is_expedited(f) and sc.expedited_data(f) == data and sc.multiplexer(f) == (0x2000, 3)
    no_size = bytes((sc.CCS_DOWNLOAD_INITIATE << 5 | sc.EXPEDITED,)) + b"\0\x20\x03" + b"\x01\x02\x03\x04"
    assert sc.expedited_data(no_size) == b"\x01\x02\x03\x04"       # size not indicated: all 4 bytes
    for f in (sc.download_initiate(0x1008, 0, 300), sc.upload_initiate_response(0x1008, 0, 300)):
        assert not sc.is_expedited(f) and sc.indicated_size(f) == 300
    assert sc.indicated_size(bytes((sc.SCS_UPLOAD_INITIATE << 5,)) + bytes(7)) is None
    assert sc.upload_segment_request(1) == b"\x70" + bytes(7)
    assert sc.download_segment_response(1) == b"\x30" + bytes(7)


def test_abort_texts() -> None:
    assert p.abort_text(0x06020000) == "object does not exist in the object dictionary"
    assert p.abort_text(0x06040041) == "object cannot be mapped to the PDO"
    assert p.abort_text(0x12345678) == "unknown abort code 0x12345678"
    assert all(t and t[0].islower() or t[0].isupper() for t in p.SDO_ABORT_TEXT.values())
    assert len(p.SDO_ABORT_TEXT) >= 30
