"""EMCY error codes (CiA 301 / CiA 402) -> text and policy; SocketCAN error-frame classes -> policy.

Policy per EMCY code:
  STOP  a fault: latched in Feedback.emcy_fault, the tick stops all four drives;
  WARN  counted and logged, the robot keeps running (the drive reports the condition, it still works);
  CLEAR 0x00xx "error reset / no error": the drive's fault is gone (the tick's latch stays until reset).
Unknown codes are faults: a drive reporting something this table does not know is not trusted.
Communication faults additionally need NMT reset-communication before the fault reset.
"""

from __future__ import annotations

from enum import IntEnum


class Policy(IntEnum):
    CLEAR = 0
    WARN = 1
    STOP = 2


# Exact codes first, then the class of the high byte(s). (text, policy, communication fault)
_EXACT: dict[int, tuple[str, Policy, bool]] = {
    0x0000: ("error reset / no error", Policy.CLEAR, False),
    0x1000: ("generic error", Policy.STOP, False),
    0x2310: ("continuous over-current", Policy.STOP, False),
    0x2320: ("short circuit / earth leakage", Policy.STOP, False),
    0x3210: ("DC link over-voltage", Policy.STOP, False),
    0x3220: ("DC link under-voltage", Policy.STOP, False),
    0x4210: ("excess device temperature", Policy.STOP, False),
    0x4310: ("excess drive temperature", Policy.STOP, False),
    0x5441: ("safe torque off / enable input inactive", Policy.STOP, False),
    0x6010: ("software reset (watchdog)", Policy.STOP, False),
    0x7121: ("motor blocked", Policy.STOP, False),
    0x7305: ("incremental sensor 1 fault", Policy.STOP, False),
    0x7500: ("communication error", Policy.STOP, True),
    0x8110: ("CAN overrun (frames lost)", Policy.WARN, False),
    0x8120: ("CAN in error passive mode", Policy.WARN, False),
    0x8130: ("life guard / heartbeat consumer error", Policy.STOP, True),
    0x8140: ("recovered from bus-off", Policy.STOP, True),
    0x8150: ("CAN-ID collision", Policy.STOP, True),
    0x8210: ("PDO not processed: length error", Policy.STOP, True),
    0x8220: ("PDO length exceeded", Policy.STOP, True),
    0x8240: ("unexpected SYNC data length", Policy.STOP, True),
    0x8250: ("RPDO timeout", Policy.STOP, True),
    0x8311: ("excess torque", Policy.STOP, False),
    0x8611: ("following error", Policy.STOP, False),
    0x9000: ("external error", Policy.STOP, False),
    0xFF00: ("device specific", Policy.STOP, False),
}

_CLASSES: tuple[tuple[int, int, str, Policy, bool], ...] = (
    # (mask, value, text, policy, communication)
    (0xFF00, 0x0000, "error reset / no error", Policy.CLEAR, False),
    (0xFF00, 0x8100, "communication", Policy.STOP, True),
    (0xFF00, 0x8200, "protocol error", Policy.STOP, True),
    (0xF000, 0x1000, "generic error", Policy.STOP, False),
    (0xF000, 0x2000, "current", Policy.STOP, False),
    (0xF000, 0x3000, "voltage", Policy.STOP, False),
    (0xFF00, 0x4100, "ambient temperature", Policy.WARN, False),
    (0xF000, 0x4000, "temperature", Policy.STOP, False),
    (0xF000, 0x5000, "device hardware", Policy.STOP, False),
    (0xF000, 0x6000, "device software", Policy.STOP, False),
    (0xF000, 0x7000, "additional modules", Policy.STOP, False),
    (0xF000, 0x8000, "monitoring", Policy.STOP, False),
    (0xF000, 0x9000, "external error", Policy.STOP, False),
    (0xFF00, 0xF000, "additional functions", Policy.STOP, False),
    (0xFF00, 0xFF00, "device specific", Policy.STOP, False),
)


def classify(code: int) -> tuple[str, Policy, bool]:
    """(text, policy, communication fault) of an EMCY error code."""
    hit = _EXACT.get(code)
    if hit is not None:
        return hit
    for mask, value, text, policy, comm in _CLASSES:
        if code & mask == value:
            return (f"{text} (0x{code:04X})", policy, comm)
    return (f"unknown error 0x{code:04X}", Policy.STOP, False)


def describe(code: int, register: int = 0) -> str:
    text, policy, comm = classify(code)
    extra = ", communication fault" if comm else ""
    return f"EMCY 0x{code:04X} {text} [{policy.name.lower()}{extra}], error register 0x{register:02X}"


# A precomputed table over the whole u16 code space keeps the loop's lookup to one index.
POLICY_TABLE: tuple[int, ...] = tuple(int(classify(c)[1]) for c in range(0x10000))
COMM_TABLE: tuple[bool, ...] = tuple(classify(c)[2] for c in range(0x10000))


# --- SocketCAN error frames (linux/can/error.h) -------------------------------------------------
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

# data[1] of a CAN_ERR_CRTL frame
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

ERROR_CLASSES: tuple[tuple[int, str], ...] = (
    (CAN_ERR_TX_TIMEOUT, "tx timeout"),
    (CAN_ERR_LOSTARB, "lost arbitration"),
    (CAN_ERR_CRTL, "controller problem"),
    (CAN_ERR_PROT, "protocol violation"),
    (CAN_ERR_TRX, "transceiver"),
    (CAN_ERR_ACK, "no ACK"),
    (CAN_ERR_BUSOFF, "bus-off"),
    (CAN_ERR_BUSERROR, "bus error"),
    (CAN_ERR_RESTARTED, "controller restarted"),
)
# Classes that stop the robot: the local controller cannot be trusted to deliver the cycle.
# Error warning, lost arbitration, protocol and ACK errors are counted only: a missing drive shows up
# as missing TPDOs and heartbeats within a few cycles anyway.
STOP_CLASSES = CAN_ERR_BUSOFF | CAN_ERR_RESTARTED
STOP_CRTL = (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW
             | CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)


def error_frame_stops(can_id: int, data: bytes | bytearray) -> bool:
    """Policy of a SocketCAN error frame: True = bus-off / controller problem, stop the robot."""
    if can_id & STOP_CLASSES:
        return True
    return bool(can_id & CAN_ERR_CRTL and len(data) > 1 and data[1] & STOP_CRTL)


def describe_error_frame(can_id: int, data: bytes | bytearray) -> str:
    names = [name for bit, name in ERROR_CLASSES if can_id & bit]
    verdict = "stop" if error_frame_stops(can_id, data) else "count"
    return f"CAN error frame 0x{can_id:03X} ({', '.join(names) or 'unclassified'}) [{verdict}]"
