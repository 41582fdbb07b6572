"""The nhgen NXT link protocol, host side (the NXT side is templates/nxt/nh_proto.c).

Framing is ECRobot's Bluetooth packet: ``[len & 0xff, len >> 8]`` then ``len``
payload bytes, at most 126 towards the NXT (``ecrobot_read_bt_packet``) and 254
from it.  A payload is one message::

    off  size  field
    0    1     version (2)
    1    1     type
    2    4     sequence number, u32 LE (host and NXT count separately)
    6    n     body
    6+n  2     CRC-16/CCITT-FALSE of bytes 0..5+n, LE

The byte layout of every body is in docs/nxt.md.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

#: 2: the telemetry carries the last refused PARAM_SET (seq, reason, entry, count) at bytes 28..35
VERSION = 2
HEADER = 6
OVERHEAD = 8
MAX_TO_NXT = 126
MAX_FROM_NXT = 254
#: one COMMAND fits in a 126-byte packet: 8 bytes overhead + mode byte + floats
MAX_COMMAND_FLOATS = (MAX_TO_NXT - 8 - 1) // 4
#: the fixed part of a TELEMETRY body, before the PWM bytes
TELEMETRY_FIXED = 36
#: a TELEMETRY frame: 8 bytes overhead + 36 fixed bytes + up to 3 PWM bytes + floats
MAX_TELEMETRY_FLOATS = (MAX_FROM_NXT - 8 - TELEMETRY_FIXED - 3) // 4
#: a PARAM_SET fits in a 126-byte packet: 8 bytes overhead + count byte + (index, f32) entries
MAX_PARAM_ENTRIES = (MAX_TO_NXT - 8 - 1) // 5

HELLO = 0x01
HEARTBEAT = 0x02
COMMAND = 0x10
STOP = 0x11
PARAM_SET = 0x20
TELEMETRY = 0x81

STOP_REASONS = {
    0: "none",
    1: "not started",
    2: "link timeout",
    3: "corrupt frame",
    4: "out-of-order frame",
    5: "host stop",
    6: "bad message",
    7: "law non-finite",
}

#: why the NXT refused a PARAM_SET (telemetry byte ``param_refusal``); a refused update changes no
#: parameter and does not stop the motors.  A frame that fails the CRC is not known to be a
#: PARAM_SET: it is counted as corrupt and stops the motors (reason 3), as every corrupt frame does.
REFUSALS = {
    0: "none",
    1: "malformed body",
    2: "index out of the table",
    3: "non-finite value",
    4: "value out of bounds",
}


class ProtocolError(ValueError):
    """A malformed frame or message."""


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); crc16(b"123456789") == 0x29B1."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def encode_payload(mtype: int, seq: int, body: bytes = b"") -> bytes:
    head = struct.pack("<BBI", VERSION, mtype, seq & 0xFFFFFFFF) + body
    return head + struct.pack("<H", crc16(head))


def frame(payload: bytes, limit: int = MAX_TO_NXT) -> bytes:
    if len(payload) > limit:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {limit}")
    return struct.pack("<H", len(payload)) + payload


def decode_payload(payload: bytes) -> tuple[int, int, bytes]:
    """(type, seq, body) of a well-formed payload; ProtocolError otherwise."""
    if len(payload) < OVERHEAD:
        raise ProtocolError("short payload")
    if crc16(payload[:-2]) != struct.unpack_from("<H", payload, len(payload) - 2)[0]:
        raise ProtocolError("CRC mismatch")
    if payload[0] != VERSION:
        raise ProtocolError(f"protocol version {payload[0]}")
    return payload[1], struct.unpack_from("<I", payload, 2)[0], payload[HEADER:-2]


class FrameDecoder:
    """Splits a byte stream into payloads; resynchronises on a bad header."""

    def __init__(self, limit: int = MAX_FROM_NXT):
        self.buf = bytearray()
        self.limit = limit
        self.resyncs = 0

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        out = []
        while len(self.buf) >= 2:
            n = self.buf[0] | (self.buf[1] << 8)
            if n < OVERHEAD or n > self.limit:
                del self.buf[0]
                self.resyncs += 1
                continue
            if len(self.buf) < 2 + n:
                break
            out.append(bytes(self.buf[2:2 + n]))
            del self.buf[:2 + n]
        return out


# ---------------------------------------------------------------- message bodies
#: the largest finite float32 (a value above it has no IEEE single representation)
F32_MAX = 3.4028234663852886e38


def f32(v) -> bytes:
    """``v`` as a little-endian IEEE single; ProtocolError if it is not a finite float32."""
    v = float(v)
    if not (abs(v) <= F32_MAX):
        raise ProtocolError(f"{v!r} is not a finite float32 (|value| <= {F32_MAX:.7g})")
    return struct.pack("<f", v)


def command_body(mode_id: int, values) -> bytes:
    if not 0 <= int(mode_id) <= 255:
        raise ProtocolError(f"mode id {mode_id} is not a byte")
    return struct.pack("<B", mode_id) + b"".join(f32(v) for v in values)


def param_body(updates: list[tuple[int, float]]) -> bytes:
    if len(updates) > 255 or any(not 0 <= int(i) <= 255 for i, _ in updates):
        raise ProtocolError("a PARAM_SET holds at most 255 updates with byte indices")
    return struct.pack("<B", len(updates)) + b"".join(struct.pack("<B", i) + f32(v) for i, v in updates)


@dataclass
class Telemetry:
    """One TELEMETRY message (body layout in docs/nxt.md)."""

    seq: int
    time_ms: int
    last_rx_seq: int
    param_seq: int
    control_ms: int
    running: bool
    stop_reason: int
    law_status: int
    mode: int
    rx_ok: int
    rx_corrupt: int
    rx_seq_err: int
    tx_dropped: int
    pwm: tuple[int, ...]
    values: dict[str, float] = field(default_factory=dict)
    #: the last refused PARAM_SET: its seq (0: none yet), reason (REFUSALS), the entry that failed
    #: (its position in the PARAM_SET) and the number of refusals so far
    refused_seq: int = 0
    refusal: int = 0
    refused_entry: int = 0
    refusals: int = 0

    @property
    def reason(self) -> str:
        return STOP_REASONS.get(self.stop_reason, f"reason {self.stop_reason}")

    @property
    def refusal_text(self) -> str:
        return REFUSALS.get(self.refusal, f"refusal {self.refusal}")


TELEMETRY_HEAD = "<IIIIBBBBHHHHIBBH"


def telemetry_body(time_ms: int, last_rx_seq: int, param_seq: int, control_ms: int, running: int,
                   stop_reason: int, law_status: int, mode: int, counters=(0, 0, 0, 0),
                   refused=(0, 0, 0, 0), pwm=(), values=()) -> bytes:
    """A TELEMETRY body as the NXT writes it (for tests and fake ports)."""
    return (struct.pack(TELEMETRY_HEAD, time_ms, last_rx_seq, param_seq, control_ms, running, stop_reason,
                        law_status, mode, *counters, *refused)
            + struct.pack(f"<{len(pwm)}b", *pwm) + b"".join(struct.pack("<f", v) for v in values))


def parse_telemetry(seq: int, body: bytes, n_motors: int, names: list[str]) -> Telemetry:
    need = TELEMETRY_FIXED + n_motors + 4 * len(names)
    if len(body) != need:
        raise ProtocolError(f"telemetry body of {len(body)} bytes, expected {need}")
    (t, last, pseq, cms, st, rs, ls, md, ok, cor, se, txd,
     rseq, rr, rent, rcount) = struct.unpack_from(TELEMETRY_HEAD, body, 0)
    pwm = struct.unpack_from(f"<{n_motors}b", body, TELEMETRY_FIXED)
    vals = struct.unpack_from(f"<{len(names)}f", body, TELEMETRY_FIXED + n_motors)
    return Telemetry(seq, t, last, pseq, cms, bool(st), rs, ls, md, ok, cor, se, txd, tuple(pwm),
                     dict(zip(names, vals)), rseq, rr, rent, rcount)
