"""Tests of drivers.protocol: COB-IDs, classify, NMT/heartbeat/EMCY/PDO codecs, SDO helpers, abort texts."""
from __future__ import annotations

import struct

import pytest
from hypothesis import given, strategies as st

from drivers import protocol as p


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
    assert p.encode_nmt(p.NMT_START, 0) == b"\x01\x00"
    assert p.encode_nmt(p.NMT_RESET_COMM, 7) == b"\x82\x07"
    assert p.decode_nmt(b"\x80\x10") == (0x80, 16)
    with pytest.raises(ValueError, match="0x03"):
        p.encode_nmt(0x03, 1)
    with pytest.raises(ValueError, match="128"):
        p.encode_nmt(p.NMT_STOP, 128)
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
    req = p.sdo_upload_request(0x1018, 1)
    assert req == b"\x40\x18\x10\x01\x00\x00\x00\x00"
    assert p.sdo_command(req) == p.SDO_CCS_UPLOAD_INITIATE
    dl = p.sdo_expedited_download(0x1017, 0, struct.pack("<H", 100))
    assert dl == b"\x2b\x17\x10\x00\x64\x00\x00\x00"  # 0x2B: expedited, size, 2 bytes
    assert p.sdo_expedited_upload_response(0x1000, 0, struct.pack("<I", 0x20192))[0] == 0x43
    assert p.sdo_download_response(0x6040, 0)[0] == 0x60
    ab = p.sdo_abort(0x1234, 5, p.SDO_ABORT_NO_OBJECT)
    assert p.sdo_command(ab) == p.SDO_CS_ABORT
    assert p.decode_sdo_abort(ab) == (0x1234, 5, 0x06020000)
    assert p.sdo_index(ab) == (0x1234, 5)
    with pytest.raises(ValueError, match="1..4"):
        p.sdo_expedited_download(0x1000, 0, b"12345")


def test_abort_texts() -> None:
    assert p.abort_text(0x06020000) == "object does not exist in the object dictionary"
    assert p.abort_text(0x06040041) == "object cannot be mapped to the PDO"
    assert p.abort_text(0x12345678) == "unknown abort code 0x12345678"
    assert all(t and t[0].islower() or t[0].isupper() for t in p.SDO_ABORT_TEXT.values())
    assert len(p.SDO_ABORT_TEXT) >= 30
