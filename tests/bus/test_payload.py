import math
import random
import struct

import numpy as np
import pytest

from gfmav.bus.payload import (
    MAGIC,
    MAX_DIM,
    VERSION,
    PayloadError,
    ReadyMsg,
    StateMsg,
    TelemetryMsg,
    decode,
    encode,
)


def _state(**kw):
    base = dict(
        agent="f1",
        seq=7,
        stamp_s=12.5,
        wall_s=1.7e9,
        y=(1.0, -2.0),
        yhat=(0.5, 0.25),
        degraded=False,
        leader=False,
    )
    base.update(kw)
    return StateMsg(**base)


def _telemetry(**kw):
    base = dict(
        agent="f1",
        seq=3,
        stamp_s=4.0,
        wall_s=1.7e9,
        role="follower",
        group="g1",
        mode="OFFBOARD",
        armed=True,
        degraded=False,
        heartbeat_age_s=0.1,
        neighbour_ages_s={"l0": 0.02, "f2": 0.04},
        loop_rate_hz=49.8,
        tracking_error_m=0.3,
        leader_observer_error=0.01,
        state_observer_error=None,
        nearest_distance_m=3.2,
        safety_events=2,
        alt_m=10.0,
        y=(5.0, 6.0),
    )
    base.update(kw)
    return TelemetryMsg(**base)


def _samples():
    return [
        _state(),
        _state(
            agent="l0",
            seq=2**32 - 1,
            y=np.array([3.0, 4.0, 5.0]),
            yhat=[3.0, 4.0, 5.0],
            leader=True,
            degraded=True,
        ),
        _state(y=(1e-310,), yhat=(-0.0,)),
        _telemetry(),
        _telemetry(heartbeat_age_s=None, neighbour_ages_s={}, nearest_distance_m=None),
        ReadyMsg(agent="f1", ready=True, start_epoch_s=1.7e9 + 2.0),
        ReadyMsg(agent="x" * 64, ready=False, start_epoch_s=0.0),
    ]


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_every_kind_round_trips_exactly(msg):
    data = encode(msg)
    assert data[:2] == MAGIC and data[2] == VERSION
    assert decode(data) == msg
    assert decode(bytearray(data)) == msg


def test_state_layout_matches_documented_table():
    msg = _state(agent="ab", y=(1.0, 2.0), yhat=(3.0, 4.0), degraded=True, leader=True)
    data = encode(msg)
    assert len(data) == 27 + 2 + 16 * 2
    assert data[:4] == b"GF\x01\x01"
    seq, stamp, wall, flags, p, n = struct.unpack_from("<IddBBB", data, 4)
    assert (seq, stamp, wall, flags, p, n) == (7, 12.5, 1.7e9, 0b11, 2, 2)
    assert data[27:29] == b"ab"
    assert struct.unpack_from("<4d", data, 29) == (1.0, 2.0, 3.0, 4.0)


def test_ready_layout_matches_documented_table():
    data = encode(ReadyMsg(agent="f1", ready=True, start_epoch_s=100.5, own_s=99.0))
    assert data == b"GF\x01\x03" + struct.pack("<ddBB", 100.5, 99.0, 1, 2) + b"f1"
    assert encode(ReadyMsg(agent="f1", ready=True, start_epoch_s=100.5))[12:20] == \
        struct.pack("<d", 100.5)  # own_s defaults to the proposal


def test_state_arrays_become_float_tuples():
    msg = _state(y=np.array([1, 2]), yhat=np.array([3.0, 4.0]))
    assert msg.y == (1.0, 2.0) and all(type(v) is float for v in msg.y)
    assert msg.yhat == (3.0, 4.0)


@pytest.mark.parametrize(
    "kw, reason",
    [
        (dict(y=(math.nan, 1.0)), "not finite"),
        (dict(stamp_s=math.inf), "not finite"),
        (dict(y=(1.0,), yhat=(1.0, 2.0)), "yhat"),
        (dict(y=(), yhat=()), "expected 1 to"),
        (dict(y=(0.0,) * (MAX_DIM + 1), yhat=(0.0,) * (MAX_DIM + 1)), "expected 1 to"),
        (dict(seq=-1), "outside"),
        (dict(seq=2**32), "outside"),
        (dict(seq=1.0), "integer"),
        (dict(agent="a/b"), "key chunk"),
        (dict(degraded=1), "bool"),
        (dict(y=np.zeros((2, 1)), yhat=(0.0, 0.0)), "1-D"),
        (dict(y="12", yhat=(0.0, 0.0)), "sequence"),
    ],
)
def test_invalid_state_fields_are_refused_when_built(kw, reason):
    with pytest.raises(PayloadError, match=reason):
        _state(**kw)


@pytest.mark.parametrize(
    "kw, reason",
    [
        (dict(tracking_error_m=math.nan), "not finite"),
        (dict(neighbour_ages_s={"a": math.inf}), "not finite"),
        (dict(neighbour_ages_s={"a*": 0.1}), "key chunk"),
        (dict(neighbour_ages_s=[("a", 0.1)]), "mapping"),
        (dict(neighbour_ages_s={f"a{k}": 0.1 for k in range(65)}), "entries"),
        (dict(role="x" * 65), "printable"),
        (dict(mode="a\nb"), "printable"),
        (dict(safety_events=-1), "outside"),
        (dict(armed="yes"), "bool"),
    ],
)
def test_invalid_telemetry_fields_are_refused_when_built(kw, reason):
    with pytest.raises(PayloadError, match=reason):
        _telemetry(**kw)


def test_telemetry_neighbour_ages_are_read_only():
    msg = _telemetry()
    with pytest.raises(TypeError):
        msg.neighbour_ages_s["x"] = 1.0


def test_wrong_magic_version_and_kind_are_named():
    data = encode(_state())
    with pytest.raises(PayloadError, match="magic"):
        decode(b"XY" + data[2:])
    with pytest.raises(PayloadError, match="version 2"):
        decode(data[:2] + b"\x02" + data[3:])
    with pytest.raises(PayloadError, match="kind 9"):
        decode(data[:3] + b"\x09" + data[4:])
    with pytest.raises(PayloadError, match="bytes"):
        decode("text")


def test_non_finite_values_on_the_wire_are_refused():
    data = bytearray(encode(_state()))
    struct.pack_into("<d", data, 8, math.nan)
    with pytest.raises(PayloadError, match="stamp_s is not finite"):
        decode(bytes(data))
    telemetry = encode(_telemetry())
    body = telemetry[6:].replace(b'"alt_m":10.0', b'"alt_m":1e999')
    with pytest.raises(PayloadError, match="not finite"):
        decode(telemetry[:4] + struct.pack("<H", len(body)) + body)
    body = telemetry[6:].replace(b'"alt_m":10.0', b'"alt_m":NaN ')
    with pytest.raises(PayloadError, match="NaN"):
        decode(telemetry[:4] + struct.pack("<H", len(body)) + body)


def test_telemetry_body_with_other_fields_is_refused():
    telemetry = encode(_telemetry())
    body = telemetry[6:].replace(b'"alt_m"', b'"alt_ft"')
    with pytest.raises(PayloadError, match=r"missing \['alt_m'\], unknown \['alt_ft'\]"):
        decode(telemetry[:4] + struct.pack("<H", len(body)) + body)


def test_oversized_telemetry_is_refused_both_ways():
    header = b"GF\x01\x02" + struct.pack("<H", 9000)
    with pytest.raises(PayloadError, match="exceeds"):
        decode(header + b" " * 9000)
    deep = b"[" * 5000 + b"]" * 2000
    with pytest.raises(PayloadError):
        decode(b"GF\x01\x02" + struct.pack("<H", len(deep)) + deep)


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_every_truncation_and_any_trailing_byte_is_refused(msg):
    data = encode(msg)
    for size in range(len(data)):
        with pytest.raises(PayloadError):
            decode(data[:size])
    with pytest.raises(PayloadError, match="trailing"):
        decode(data + b"\x00")


def test_random_bytes_only_ever_raise_payload_error():
    rng = random.Random(20240601)
    for _ in range(3000):
        size = rng.randrange(0, 80)
        data = bytes(rng.randrange(256) for _ in range(size))
        if rng.random() < 0.7:
            data = b"GF\x01" + bytes([rng.randrange(1, 4)]) + data
        with pytest.raises(PayloadError):
            decode(data)


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_mutated_payloads_decode_to_a_valid_message_or_raise_payload_error(msg):
    rng = random.Random(7)
    data = encode(msg)
    kinds = (StateMsg, TelemetryMsg, ReadyMsg)
    for _ in range(1500):
        mutated = bytearray(data)
        for _ in range(rng.randrange(1, 4)):
            mutated[rng.randrange(len(mutated))] = rng.randrange(256)
        try:
            out = decode(bytes(mutated))
        except PayloadError:
            continue
        assert isinstance(out, kinds)
        assert encode(out) is not None


def test_encode_refuses_other_objects():
    with pytest.raises(PayloadError, match="not a bus message"):
        encode(object())
