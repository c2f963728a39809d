"""Golden bytes for every frame of the controller side, and the CiA 402 state logic.

All byte vectors are hand-computed from CiA 301 / CiA 402 and design.md section 3 (little-endian,
layouts TPDO1 = 0x6041 u16 | 0x6064 i32 | 0x6077 i16, RPDO1 = 0x6040 u16 | 0x6071 i16,
TPDO2 = 0x606C i32 | 0x603F u16 | 0x6061 i8, EMCY = code u16 | register u8 | 5 vendor bytes).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtcontrol.drivers import cia402 as c
from rtcontrol.drivers import emcy
from rtcontrol.runtime.io import DriveRequest, DriveState


# --- frames -----------------------------------------------------------------------------------------
def test_sync_frame_and_counter():
    assert c.sync_frame(5) == b"\x05"
    assert c.sync_frame(240) == b"\xf0"
    seq = [1]
    for _ in range(20):
        seq.append(c.next_sync_counter(seq[-1], 16))
    assert seq[:16] == list(range(1, 17)) and seq[16] == 1 and seq[17] == 2
    assert c.next_sync_counter(0, 16) == 1       # the first SYNC after start


def test_nmt_and_heartbeat_frames():
    assert c.nmt_frame(c.NMT_START, 3) == b"\x01\x03"
    assert c.nmt_frame(c.NMT_PRE_OPERATIONAL, 1) == b"\x80\x01"
    assert c.nmt_frame(c.NMT_RESET_COMMUNICATION, 2) == b"\x82\x02"
    assert c.nmt_frame(c.NMT_STOP, 0) == b"\x02\x00"
    assert c.heartbeat_frame(c.HB_OPERATIONAL) == b"\x05"
    assert c.decode_heartbeat(b"\x7f") == 0x7F
    assert c.decode_heartbeat(b"\x85") == 0x05   # toggle bit (node guarding) masked
    assert c.decode_heartbeat(b"\x00") == c.HB_BOOTUP


def test_cob_ids():
    n = 3
    assert (c.COB_EMCY + n, c.COB_TPDO1 + n, c.COB_RPDO1 + n, c.COB_TPDO2 + n) == (0x083, 0x183, 0x203, 0x283)
    assert (c.COB_SDO_TX + n, c.COB_SDO_RX + n, c.COB_HEARTBEAT + n) == (0x583, 0x603, 0x703)
    assert c.COB_HEARTBEAT + 0x7F == 0x77F


def test_rpdo1_golden():
    assert c.encode_rpdo1(0x000F, -250) == bytes.fromhex("0F0006FF")
    assert c.encode_rpdo1(0x0006, 1000) == bytes.fromhex("0600E803")
    assert c.encode_rpdo1(0x0080, 0) == bytes.fromhex("80000000")
    assert c.encode_rpdo1(0x000F, -32768) == bytes.fromhex("0F000080")
    buf = bytearray(4)
    c.RPDO1.pack_into(buf, 0, 0x0007, 1)
    assert bytes(buf) == bytes.fromhex("07000100")


def test_tpdo1_golden():
    assert c.decode_tpdo1(bytes.fromhex("3702803801002C01")) == (0x0237, 80000, 300)
    assert c.decode_tpdo1(bytes.fromhex("0800FEFFFFFF9CFF")) == (0x0008, -2, -100)
    assert c.decode_tpdo1(bytes.fromhex("5002000000800080")) == (0x0250, -2147483648, -32768)
    assert c.decode_tpdo1(bytearray.fromhex("31 02 FF FF FF 7F FF 7F")) == (0x0231, 2147483647, 32767)


def test_tpdo2_golden():
    assert c.decode_tpdo2(bytes.fromhex("409C000010230A")) == (40000, 0x2310, 10)
    assert c.decode_tpdo2(bytes.fromhex("C063FFFF0000FF")) == (-40000, 0, -1)


def test_emcy_golden():
    assert c.decode_emcy(bytes.fromhex("1023050102030405")) == (0x2310, 0x05, b"\x01\x02\x03\x04\x05")
    assert c.decode_emcy(bytes.fromhex("508201")) == (0x8250, 0x01, b"\x00" * 5)   # short frame padded
    assert c.decode_emcy(bytes(8)) == (0, 0, b"\x00" * 5)


def test_pdo_mapping_entries():
    assert [c.mapping_entry(*e) for e in c.TPDO1_MAP] == [0x60410010, 0x60640020, 0x60770010]
    assert [c.mapping_entry(*e) for e in c.RPDO1_MAP] == [0x60400010, 0x60710010]
    assert [c.mapping_entry(*e) for e in c.TPDO2_MAP] == [0x606C0020, 0x603F0010, 0x60610008]
    # the mapped lengths are the frame lengths
    assert sum(b for *_, b in c.TPDO1_MAP) // 8 == c.TPDO1.size == 8
    assert sum(b for *_, b in c.RPDO1_MAP) // 8 == c.RPDO1.size == 4
    assert sum(b for *_, b in c.TPDO2_MAP) // 8 == c.TPDO2.size == 7


def test_sdo_expedited_golden():
    assert c.sdo_download_frame(0x1006, 0, (2000).to_bytes(4, "little")) == bytes.fromhex("23061000D0070000")
    assert c.sdo_download_frame(0x1019, 0, b"\x10") == bytes.fromhex("2F19100010000000")
    assert c.sdo_download_frame(0x1017, 0, (50).to_bytes(2, "little")) == bytes.fromhex("2B17100032000000")
    assert c.sdo_download_frame(0x1600, 1, bytes.fromhex("10004060")) == bytes.fromhex("2300160110004060")
    with pytest.raises(ValueError):
        c.sdo_download_frame(0x1000, 0, b"")
    assert c.decode_sdo_response(bytes.fromhex("6006100000000000")) == (0x60, 0x1006, 0, 0)
    assert c.decode_sdo_response(bytes.fromhex("8019100022000008")) == (0x80, 0x1019, 0, 0x08000022)


# --- statusword / controlword ---------------------------------------------------------------------------
@pytest.mark.parametrize("sw, state", [
    (0x0000, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x0010, DriveState.NOT_READY_TO_SWITCH_ON),     # bit 4 voltage enabled is ignored
    (0x0250, DriveState.SWITCH_ON_DISABLED),
    (0x0040, DriveState.SWITCH_ON_DISABLED),
    (0x0231, DriveState.READY_TO_SWITCH_ON),
    (0x0021, DriveState.READY_TO_SWITCH_ON),
    (0x0233, DriveState.SWITCHED_ON),
    (0x0237, DriveState.OPERATION_ENABLED),
    (0x1637, DriveState.OPERATION_ENABLED),          # manufacturer / target-reached bits ignored
    (0x0217, DriveState.QUICK_STOP_ACTIVE),
    (0x0007, DriveState.QUICK_STOP_ACTIVE),
    (0x021F, DriveState.FAULT_REACTION_ACTIVE),
    (0x0218, DriveState.FAULT),
    (0x0238, DriveState.FAULT),
    (0x0008, DriveState.FAULT),
    (0x0001, DriveState.UNKNOWN),
])
def test_statusword(sw, state):
    assert c.drive_state(sw) == state


def test_enable_sequence_words():
    S = DriveState
    assert c.enable_word(S.SWITCH_ON_DISABLED, False) == 0x06
    assert c.enable_word(S.READY_TO_SWITCH_ON, False) == 0x07
    assert c.enable_word(S.SWITCHED_ON, False) == 0x07     # waits for the others
    assert c.enable_word(S.SWITCHED_ON, True) == 0x0F
    assert c.enable_word(S.OPERATION_ENABLED, True) == 0x0F
    assert c.enable_word(S.FAULT, True) == 0x00            # never an automatic reset
    assert c.enable_word(S.QUICK_STOP_ACTIVE, True) == 0x00
    assert c.enable_word(S.NOT_READY_TO_SWITCH_ON, True) == 0x00
    assert c.ENABLE_TARGET[0x06] == S.READY_TO_SWITCH_ON
    assert c.ENABLE_TARGET[0x07] == S.SWITCHED_ON
    assert c.ENABLE_TARGET[0x0F] == S.OPERATION_ENABLED


def test_disable_quick_stop_reset_words():
    S = DriveState
    assert c.controlword_for(DriveRequest.DISABLE, S.OPERATION_ENABLED, True) == 0x06
    assert c.controlword_for(DriveRequest.DISABLE, S.SWITCHED_ON, True) == 0x06
    assert c.controlword_for(DriveRequest.DISABLE, S.READY_TO_SWITCH_ON, True) == 0x00
    assert c.controlword_for(DriveRequest.DISABLE, S.SWITCH_ON_DISABLED, True) == 0x00
    assert c.controlword_for(DriveRequest.QUICK_STOP, S.OPERATION_ENABLED, True) == 0x02
    assert c.controlword_for(DriveRequest.QUICK_STOP, S.QUICK_STOP_ACTIVE, True) == 0x02
    assert c.controlword_for(DriveRequest.QUICK_STOP, S.SWITCH_ON_DISABLED, True) == 0x00
    assert c.controlword_for(DriveRequest.ENABLE, S.READY_TO_SWITCH_ON, True) == 0x07
    # fault reset: edge 0x00 -> 0x80, held, released after the hold limit, nothing outside FAULT
    assert c.fault_reset_word(S.FAULT, 0x00, 0, 5) == 0x80
    assert c.fault_reset_word(S.FAULT, 0x80, 3, 5) == 0x80
    assert c.fault_reset_word(S.FAULT, 0x80, 5, 5) == 0x00
    assert c.fault_reset_word(S.SWITCH_ON_DISABLED, 0x80, 1, 5) == 0x00


# --- scaling ----------------------------------------------------------------------------------------
SCALE = c.DriveScaling(units_per_rev=80000.0, gear_ratio=10.0, rated_torque_mnm=500, max_permille=1000)


def test_scaling_closed_forms():
    # 1 per mille = 0.5 mN m * 10 at the joint = 0.005 N m
    assert math.isclose(SCALE.nm_per_permille, 0.005)
    assert SCALE.torque_to_permille(1.0) == 200
    assert SCALE.torque_to_permille(-0.0124) == -2
    assert SCALE.torque_to_permille(10.0) == 1000      # clamped to 0x6072
    assert SCALE.torque_to_permille(-1e9) == -1000
    assert SCALE.torque_to_permille(float("nan")) == 0
    assert math.isclose(SCALE.permille_to_torque(-300), -1.5)
    assert math.isclose(SCALE.units_to_rad(20000), math.pi / 2)
    assert math.isclose(SCALE.rad_per_unit, 2 * math.pi / 80000)
    assert SCALE.rad_to_units(-math.pi) == -40000


@given(st.floats(-4.99, 4.99))
def test_torque_quantisation(tau):
    p = SCALE.torque_to_permille(tau)
    assert abs(SCALE.permille_to_torque(p) - tau) <= 0.5 * SCALE.nm_per_permille + 1e-12


def test_int32_delta_golden():
    assert c.int32_delta(-2147483648, 2147483647) == 1
    assert c.int32_delta(2147483647, -2147483648) == -1
    assert c.int32_delta(5, 3) == 2
    assert c.int32_delta(-5, 5) == -10


@given(st.integers(-2**31, 2**31 - 1),
       st.lists(st.integers(-2**30, 2**30), min_size=1, max_size=40))
def test_unwrap_recovers_true_count(start, steps):
    true = start
    raw_prev = start
    acc = start
    for d in steps:
        true += d
        raw = ((true + 2**31) % 2**32) - 2**31      # what an int32 0x6064 shows
        acc += c.int32_delta(raw, raw_prev)
        raw_prev = raw
        assert acc == true


# --- EMCY and error-frame policy -------------------------------------------------------------------------
@pytest.mark.parametrize("code, policy, comm", [
    (0x0000, emcy.Policy.CLEAR, False),
    (0x0001, emcy.Policy.CLEAR, False),
    (0x2310, emcy.Policy.STOP, False),
    (0x2311, emcy.Policy.STOP, False),
    (0x3210, emcy.Policy.STOP, False),
    (0x4110, emcy.Policy.WARN, False),
    (0x4310, emcy.Policy.STOP, False),
    (0x8110, emcy.Policy.WARN, False),
    (0x8120, emcy.Policy.WARN, False),
    (0x8130, emcy.Policy.STOP, True),
    (0x8250, emcy.Policy.STOP, True),
    (0x8611, emcy.Policy.STOP, False),
    (0xFF12, emcy.Policy.STOP, False),
    (0xA000, emcy.Policy.STOP, False),     # no such class: untrusted, stop
])
def test_emcy_policy(code, policy, comm):
    text, pol, is_comm = emcy.classify(code)
    assert (pol, is_comm) == (policy, comm)
    assert emcy.POLICY_TABLE[code] == policy and emcy.COMM_TABLE[code] == comm
    assert f"0x{code:04X}" in emcy.describe(code, 0x11)


def test_error_frame_policy():
    assert emcy.error_frame_stops(emcy.CAN_ERR_BUSOFF, b"")
    assert emcy.error_frame_stops(emcy.CAN_ERR_RESTARTED, b"")
    assert emcy.error_frame_stops(emcy.CAN_ERR_CRTL, b"\x00\x10" + bytes(6))      # rx passive
    assert emcy.error_frame_stops(emcy.CAN_ERR_CRTL, b"\x00\x01" + bytes(6))      # rx overflow
    assert not emcy.error_frame_stops(emcy.CAN_ERR_CRTL, b"\x00\x04" + bytes(6))  # rx warning
    assert not emcy.error_frame_stops(emcy.CAN_ERR_ACK, bytes(8))
    assert not emcy.error_frame_stops(emcy.CAN_ERR_LOSTARB | emcy.CAN_ERR_PROT, bytes(8))
    assert "bus-off" in emcy.describe_error_frame(0x040, b"")
