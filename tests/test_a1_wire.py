"""The A1 wire format (`a1_wire`) against the golden vectors recorded from the official
unitree_legged_sdk v3.3.1 library (shared/a1_sdk_golden/, see its README), and on its own terms:
CRC coverage, length and CRC errors, the SDK's wrapping int16 conversion, the clamping encoder,
round trips.

The golden directory: $SAFECOOP_A1_GOLDEN if set (then it must hold the vectors), else
shared/a1_sdk_golden beside the repository, else /work/shared/a1_sdk_golden; the golden tests
skip, with the places looked in, only when none exists.
"""

import json
import math
import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from safecoop.runtime.backends import a1_wire as w

GOLDEN_COUNTS = {"lowcmd_v3.3.1.jsonl": 120, "lowcmd_edge_v3.3.1.jsonl": 9,
                 "lowstate_v3.3.1.jsonl": 120, "lowstate_edge_v3.3.1.jsonl": 6}
_CANDIDATES = [Path(__file__).resolve().parents[2] / "shared" / "a1_sdk_golden", Path("/work/shared/a1_sdk_golden")]


def _golden_dir() -> Path | None:
    if os.environ.get("SAFECOOP_A1_GOLDEN"):
        return Path(os.environ["SAFECOOP_A1_GOLDEN"])  # explicit: a missing file fails the count test
    return next((path for path in _CANDIDATES if path.is_dir()), None)


GOLDEN = _golden_dir()
SKIP_REASON = ("A1 SDK golden vectors not found: set SAFECOOP_A1_GOLDEN, or put shared/a1_sdk_golden beside "
               f"the repository (looked in {', '.join(map(str, _CANDIDATES))})")
# keys of a vector that are not fields of the SDK's structs
META = {"index", "case", "wire_len", "wire_hex", "Recv_return", "crc_accepted", "lib_crc32_of_first_191_words",
        "crc_in_packet", "GetRecv_prefill"}


def _rows(name: str) -> list[dict]:
    path = GOLDEN / name
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def _vectors(*names: str) -> list:
    if GOLDEN is None:
        return [pytest.param(None, marks=pytest.mark.skip(reason=SKIP_REASON), id="golden-missing")]
    return [pytest.param(row, id=f"{name.split('_v3')[0]}-{row['index']}") for name in names for row in _rows(name)]


def _wire(row) -> bytes:
    return bytes.fromhex(row["wire_hex"])


# --- flat keys such as "motorCmd[3].tau", "imu.rpy[2]", "led[1].g" on a structured record ----

def _path(key: str):
    names, index = [], []
    for name, i in re.findall(r"(\w+)(?:\[(\d+)\])?", key):
        names.append(name)
        index += [int(i)] if i else []
    return names, tuple(index)


def _view(record, key):
    names, index = _path(key)
    for name in names:  # nested fields become trailing array axes: motorState[7].reserve[1] → [7, 1]
        record = record[name]
    return record, index


def _set(record, key, value):
    array, index = _view(record, key)
    array[index] = value


def _get(record, key):
    array, index = _view(record, key)
    return array[index]


def _fill(record, row):
    record[...] = np.zeros((), record.dtype)
    for key, value in row.items():
        if key not in META:
            if isinstance(value, float):
                assert float(np.float32(value)) == value, f"{key} = {value} is not a float32 value"
            _set(record, key, value)


def _mismatches(record, expected: dict, skip=()) -> list[str]:
    """The fields of `record` that differ from the vector's; floats compare as float32 bit
    patterns (so −0.0 and denormals count), not approximately."""
    out = []
    for key, value in expected.items():
        if key in META or key in skip:
            continue
        got = _get(record, key)
        if got.dtype.kind == "f":
            same = int(got.view(np.uint32)) == int(np.float32(value).view(np.uint32))
        else:
            same = int(got) == value
        if not same:
            out.append(f"{key}: decoded {got!r}, SDK {value!r}")
    return out


def _sdk_int16_reference(x: float, scale: float) -> int:
    """The SDK's conversion in plain Python from the golden README: float32 multiply, cvttss2si
    (0x80000000 outside int32, for inf and NaN), low 16 bits."""
    with np.errstate(over="ignore", invalid="ignore"):
        y = float(np.float32(x) * np.float32(scale))
    as_int32 = math.trunc(y) if math.isfinite(y) and -2.0**31 <= y < 2.0**31 else -2**31
    return (as_int32 + 2**15) % 2**16 - 2**15


CMD_INT16 = (("tau", 9, 256), ("Kp", 11, 32), ("Kd", 13, 16))  # field, offset in the wire motor, scale


# --- layout -------------------------------------------------------------------------------

def test_layout_is_the_confirmed_one():
    assert (w.CMD_SIZE, w.STATE_SIZE, w.LOW_CMD.itemsize, w.LOW_STATE.itemsize) == (610, 771, 730, 891)
    offsets = {name: w.LOW_CMD_WIRE.fields[name][1] for name in w.LOW_CMD_WIRE.names}
    assert offsets == {"levelFlag": 0, "commVersion": 1, "robotID": 3, "SN": 5, "bandWidth": 9, "motorCmd": 10,
                       "led": 550, "wirelessRemote": 562, "reserve": 602, "crc": 606}
    motor = {name: w.MOTOR_CMD_WIRE.fields[name][1] for name in w.MOTOR_CMD_WIRE.names}
    assert motor == {"mode": 0, "q": 1, "dq": 5, "tau": 9, "Kp": 11, "Kd": 13, "reserve": 15}
    offsets = {name: w.LOW_STATE_WIRE.fields[name][1] for name in w.LOW_STATE_WIRE.names}
    assert offsets == {"levelFlag": 0, "commVersion": 1, "robotID": 3, "SN": 5, "bandWidth": 9, "imu": 10,
                       "motorState": 63, "footForce": 703, "footForceEst": 711, "tick": 719, "wirelessRemote": 723,
                       "reserve": 763, "crc": 767}
    motor = {name: w.MOTOR_STATE_WIRE.fields[name][1] for name in w.MOTOR_STATE_WIRE.names}
    assert motor == {"mode": 0, "q": 1, "dq": 5, "ddq": 9, "tauEst": 11, "q_raw": 13, "dq_raw": 17, "ddq_raw": 21,
                     "temperature": 23, "reserve": 24}
    assert w.MOTOR_CMD_WIRE.itemsize == 27 and w.MOTOR_STATE_WIRE.itemsize == 32 and w.IMU.itemsize == 53


# --- CRC ----------------------------------------------------------------------------------

def _mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 over bytes, bit by bit (an independent statement of the same CRC)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
    return crc


def test_crc_is_the_sdk_crc32_core_and_crc32_mpeg2_over_reversed_words():
    assert _mpeg2(b"123456789") == 0x0376E6E7  # the published CRC-32/MPEG-2 check value
    rng = np.random.default_rng(3)
    for size in (8, 12, 610, 771):
        packet = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        words = np.frombuffer(packet, "<u4", count=size // 4 - 1)
        assert w.crc32(packet) == w.crc32_core(words) == _mpeg2(words.astype(">u4").tobytes())


@pytest.mark.parametrize("size, covered, crc_at, what", [(610, 604, 606, "LowCmd"), (771, 764, 767, "LowState")])
def test_every_covered_byte_is_checked_and_only_those(size, covered, crc_at, what):
    rng = np.random.default_rng(size)
    packet = bytearray(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    packet[crc_at:crc_at + 4] = w.crc32(packet).to_bytes(4, "little")
    w.check(packet, size, what)
    rejected = []
    for i in range(size):
        flipped = bytearray(packet)
        flipped[i] ^= 0x01 << (i % 8)
        try:
            w.check(flipped, size, what)
        except w.WireCrcError as error:
            assert "CRC mismatch" in str(error) and what in str(error)
            rejected.append(i)
    uncovered = set(range(covered, crc_at))  # cmd 604–605, state 764–766: the top of `reserve`
    assert rejected == [i for i in range(size) if i not in uncovered]


@pytest.mark.parametrize("codec, size", [(w.LowCmdCodec, 610), (w.LowStateCodec, 771)])
def test_a_wrong_length_is_not_a_crc_error(codec, size):
    for length in (0, size - 1, size + 1, 730, 891):
        with pytest.raises(w.WireLengthError, match=f"must be {size} bytes, got {length}$"):
            codec().decode(bytes(length))
    with pytest.raises(w.WireCrcError, match="CRC mismatch"):
        codec().decode(bytes(size))  # all zeros: the right length, the wrong CRC
    assert issubclass(w.WireLengthError, ValueError) and issubclass(w.WireCrcError, ValueError)
    assert not issubclass(w.WireLengthError, w.WireCrcError) and not issubclass(w.WireCrcError, w.WireLengthError)
    with pytest.raises(w.WireLengthError):
        codec().decode(bytes(size - 1), check_crc=False)
    codec().decode(bytes(size), check_crc=False)  # the unchecked path still decodes


# --- the golden vectors ---------------------------------------------------------------------

def test_golden_files_are_complete():
    if GOLDEN is None:
        pytest.skip(SKIP_REASON)
    for name, count in GOLDEN_COUNTS.items():
        assert (GOLDEN / name).is_file(), f"{GOLDEN / name} is missing"
        rows = _rows(name)
        assert len(rows) == count, f"{name}: {len(rows)} vectors, expected {count}"
        size = 610 if name.startswith("lowcmd") else 771
        assert all(row["wire_len"] == size == len(_wire(row)) for row in rows)
    assert sum(GOLDEN_COUNTS.values()) == 255


@pytest.mark.parametrize("row", _vectors("lowcmd_v3.3.1.jsonl", "lowcmd_edge_v3.3.1.jsonl"))
def test_command_encodes_byte_for_byte(row):
    codec = w.LowCmdCodec()
    _fill(codec.record, row)
    packet = codec.encode()
    assert packet is codec.wire  # the preallocated buffer, sendable as it is
    if packet.tobytes() != _wire(row):
        differ = np.flatnonzero(packet != np.frombuffer(_wire(row), np.uint8))
        pytest.fail(f"{row['case']}: bytes {differ.tolist()[:20]} differ from the SDK's")
    assert w.encode_cmd(codec.record) == _wire(row)


@pytest.mark.parametrize("row", _vectors("lowcmd_v3.3.1.jsonl", "lowcmd_edge_v3.3.1.jsonl"))
def test_command_int16_fields_are_the_sdk_conversion(row):
    """Read at the README's offsets, independent of the dtypes: the SDK's truncate-and-wrap."""
    wire = _wire(row)
    for k in range(20):
        for name, offset, scale in CMD_INT16:
            on_wire = struct.unpack_from("<h", wire, 10 + 27 * k + offset)[0]
            assert on_wire == _sdk_int16_reference(row[f"motorCmd[{k}].{name}"], scale), f"motorCmd[{k}].{name}"


@pytest.mark.parametrize("row", _vectors("lowcmd_v3.3.1.jsonl", "lowcmd_edge_v3.3.1.jsonl"))
def test_command_decodes_and_reencodes(row):
    wire = _wire(row)
    cmd = w.decode_cmd(wire)
    # the int16 fields come back as wire value / scale; everything else bit for bit
    scaled = {f"motorCmd[{k}].{name}" for k in range(20) for name, _, _ in CMD_INT16}
    assert _mismatches(cmd, row, skip={"crc"} | scaled) == []
    for name, offset, scale in CMD_INT16:
        on_wire = [struct.unpack_from("<h", wire, 10 + 27 * k + offset)[0] for k in range(20)]
        np.testing.assert_array_equal(cmd["motorCmd"][name] * scale, on_wire)
    assert int(cmd["crc"]) == struct.unpack_from("<I", wire, 606)[0] == w.crc32(wire)
    assert w.encode_cmd(cmd) == wire


@pytest.mark.parametrize("row", _vectors("lowcmd_v3.3.1.jsonl"))
def test_clamped_encoder_equals_the_sdk_for_in_range_commands(row):
    codec = w.LowCmdCodec()
    _fill(codec.record, row)
    assert codec.encode_clamped().tobytes() == _wire(row)
    assert w.encode_cmd_clamped(codec.record) == _wire(row)


@pytest.mark.parametrize("row", _vectors("lowstate_v3.3.1.jsonl", "lowstate_edge_v3.3.1.jsonl"))
def test_state_crc_is_the_library_s(row):
    wire = _wire(row)
    assert w.crc32(wire) == row["lib_crc32_of_first_191_words"]
    assert row["crc_in_packet"] == struct.unpack_from("<I", wire, 767)[0]
    accepted = row["crc_accepted"]
    assert accepted == (row["Recv_return"] == 0) == (w.crc32(wire) == row["crc_in_packet"])
    if accepted:
        w.check(wire, 771, "LowState")
    else:
        with pytest.raises(w.WireCrcError, match=f"carries 0x{row['crc_in_packet']:08x}"):
            w.decode_state(wire)


def _accepted_states():
    return [p for p in _vectors("lowstate_v3.3.1.jsonl", "lowstate_edge_v3.3.1.jsonl")
            if p.values[0] is None or p.values[0]["crc_accepted"]]


@pytest.mark.parametrize("row", _accepted_states())
def test_state_decodes_bit_for_bit(row):
    wire = _wire(row)
    state = w.decode_state(wire)
    # GetRecv never writes footForceEst or crc (the vectors show its prefill, 0): compare those
    # with the wire, everything else with what GetRecv returned
    assert row["GetRecv_prefill"].startswith("0x00") and all(row[f"footForceEst[{i}]"] == 0 for i in range(4))
    assert _mismatches(state, row, skip={"crc"} | {f"footForceEst[{i}]" for i in range(4)}) == []
    assert state["footForceEst"].tolist() == list(struct.unpack_from("<4h", wire, 711))
    assert int(state["crc"]) == row["crc_in_packet"]
    assert w.encode_state(state) == wire  # and back, byte for byte


@pytest.mark.parametrize("row", _accepted_states())
def test_state_encodes_from_the_sdk_fields(row):
    wire = _wire(row)
    codec = w.LowStateCodec()
    _fill(codec.record, row)
    codec.record["footForceEst"] = struct.unpack_from("<4h", wire, 711)  # not in the vectors (see above)
    assert codec.encode().tobytes() == wire


def test_rejected_states_leave_the_last_good_one_as_getrecv_does():
    if GOLDEN is None:
        pytest.skip(SKIP_REASON)
    rows = _rows("lowstate_edge_v3.3.1.jsonl")
    codec = w.LowStateCodec()
    cases = []
    for row in rows:
        cases.append((row["case"], row["crc_accepted"]))
        if row["crc_accepted"]:
            codec.decode(_wire(row))
        else:
            with pytest.raises(w.WireCrcError):
                codec.decode(_wire(row))
        # the SDK's vector holds what GetRecv returned: after a rejected packet, the previous one
        assert _mismatches(codec.record, row, skip={"crc"} | {f"footForceEst[{i}]" for i in range(4)}) == []
    assert [accepted for _, accepted in cases] == [True, True, False, False, True, True]
    # bytes 764–766 changed, still accepted and decoded; levelFlag 0x00 accepted too (nothing checks it)
    assert "764_766" in cases[1][0] and rows[1]["reserve"] != rows[0]["reserve"]
    assert rows[5]["levelFlag"] == 0
    # the unchecked decode shows what the rejected byte-763 packet would have said
    assert int(w.decode_state(_wire(rows[3]), check_crc=False)["reserve"]) != rows[3]["reserve"]


# --- the int16 conversion -------------------------------------------------------------------

def test_raw_conversion_wraps_and_zeroes_like_the_sdk():
    cases = {  # value: int16 on the wire, for tau (×256)
        127.99609375: 32767, 128.0: -32768, 200.0: -14336, 256.0: 0, -128.0: -32768, -128.00390625: 32767,
        1000.0: -6144,  # 256000 mod 2^16
        1e10: 0, -1e10: 0, 3.4e38: 0, math.inf: 0, -math.inf: 0, math.nan: 0,
        -0.0039: 0, 0.0074218749: 1, -0.0074218749: -1, 9.99994610111476e-41: 0,
    }
    values = np.array(list(cases), dtype=np.float32)
    out = np.zeros(len(values), np.int16)
    w.sdk_int16(values, 256.0, out)
    assert out.tolist() == list(cases.values())
    assert out.tolist() == [_sdk_int16_reference(v, 256) for v in values]
    assert w.sdk_int16(np.float32([5000.0]), 32.0, np.zeros(1, np.int16)).tolist() == [28928]  # Kp


def test_raw_encoder_reproduces_the_edge_wraps():
    if GOLDEN is None:
        pytest.skip(SKIP_REASON)
    row = next(r for r in _rows("lowcmd_edge_v3.3.1.jsonl") if r["case"].startswith("tau_Kp_Kd_boundaries"))
    codec = w.LowCmdCodec()
    _fill(codec.record, row)
    packet = codec.encode().tobytes()
    assert packet == _wire(row)
    tau_kp_kd = lambda k: struct.unpack_from("<3h", packet, 10 + 27 * k + 9)  # noqa: E731
    assert (row["motorCmd[1].tau"], tau_kp_kd(1)[0]) == (128.0, -32768)
    assert (row["motorCmd[4].tau"], tau_kp_kd(4)[0]) == (200.0, -14336)
    assert (row["motorCmd[18].tau"], tau_kp_kd(18)[0]) == (256.0, 0)
    assert (row["motorCmd[6].tau"], row["motorCmd[6].Kp"], tau_kp_kd(6)[:2]) == (1e10, 5000.0, (0, 28928))
    assert (row["motorCmd[0].tau"], tau_kp_kd(0)[0]) == (127.99609375, 32767)


# --- the clamping encoder -------------------------------------------------------------------

def _cmd(**motor0) -> w.LowCmdCodec:
    codec = w.LowCmdCodec()
    codec.record["levelFlag"] = 0xFF
    codec.record["motorCmd"]["q"] = 2.146e9
    codec.record["motorCmd"]["dq"] = 16000.0
    for name, value in motor0.items():
        codec.record["motorCmd"][name][4] = value
    return codec


def _int16s(packet, k=4):
    return struct.unpack_from("<3h", packet, 10 + 27 * k + 9)


@pytest.mark.parametrize("tau, kp, kd, clamped, raw", [
    (200.0, 0.0, 0.0, (32767, 0, 0), (-14336, 0, 0)),
    (128.0, 5000.0, 2048.0, (32767, 32767, 32767), (-32768, 28928, -32768)),
    (-128.00390625, 0.0, 0.0, (-32767, 0, 0), (32767, 0, 0)),
    (-1e10, 1e12, 1e9, (-32767, 32767, 32767), (0, 0, 0)),
    (3.4e38, 0.0, 65536.0, (32767, 0, 32767), (0, 0, 0)),
    (33.5, 20.0, 3.0, (8576, 640, 48), (8576, 640, 48)),
    (-0.0039, 0.0, -0.0, (0, 0, 0), (0, 0, 0)),
])
def test_clamping_encoder_saturates_where_the_sdk_wraps(tau, kp, kd, clamped, raw):
    codec = _cmd(tau=tau, Kp=kp, Kd=kd)
    assert _int16s(codec.encode().tobytes()) == raw
    packet = codec.encode_clamped().tobytes()
    assert _int16s(packet) == clamped
    w.check(packet, 610, "LowCmd")
    assert codec.record["motorCmd"]["tau"][4] == np.float32(tau)  # the caller's command is left as it was


@pytest.mark.parametrize("field, value, allowed", [
    ("tau", math.nan, "finite; clamped into [-127.99609375, 127.99609375]"),
    ("tau", math.inf, "finite"),
    ("q", math.nan, "any finite float32"),
    ("dq", -math.inf, "any finite float32"),
    ("Kp", -1.0, "finite and >= 0; clamped to <= 1023.96875"),
    ("Kd", -0.05, "finite and >= 0; clamped to <= 2047.9375"),
    ("Kd", math.nan, "finite and >= 0"),
])
def test_clamping_encoder_refuses_what_has_no_safe_meaning(field, value, allowed):
    codec = _cmd(tau=1.0)
    before = codec.encode_clamped().copy()
    codec.record["motorCmd"][field][4] = value
    with pytest.raises(ValueError) as error:
        codec.encode_clamped()
    message = str(error.value)
    shown = repr(float(np.float32(value)))
    assert message.startswith(f"LowCmd motorCmd[4].{field} = {shown} is refused (allowed: {allowed}")
    assert "\n" not in message
    np.testing.assert_array_equal(codec.wire, before)  # nothing new reached the packet


def test_clamping_encoder_never_wraps():
    rng = np.random.default_rng(9)
    codec = w.LowCmdCodec()
    motors = codec.record["motorCmd"]
    for _ in range(200):
        magnitude = 10.0 ** rng.uniform(-3, 12, (20, 3))
        sign = rng.choice([-1.0, 1.0], 20)
        motors["tau"], motors["Kp"], motors["Kd"] = sign * magnitude[:, 0], magnitude[:, 1], magnitude[:, 2]
        back = w.decode_cmd(codec.encode_clamped())["motorCmd"]
        for name, high in (("tau", w.TAU_MAX), ("Kp", w.KP_MAX), ("Kd", w.KD_MAX)):
            expected = np.clip(motors[name].astype(float), -high, high)
            assert np.all(np.abs(back[name] - expected) < 1 / 16 + 1e-9), name  # within one step
            assert np.all(np.sign(back[name]) * np.sign(expected) >= 0), name  # never the other sign


def test_clamping_encoder_refuses_the_golden_out_of_range_commands():
    if GOLDEN is None:
        pytest.skip(SKIP_REASON)
    for row in _rows("lowcmd_edge_v3.3.1.jsonl"):
        codec = w.LowCmdCodec()
        _fill(codec.record, row)
        gains = np.concatenate([codec.record["motorCmd"]["Kp"], codec.record["motorCmd"]["Kd"]])
        if np.all(gains >= 0):
            assert codec.encode_clamped().tobytes() == _wire(row), row["case"]  # in range: the SDK's bytes
        else:
            with pytest.raises(ValueError, match=r"motorCmd\[\d+\]\.K[pd] = -"):
                codec.encode_clamped()


# --- round trips ----------------------------------------------------------------------------

def _random_record(codec, rng, scaled: dict):
    """Every byte random (NaN payloads, denormals, any mode), then the int16 fields set to values
    the wire holds exactly."""
    codec.record[...] = rng.integers(0, 256, codec.record.dtype.itemsize, dtype=np.uint8).view(codec.record.dtype)[0]
    motors = codec.record[codec.MOTORS]
    for name, scale in scaled.items():
        motors[name] = rng.integers(-32768, 32768, 20) / scale


def test_command_round_trip():
    rng = np.random.default_rng(11)
    for _ in range(50):
        codec = w.LowCmdCodec()
        _random_record(codec, rng, {"tau": 256, "Kp": 32, "Kd": 16})
        before = codec.record.copy()
        packet = codec.encode().tobytes()
        back = w.decode_cmd(packet)
        before["crc"] = w.crc32(packet)  # the in-memory crc is not sent: the wire's is computed
        assert back.tobytes() == before.tobytes()


def test_state_round_trip():
    rng = np.random.default_rng(12)
    for _ in range(50):
        codec = w.LowStateCodec()
        _random_record(codec, rng, {"ddq": 1, "tauEst": 256, "ddq_raw": 1})
        before = codec.record.copy()
        packet = codec.encode().tobytes()
        before["crc"] = w.crc32(packet)
        assert w.decode_state(packet).tobytes() == before.tobytes()
        assert w.encode_state(w.decode_state(packet)) == packet


def test_codecs_reuse_their_buffers():
    codec = w.LowStateCodec()
    packet = w.encode_state(codec.record)
    record, wire = codec.record, codec.wire
    assert codec.decode(packet) is record and codec.encode() is wire
    assert codec.decode(bytearray(packet)) is record and codec.decode(memoryview(packet)) is record


# --- the link's fast paths (a1_udp): the same bytes and values as the codecs ----------------

def test_the_link_encodes_commands_as_the_clamped_codec():
    """Random torques (beyond the wire's range too) and damping gains: byte for byte."""
    from safecoop.runtime.backends import a1_udp as u

    rng = np.random.default_rng(5)
    fast = u._TorqueCommand()
    for k in range(300):
        tau = rng.normal(0, 40.0 if k % 3 else 200.0, 12)
        kd = None if k % 2 else np.where(rng.random(12) < 0.3, 0.0, rng.uniform(0, 3000, 12))
        codec = w.LowCmdCodec()
        motors = codec.record["motorCmd"]
        codec.record["levelFlag"] = u.LOWLEVEL
        motors["mode"][:12] = u.MOTOR_MODE_SERVO
        motors["q"], motors["dq"] = u.POS_STOP_F, u.VEL_STOP_F
        motors["tau"][:12] = tau[u.SDK_TO_MODEL]
        if kd is not None:
            motors["Kd"][:12] = kd[u.SDK_TO_MODEL]
            motors["dq"][:12] = np.where(kd[u.SDK_TO_MODEL] == 0, u.VEL_STOP_F, 0.0)
        assert fast.packet(tau, kd) == codec.encode_clamped().tobytes(), k
    for bad in (np.full(12, np.nan), np.r_[np.inf, np.zeros(11)]):
        with pytest.raises(ValueError, match="must be finite"):
            fast.packet(bad)
    with pytest.raises(ValueError, match="gains ≥ 0"):
        fast.packet(np.zeros(12), np.full(12, -1.0))


# --- the compiled link (a1_link.c): the same bytes and values again ---------------------------

def _c_link():
    import ctypes

    from safecoop.runtime.backends import a1_udp as u

    return u, u.link_library(), u._layout(), ctypes


@pytest.mark.parametrize("row", _vectors("lowstate_v3.3.1.jsonl", "lowstate_edge_v3.3.1.jsonl"))
def test_the_compiled_link_decodes_every_state_as_the_codec(row):
    u, lib, layout, ctypes = _c_link()
    wire = _wire(row)
    buffer = (ctypes.c_uint8 * len(wire)).from_buffer_copy(wire)
    state = u._State()
    code = lib.sc_decode_state(ctypes.byref(layout), buffer, len(wire), ctypes.byref(state))
    assert lib.sc_crc32(buffer, len(wire)) == w.crc32(wire)
    if not row["crc_accepted"]:
        assert code == 2  # CRC mismatch
        return
    assert code == 0
    decoded, ref = u._low_state_of(state), u.unpack_low_state(wire)
    for field in ("quaternion_wxyz", "gyroscope", "accelerometer", "q", "dq", "tau_est", "foot_force"):
        np.testing.assert_array_equal(getattr(decoded, field), getattr(ref, field), err_msg=field)
    assert (decoded.tick, decoded.level_flag) == (ref.tick, ref.level_flag)
    remote = w.LowStateCodec().decode(wire)["wirelessRemote"]
    assert decoded.remote_buttons == int(remote[2]) | int(remote[3]) << 8  # xKeySwitchUnion
    assert lib.sc_decode_state(ctypes.byref(layout), buffer, len(wire) - 1, ctypes.byref(state)) == 1  # length


def test_the_compiled_link_encodes_commands_as_the_python_link():
    """Random torques (beyond the wire's range too) and damping gains: byte for byte."""
    u, lib, layout, ctypes = _c_link()
    rng = np.random.default_rng(6)
    reference = u._TorqueCommand()
    template = (ctypes.c_uint8 * w.CMD_SIZE).from_buffer_copy(reference.packet(np.zeros(12), np.full(12, 3.0)))
    out = (ctypes.c_uint8 * w.CMD_SIZE)()
    doubles = ctypes.POINTER(ctypes.c_double)
    for k in range(300):
        tau = rng.normal(0, 40.0 if k % 3 else 200.0, 12)
        kd = None if k % 2 else np.where(rng.random(12) < 0.3, 0.0, rng.uniform(0, 3000, 12))
        lib.sc_encode_command(ctypes.byref(layout), template, tau.ctypes.data_as(doubles),
                              None if kd is None else kd.ctypes.data_as(doubles), out)
        assert bytes(out) == reference.packet(tau, kd), k


def test_the_compiled_link_encodes_joint_targets_as_the_codec():
    """Joint-target commands (stand-up, sit-down): random q, dq, τ, K_p, K_d (zero gains and
    values beyond the wire's range included) against LowCmdCodec's clamped encoder, which the
    golden vectors check: byte for byte. A zero gain sends the SDK's stop value as its target."""
    u, lib, layout, ctypes = _c_link()
    rng = np.random.default_rng(8)
    template = (ctypes.c_uint8 * w.CMD_SIZE).from_buffer_copy(u._TorqueCommand().packet(np.zeros(12), np.full(12, 3.0)))
    out = (ctypes.c_uint8 * w.CMD_SIZE)()
    doubles = ctypes.POINTER(ctypes.c_double)
    for k in range(300):
        q, dq, tau = rng.normal(0, 2, 12), rng.normal(0, 10, 12), rng.normal(0, 40 if k % 3 else 200, 12)
        kp = np.where(rng.random(12) < 0.3, 0.0, rng.uniform(0, 100 if k % 2 else 3000, 12))
        kd = np.where(rng.random(12) < 0.3, 0.0, rng.uniform(0, 10 if k % 2 else 5000, 12))
        lib.sc_encode_joint_command(ctypes.byref(layout), template,
                                    *(x.ctypes.data_as(doubles) for x in (tau, q, dq, kp, kd)), out)
        codec = w.LowCmdCodec()
        codec.record["levelFlag"] = u.LOWLEVEL
        motors = codec.record["motorCmd"]
        motors["mode"][:12] = u.MOTOR_MODE_SERVO
        motors["q"], motors["dq"] = u.POS_STOP_F, u.VEL_STOP_F
        slots = u.SDK_TO_MODEL
        motors["tau"][:12], motors["Kp"][:12], motors["Kd"][:12] = tau[slots], kp[slots], kd[slots]
        motors["q"][:12] = np.where(kp[slots] == 0, u.POS_STOP_F, q[slots])
        motors["dq"][:12] = np.where(kd[slots] == 0, u.VEL_STOP_F, dq[slots])
        assert bytes(out) == codec.encode_clamped().tobytes(), k


def test_the_robot_side_packs_states_as_the_codec_encodes_them():
    """StatePacker (C) against LowStateCodec on random states, wrapping torques and foot counts
    beyond int16 included: byte for byte."""
    from safecoop.runtime.backends import a1_udp as u

    rng = np.random.default_rng(7)
    packer = u.StatePacker()
    for k in range(200):
        state = u.LowState(rng.normal(size=4), rng.normal(size=3), rng.normal(0, 9, 3), rng.normal(0, 2, 12),
                           rng.normal(0, 10, 12), rng.normal(0, 30 if k % 2 else 300, 12),
                           rng.normal(0, 200 if k % 3 else 50000, 4), int(rng.integers(0, 2**32)),
                           int(rng.integers(0, 256)), int(rng.integers(0, 2**16)))
        codec = w.LowStateCodec()
        record, motors = codec.record, codec.record["motorState"]
        motors["mode"][:12], motors["temperature"][:12] = u.MOTOR_MODE_SERVO, 30
        record["levelFlag"] = state.level_flag
        record["imu"]["quaternion"], record["imu"]["gyroscope"] = state.quaternion_wxyz, state.gyroscope
        record["imu"]["accelerometer"] = state.accelerometer
        for name, values in (("q", state.q), ("dq", state.dq), ("q_raw", state.q), ("dq_raw", state.dq),
                             ("tauEst", state.tau_est)):
            motors[name][:12] = values[u.SDK_TO_MODEL]
        foot = np.empty(4)
        foot[u._SDK_FOOT_TO_MODEL] = state.foot_force
        record["footForce"] = np.clip(np.rint(foot), -32768, 32767)
        record["tick"] = state.tick
        record["wirelessRemote"][2:4] = state.remote_buttons & 0xFF, state.remote_buttons >> 8
        assert packer.pack(state) == codec.encode().tobytes(), k


@pytest.mark.parametrize("row", _vectors("lowcmd_v3.3.1.jsonl", "lowcmd_edge_v3.3.1.jsonl"))
def test_the_robot_side_reads_every_command_as_the_codec_decodes_it(row):
    from safecoop.runtime.backends import a1_udp as u

    wire, reader = _wire(row), u.CommandReader()
    motors = w.LowCmdCodec().decode(wire)["motorCmd"]
    expected = np.empty((5, 12))
    for i, name in enumerate(("tau", "Kp", "q", "Kd", "dq")):
        expected[i, u.SDK_TO_MODEL] = motors[name][:12]
    np.testing.assert_array_equal(reader.read(wire), expected)
    with pytest.raises(w.WireLengthError):
        reader.read(wire[:-1])
    corrupted = bytearray(wire)
    corrupted[20] ^= 0x01  # inside the CRC's words
    with pytest.raises(w.WireCrcError):
        reader.read(bytes(corrupted))
