"""The A1's low-level UDP wire format, byte for byte as unitree_legged_sdk v3.3.1 puts it on the wire.

The SDK's structs (`comm.h`, `#pragma pack(1)`: LowCmd 730 B, LowState 891 B) are what a caller
fills and reads; the library converts them to shorter packets, 610 B sent and 771 B received.
Both are numpy structured dtypes here (explicit offsets, little endian): `LOW_CMD` / `LOW_STATE`
the structs, `LOW_CMD_WIRE` / `LOW_STATE_WIRE` the packets. Checked against 255 golden vectors
recorded from the official amd64 library (`shared/a1_sdk_golden/`, tests/test_a1_wire.py).

LowCmd on the wire, 610 B (offset: field)

    0 levelFlag u8 | 1 commVersion u16 | 3 robotID u16 | 5 SN u32 | 9 bandWidth u8
    10 + 27 i, i = 0..19, motorCmd[i]:
        +0 mode u8 | +1 q f32 | +5 dq f32 | +9 tau i16 | +11 Kp i16 | +13 Kd i16 | +15 reserve u32[3]
    550 led[4] {r, g, b u8} | 562 wirelessRemote u8[40] | 602 reserve u32 | 606 crc u32

LowState on the wire, 771 B

    0..9 the same header
    10 imu (53 B, as in the struct): quaternion f32[4] (w x y z), gyroscope f32[3],
       accelerometer f32[3], rpy f32[3], temperature i8
    63 + 32 i, i = 0..19, motorState[i]:
        +0 mode u8 | +1 q f32 | +5 dq f32 | +9 ddq i16 | +11 tauEst i16 | +13 q_raw f32
        +17 dq_raw f32 | +21 ddq_raw i16 | +23 temperature i8 | +24 reserve u32[2]
    703 footForce i16[4] | 711 footForceEst i16[4] | 719 tick u32 | 723 wirelessRemote u8[40]
    763 reserve u32 | 767 crc u32

Scaling. Command: wire tau = tau·256, Kp = Kp·32, Kd = Kd·16. State: ddq = wire·1,
tauEst = wire/256, ddq_raw = wire·1. Every other field is copied bit for bit (levelFlag too:
the SDK checks it nowhere).

Wrap vs clamp. The SDK converts float → int16 by a float32 multiply, a truncation toward zero to
int32 (cvttss2si) and keeping the low 16 bits: the value WRAPS, it does not saturate (tau 128 →
−32768, 200 → −14336, 256 → 0; Kp 5000 → 28928). A product outside int32, inf or NaN becomes
0x80000000, so 0 on the wire (tau 1e10 → 0). `sdk_int16` reproduces this exactly, because the
golden vectors need byte equality; the product is taken in float64, which equals the float32
product whenever that is finite (the scales are powers of two) and is outside int32 whenever it
is not. `LowCmdCodec.encode` is this raw SDK path. A robot must be driven through
`LowCmdCodec.encode_clamped`: it refuses a non-finite q, dq, tau, Kp or Kd and a negative gain
(ValueError naming the field, motor, value and allowed range) and clamps |tau| ≤ 32767/256,
Kp ≤ 32767/32, Kd ≤ 32767/16 before converting, so nothing can wrap.

CRC (the SDK's crc32_core): crc = 0xFFFFFFFF; for each little-endian u32 word w, for each bit
of w from the most significant: crc = (crc << 1) ^ ((crc >> 31 ^ bit) ? 0x04C11DB7 : 0); no
reflection, no final xor. That is CRC-32/MPEG-2 over each word's bytes reversed. It covers the
first len/4 − 1 words: 151 words = bytes 0..603 of the command (CRC at 606), 191 words = bytes
0..763 of the state (CRC at 767). Outside the CRC, so never checked: command bytes 604–605 and
state bytes 764–766 (the top of `reserve`). `crc32` runs it through zlib's table-driven C CRC:
zlib's reflected CRC-32 of the bit-reversed stream is the bit-reversed MPEG-2 CRC.

footForceEst is on the wire (offset 711) although the SDK's GetRecv(LowState&) never writes it
(nor crc) into the caller's struct; decoding here does write both.

Use: a `LowCmdCodec` / `LowStateCodec` owns a struct record (`record`, 0-d, e.g.
`record["motorCmd"]["tau"][k]`) and a packet buffer (`wire`, uint8, sendable as it is), both
preallocated and overwritten by every call; one per sender or receiver (they are not shared
between threads). A decode that fails the length or CRC check raises WireLengthError or
WireCrcError (both ValueError) and leaves `record` as it was, as GetRecv keeps the last good
packet. `encode_cmd`, `decode_state`, … are one-off conversions for tests and tools.
"""

from __future__ import annotations

import zlib

import numpy as np


def _packed(fields, itemsize: int) -> np.dtype:
    names, formats, offsets = zip(*fields)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})
    assert dtype.itemsize == itemsize
    return dtype


def _header(*rest):
    return [("levelFlag", "u1", 0), ("commVersion", "<u2", 1), ("robotID", "<u2", 3),
            ("SN", "<u4", 5), ("bandWidth", "u1", 9), *rest]


LED = _packed([("r", "u1", 0), ("g", "u1", 1), ("b", "u1", 2)], 3)
IMU = _packed([("quaternion", ("<f4", 4), 0), ("gyroscope", ("<f4", 3), 16), ("accelerometer", ("<f4", 3), 28),
               ("rpy", ("<f4", 3), 40), ("temperature", "i1", 52)], 53)

# The SDK's structs: what a caller fills (LowCmd) and reads (LowState).
MOTOR_CMD = _packed([("mode", "u1", 0), ("q", "<f4", 1), ("dq", "<f4", 5), ("tau", "<f4", 9), ("Kp", "<f4", 13),
                     ("Kd", "<f4", 17), ("reserve", ("<u4", 3), 21)], 33)
LOW_CMD = _packed(_header(("motorCmd", (MOTOR_CMD, 20), 10), ("led", (LED, 4), 670),
                          ("wirelessRemote", ("u1", 40), 682), ("reserve", "<u4", 722), ("crc", "<u4", 726)), 730)
MOTOR_STATE = _packed([("mode", "u1", 0), ("q", "<f4", 1), ("dq", "<f4", 5), ("ddq", "<f4", 9), ("tauEst", "<f4", 13),
                       ("q_raw", "<f4", 17), ("dq_raw", "<f4", 21), ("ddq_raw", "<f4", 25), ("temperature", "i1", 29),
                       ("reserve", ("<u4", 2), 30)], 38)
LOW_STATE = _packed(_header(("imu", IMU, 10), ("motorState", (MOTOR_STATE, 20), 63),
                            ("footForce", ("<i2", 4), 823), ("footForceEst", ("<i2", 4), 831), ("tick", "<u4", 839),
                            ("wirelessRemote", ("u1", 40), 843), ("reserve", "<u4", 883), ("crc", "<u4", 887)), 891)

# The packets on the wire.
MOTOR_CMD_WIRE = _packed([("mode", "u1", 0), ("q", "<f4", 1), ("dq", "<f4", 5), ("tau", "<i2", 9), ("Kp", "<i2", 11),
                          ("Kd", "<i2", 13), ("reserve", ("<u4", 3), 15)], 27)
LOW_CMD_WIRE = _packed(_header(("motorCmd", (MOTOR_CMD_WIRE, 20), 10), ("led", (LED, 4), 550),
                               ("wirelessRemote", ("u1", 40), 562), ("reserve", "<u4", 602), ("crc", "<u4", 606)), 610)
MOTOR_STATE_WIRE = _packed([("mode", "u1", 0), ("q", "<f4", 1), ("dq", "<f4", 5), ("ddq", "<i2", 9),
                            ("tauEst", "<i2", 11), ("q_raw", "<f4", 13), ("dq_raw", "<f4", 17), ("ddq_raw", "<i2", 21),
                            ("temperature", "i1", 23), ("reserve", ("<u4", 2), 24)], 32)
LOW_STATE_WIRE = _packed(_header(("imu", IMU, 10), ("motorState", (MOTOR_STATE_WIRE, 20), 63),
                                 ("footForce", ("<i2", 4), 703), ("footForceEst", ("<i2", 4), 711),
                                 ("tick", "<u4", 719), ("wirelessRemote", ("u1", 40), 723), ("reserve", "<u4", 763),
                                 ("crc", "<u4", 767)), 771)

CMD_SIZE = LOW_CMD_WIRE.itemsize  # 610
STATE_SIZE = LOW_STATE_WIRE.itemsize  # 771

CMD_SCALE = np.array([256.0, 32.0, 16.0])  # tau, Kp, Kd → int16
STATE_SCALE = np.array([1.0, 256.0, 1.0])  # ddq, tauEst, ddq_raw → int16
TAU_MAX = 32767 / 256  # [N m] the largest |tau| the wire holds: 127.99609375
KP_MAX = 32767 / 32  # 1023.96875
KD_MAX = 32767 / 16  # 2047.9375
_CLAMP_LO = np.array([-TAU_MAX, 0.0, 0.0])
_CLAMP_HI = np.array([TAU_MAX, KP_MAX, KD_MAX])
_FLOAT_FIELDS = ("q", "dq", "tau", "Kp", "Kd")  # contiguous in MotorCmd, offsets 1..20
_ALLOWED = {"q": "any finite float32", "dq": "any finite float32",
            "tau": f"finite; clamped into [-{TAU_MAX}, {TAU_MAX}]",
            "Kp": f"finite and >= 0; clamped to <= {KP_MAX}", "Kd": f"finite and >= 0; clamped to <= {KD_MAX}"}


class WireError(ValueError):
    """A packet that is not a valid LowCmd / LowState."""


class WireLengthError(WireError):
    pass


class WireCrcError(WireError):
    pass


# --- CRC ------------------------------------------------------------------------------------

_BITREV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))  # bytes.translate table


def crc32_core(words) -> int:
    """The SDK's crc32_core, bit by bit over u32 words: the specification (`crc32` is the fast one)."""
    crc = 0xFFFFFFFF
    for word in words:
        for bit in range(31, -1, -1):
            feedback = (crc >> 31) ^ ((int(word) >> bit) & 1)
            crc = (crc << 1) & 0xFFFFFFFF
            if feedback:
                crc ^= 0x04C11DB7
    return crc


def crc32(packet) -> int:
    """crc32_core over the first len/4 − 1 little-endian words of `packet` (any bytes-like)."""
    words = np.frombuffer(packet, "<u4", count=len(packet) // 4 - 1)
    # zlib's CRC-32 is the reflected one: feed it each word MSB first as LSB-first bytes (byte
    # order reversed, bits of each byte reversed), drop its final xor and reflect the result.
    stream = words.byteswap().tobytes().translate(_BITREV8)
    reflected = zlib.crc32(stream) ^ 0xFFFFFFFF
    return int.from_bytes(reflected.to_bytes(4, "little").translate(_BITREV8), "big")


def check(packet, size: int, what: str) -> None:
    """Raise WireLengthError or WireCrcError unless `packet` is `size` bytes with a valid CRC."""
    if len(packet) != size:
        raise WireLengthError(f"{what} packet must be {size} bytes, got {len(packet)}")
    carried = int.from_bytes(bytes(packet[size - 4:size]), "little")
    computed = crc32(packet)
    if carried != computed:
        raise WireCrcError(f"{what} CRC mismatch: the packet carries 0x{carried:08x}, "
                           f"bytes 0..{4 * (size // 4 - 1) - 1} give 0x{computed:08x}")


# --- int16 fields ---------------------------------------------------------------------------

def sdk_int16(x, scale, out: np.ndarray) -> np.ndarray:
    """The SDK's float → int16 into `out`: x·scale, truncated toward zero to int32 (0x80000000
    outside int32, for inf and for NaN), low 16 bits kept: it wraps. See the module doc."""
    y = np.multiply(x, scale, dtype=np.float64)
    # |y| < 2^31, False for NaN; y = −2^31 itself truncates to 0x80000000 too, so it may join the rest
    in_int32 = np.abs(y) < 2.0**31
    np.copyto(out, np.where(in_int32, y, 0.0).astype(np.int32), casting="unsafe")  # int32 → int16 keeps the low bits
    return out


# --- codecs ---------------------------------------------------------------------------------

def _span(dtype: np.dtype, first: str, last: str) -> slice:
    """The bytes of `dtype` from field `first` to the end of field `last`."""
    start = dtype.fields[first][1]
    return slice(start, dtype.fields[last][1] + dtype.fields[last][0].itemsize)


def _motor_rows(buffer: np.ndarray, dtype: np.dtype, field: str) -> np.ndarray:
    """`buffer`'s motor array as (20, bytes per motor) uint8."""
    motors, offset = dtype.fields[field]
    return buffer[offset:offset + motors.itemsize].reshape(motors.shape[0], motors.base.itemsize)


class _Codec:
    """A struct record and its wire packet, both preallocated, joined by views: byte runs the two
    share (copied bit for bit) and the motor fields that are float32 in the struct and int16 on
    the wire (scaled). One encode or decode is a handful of vectorised copies and the CRC."""

    WHAT: str
    STRUCT: np.dtype
    WIRE: np.dtype
    MOTORS: str  # the motor array's field
    RUNS: tuple  # (first, last) top-level fields shared bit for bit
    MOTOR_RUNS: tuple  # (first, last) fields of one motor shared bit for bit
    SCALED: tuple  # ((first, last) fields of one motor, int16 = float · scale for each)

    def __init__(self):
        struct_bytes = np.zeros(self.STRUCT.itemsize, np.uint8)
        self.record = struct_bytes.view(self.STRUCT).reshape(())  # the struct's fields, 0-d
        self.wire = np.zeros(self.WIRE.itemsize, np.uint8)  # the packet, sendable as it is
        s_motor, w_motor = self.STRUCT.fields[self.MOTORS][0].base, self.WIRE.fields[self.MOTORS][0].base
        self._struct_rows = s_rows = _motor_rows(struct_bytes, self.STRUCT, self.MOTORS)
        w_rows = _motor_rows(self.wire, self.WIRE, self.MOTORS)
        self._runs = [(struct_bytes[_span(self.STRUCT, *f)], self.wire[_span(self.WIRE, *f)]) for f in self.RUNS]
        self._runs += [(s_rows[:, _span(s_motor, *f)], w_rows[:, _span(w_motor, *f)]) for f in self.MOTOR_RUNS]
        self._scaled = [(s_rows[:, _span(s_motor, *f)].view("<f4"), w_rows[:, _span(w_motor, *f)].view("<i2"),
                         np.asarray(scale, float)) for f, scale in self.SCALED]
        crc_at = self.WIRE.fields["crc"][1]
        self._crc = self.wire[crc_at:crc_at + 4].view("<u4")

    def encode(self) -> np.ndarray:
        """`record` → `wire` exactly as the SDK converts it (int16 fields wrap); returns `wire`."""
        return self._encode([floats for floats, _, _ in self._scaled])

    def decode(self, packet, check_crc: bool = True) -> np.ndarray:
        """A packet → `record` (returned; overwritten by the next decode). A wrong length or CRC
        raises WireLengthError / WireCrcError and leaves `record` as it was."""
        if check_crc:
            check(packet, self.WIRE.itemsize, self.WHAT)
        elif len(packet) != self.WIRE.itemsize:
            raise WireLengthError(f"{self.WHAT} packet must be {self.WIRE.itemsize} bytes, got {len(packet)}")
        self.wire[...] = np.frombuffer(packet, np.uint8)
        for struct_view, wire_view in self._runs:
            struct_view[...] = wire_view
        for floats, ints, scale in self._scaled:
            np.divide(ints, scale, out=floats)  # exact: an int16 over a power of two
        return self.record

    def _encode(self, sources) -> np.ndarray:
        for struct_view, wire_view in self._runs:
            wire_view[...] = struct_view
        for (_, ints, scale), source in zip(self._scaled, sources):
            sdk_int16(source, scale, out=ints)
        self._crc[0] = crc32(self.wire)
        return self.wire


class LowCmdCodec(_Codec):
    """LowCmd ↔ its 610-byte packet. Fill `record` (the SDK's LowCmd fields, e.g.
    `record["motorCmd"]["tau"][k]`), then `encode_clamped()` and send `wire`."""

    WHAT, STRUCT, WIRE, MOTORS = "LowCmd", LOW_CMD, LOW_CMD_WIRE, "motorCmd"
    RUNS = (("levelFlag", "bandWidth"), ("led", "crc"))
    MOTOR_RUNS = (("mode", "dq"), ("reserve", "reserve"))
    SCALED = ((("tau", "Kd"), CMD_SCALE),)

    def __init__(self):
        super().__init__()
        self._floats = self._struct_rows[:, _span(MOTOR_CMD, "q", "Kd")].view("<f4")  # (20, 5): q dq tau Kp Kd
        self._clamped = np.zeros((20, 3))

    def encode_clamped(self) -> np.ndarray:
        """`record` → `wire` with nothing that can wrap: refuses a non-finite q, dq, tau, Kp, Kd or a
        negative gain (ValueError), clamps |tau|, Kp, Kd into what int16 holds; returns `wire`."""
        floats = self._floats
        if not (np.isfinite(floats).all() and floats[:, 3:].min() >= 0):
            bad = ~np.isfinite(floats)
            bad[:, 3:] |= floats[:, 3:] < 0
            k, j = np.argwhere(bad)[0]
            name = _FLOAT_FIELDS[j]
            raise ValueError(f"LowCmd motorCmd[{k}].{name} = {float(floats[k, j])!r} is refused "
                             f"(allowed: {_ALLOWED[name]})")
        np.minimum(floats[:, 2:], _CLAMP_HI, out=self._clamped)  # (np.clip is slower on 60 values)
        np.maximum(self._clamped, _CLAMP_LO, out=self._clamped)
        return self._encode([self._clamped])


class LowStateCodec(_Codec):
    """LowState ↔ its 771-byte packet: `decode(packet)` on the controller's side, `encode()` on the
    robot's (a twin or a test; int16 fields wrap there as they do in the SDK)."""

    WHAT, STRUCT, WIRE, MOTORS = "LowState", LOW_STATE, LOW_STATE_WIRE, "motorState"
    RUNS = (("levelFlag", "imu"), ("footForce", "crc"))
    MOTOR_RUNS = (("mode", "dq"), ("q_raw", "dq_raw"), ("temperature", "reserve"))
    SCALED = ((("ddq", "tauEst"), STATE_SCALE[:2]), (("ddq_raw", "ddq_raw"), STATE_SCALE[2:]))


# --- one-off conversions (each allocates a codec: the hot path keeps its own) ---------------

def encode_cmd(cmd: np.ndarray) -> bytes:
    """A LOW_CMD record → 610 bytes, the SDK's raw conversion (wraps)."""
    codec = LowCmdCodec()
    codec.record[...] = cmd
    return codec.encode().tobytes()


def encode_cmd_clamped(cmd: np.ndarray) -> bytes:
    """A LOW_CMD record → 610 bytes, refused or clamped so that nothing wraps."""
    codec = LowCmdCodec()
    codec.record[...] = cmd
    return codec.encode_clamped().tobytes()


def decode_cmd(packet, check_crc: bool = True) -> np.ndarray:
    return LowCmdCodec().decode(packet, check_crc)


def encode_state(state: np.ndarray) -> bytes:
    codec = LowStateCodec()
    codec.record[...] = state
    return codec.encode().tobytes()


def decode_state(packet, check_crc: bool = True) -> np.ndarray:
    return LowStateCodec().decode(packet, check_crc)
