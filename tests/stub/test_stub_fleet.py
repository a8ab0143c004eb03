"""A fleet's array rows against the vehicles themselves (sim_stub.fleet).

The same flight is flown twice over real UDP, once with one Python step per vehicle
(``StubServer(fleet=False)``) and once with the vehicles of one profile stepped as array rows
(``fleet=True``); a pymavlink-free decoder (the project's codec) reads every frame each
vehicle sent. The flight covers what makes a row hand its vehicle back: a setpoint beyond
the limits (clamped, STATUSTEXT), a stream that stops (PX4's offboard-loss failsafe), two
setpoints within one physics step, a disarmed vehicle on the ground (an idle row), setpoints
arriving between physics steps (a split zero-order hold).
"""

from __future__ import annotations

import math
import socket
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gfmav.mavlink.codec import Codec, position_target_type_mask
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.vehicle import load_vehicle
from sim_stub.clock import ManualClock
from sim_stub.fleet import FrameEncoder, x25_crc
from sim_stub.server import StubServer, StubThread
from sim_stub.vehicle import StubVehicle

HERE = Path(__file__).resolve().parents[2]
MASK = position_target_type_mask(vel_ne=True, vel_d=True)
N_FLYING = 4


def _fly(fleet: bool, steps: int = 500, hold_s: float | None = None):
    prof = load_vehicle(HERE / "vehicles" / "multirotor_velocity.toml")
    server = StubServer(clock=ManualClock(), fleet=fleet, lockstep=hold_s is not None,
                        hold_s=hold_s)
    socks, eps = [], []
    for i in range(N_FLYING + 1):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        v = StubVehicle(prof, system_id=i + 1, telemetry_rate_hz=50.0, x0=[0, 0, 3.0 * i, 0],
                        boot_delay_s=0)
        if i < N_FLYING:          # the last one stays disarmed on the ground
            v.arm()
            v.alt_m = v.alt_target_m = 10.0
            v.set_mode("OFFBOARD")
            v.last_setpoint_t = 0.0
        link = None
        if i == 0:                # PX4's GCS link, streaming to its own port
            g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            g.bind(("127.0.0.1", 0))
            g.setblocking(False)
            g.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            link = (("127.0.0.1", 0), g.getsockname())
        eps.append(server.add(v, remote=s.getsockname(), gcs=link))
        socks.append(s)
    socks.append(g)
    gcs = [Codec(255, 190) for _ in socks]
    received = [[] for _ in socks]
    gates = []

    def setpoint(i, vn, ve, vd, late=0):
        # vehicle 3's controller stamps its setpoints (``late``: one reordered on the way)
        stamp = int((k - late) * 10) if i == 3 else 0
        return gcs[i].encode(ml.MAVLink_set_position_target_local_ned_message(
            stamp, i + 1, 1, ml.MAV_FRAME_LOCAL_NED, MASK, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))

    with StubThread(server, run=False) as stub:
        local = [ep.local_address for ep in eps]

        def taken():
            return sum(v.counters.rx_messages for v in server.vehicles)

        dt = 0.01
        for k in range(steps):
            t = k * dt
            if k % 5 == 0:     # 20 Hz, 3.7 ms into the step
                stub.call(server.clock.advance_to, t + 0.0037)
                before, sent = stub.call(taken), 0
                for i in range(N_FLYING):
                    if i == 2 and t > 2.5:
                        continue                  # its stream stops: failsafe 1 s later
                    speed = 20.0 if (i == 1 and 2.0 < t < 2.2) else 2.0   # beyond 12 m/s
                    socks[i].sendto(setpoint(i, speed * math.cos(t + i), speed * math.sin(t),
                                             -0.5 if t < 1 else 0.0), local[i])
                    sent += 1
                    if i == 3 and k % 50 == 0:    # a second one within the same step
                        socks[i].sendto(setpoint(i, -1.0, 0.5, 0.0), local[i])
                        sent += 1
                    if i == 3 and k % 100 == 55:  # and one stamped 0.2 s earlier
                        socks[i].sendto(setpoint(i, 1.0, 0.5, 0.0, late=20), local[i])
                        sent += 1
                deadline = time.monotonic() + 10
                while stub.call(taken) < before + sent:
                    assert time.monotonic() < deadline, "setpoints not taken"
                    time.sleep(0.0005)
            stub.call(server.clock.advance_to, t + dt)
            stub.call(server.advance_to, t + dt)
            gates.append(stub.call(lambda: [ep.gate_t() for ep in eps]))
            if hold_s is not None and k % 40 == 0:   # a lockstep wait's repeats
                stub.call(lambda: [ep.repeat_position() for ep in eps])
        time.sleep(0.2)
        for i, s in enumerate(socks):
            codec = Codec(200, 1)
            while True:
                try:
                    data = s.recv(4096)
                except BlockingIOError:
                    break
                received[i].extend(codec.decode(data).messages)
            s.close()
        vehicles = server.vehicles
        counters = [v.counters.as_dict() for v in vehicles]
        modes = [(v.mode, v.stamp_t, v._t_clock) for v in vehicles]
        rows = [(f.fast_steps, f.slow_steps, f.handovers, f.batched_setpoints)
                for f in server.fleets]
    return received, counters, modes, rows, gates


@pytest.fixture(scope="module", params=[None, 0.05], ids=["free", "lockstep"])
def flights(request):
    """Without and with a lockstep hold of 50 ms (the clock is driven here, so the gates
    hold nothing, but the stamps, the stale one and the repeats are the vehicles' rules)."""
    return _fly(False, hold_s=request.param), _fly(True, hold_s=request.param)


def _fields(m) -> dict:
    return {k: v for k, v in m.to_dict().items() if k != "mavpackettype"}


def test_rows_send_every_message_the_vehicles_themselves_send(flights):
    (alone, c_alone, m_alone, _, g_alone), (rows, c_rows, m_rows, stats, g_rows) = flights
    fast, slow, handovers, batched = stats[0]
    assert fast > 5 * slow and batched > 300 and handovers >= 3   # the rows did the flying
    assert m_alone == m_rows and m_rows[2][0] == "AUTO.LOITER"   # the failsafe, both ways
    assert m_rows[3][1] == pytest.approx(4.95)                   # the latest stamp taken
    assert c_alone == c_rows
    assert g_alone == g_rows                                     # the lockstep gates, each step
    if c_rows[3]["lockstep_repeats"]:
        assert c_rows[3]["setpoints_stale"] == 5 and np.isfinite(g_rows[-1][3])
        assert g_rows[-1][3] == pytest.approx(4.95 + 0.05)
    assert c_rows[1]["setpoints_clamped"] > 0 and c_rows[2]["failsafes"] == 1
    for i, (a, b) in enumerate(zip(alone, rows, strict=True)):
        # one sequence per link, no number skipped or repeated (rows hand theirs back)
        for stream in (a, b):
            # a lockstep repeat sends the latest LOCAL_POSITION_NED again, number and all
            seen, kept = set(), []
            for m in stream:
                key = (m.get_seq(), getattr(m, "time_boot_ms", None), m.get_type())
                if m.get_type() == "LOCAL_POSITION_NED" and key in seen:
                    continue
                seen.add(key)
                kept.append(m.get_seq())
            seq = np.array(kept)
            assert len(seq) > 1000 and np.all((np.diff(seq) % 256) == 1), i
        assert Counter(m.get_type() for m in a) == Counter(m.get_type() for m in b), i
        for kind in {m.get_type() for m in a} - {"SYSTEM_TIME"}:   # SYSTEM_TIME: wall clock
            xa = [_fields(m) for m in a if m.get_type() == kind]
            xb = [_fields(m) for m in b if m.get_type() == kind]
            for fa, fb in zip(xa, xb, strict=True):
                # NaN fields (ODOMETRY's unknown covariances) compare as text
                assert str(fa) == str(fb), (i, kind, fa, fb)


def test_rows_flew_the_setpoints_as_the_model_says(flights):
    """Independent of either engine: vehicle 0 is sent v_sp = 2 (cos t, sin t); through the
    profile's lag v' = (v_sp - v) / tau, tau = 0.5 s, its steady velocity is v_sp turned back
    by atan(tau) and shrunk by 1 / sqrt(1 + tau^2) (setpoints held for 50 ms: within 0.1 m/s)."""
    _, (rows, *_rest) = flights
    last = [m for m in rows[0] if m.get_type() == "LOCAL_POSITION_NED"][-1]
    t, tau = last.time_boot_ms * 1e-3, 0.5
    lag = math.atan(tau)
    v = 2.0 / math.hypot(1.0, tau) * np.array([math.cos(t - lag), math.sin(t - lag)])
    assert np.hypot(last.vx - v[0], last.vy - v[1]) < 0.1, (last.vx, last.vy, v)
    assert last.z == pytest.approx(-(10.0 + 0.5), abs=0.05)   # climbed 0.5 m/s for 1 s


def test_the_vectorised_checksum_is_mavlinks():
    """Frames of every length, checked by pymavlink's own X.25 implementation."""
    from pymavlink.mavutil import x25crc
    rng = np.random.default_rng(7)
    rows = rng.integers(0, 256, size=(300, 40), dtype=np.uint8)
    lengths = rng.integers(1, 41, size=300)
    crc = x25_crc(rows, lengths, 185)
    for r in range(300):
        ref = x25crc(bytes(rows[r, :lengths[r]]))
        ref.accumulate(bytes([185]))
        assert int(crc[r]) == ref.crc, r


def test_frame_encoder_matches_the_codec_byte_for_byte():
    codec = Codec(7, 1)
    enc = FrameEncoder(ml.MAVLink_local_position_ned_message)
    values = [(1234, 1.5, -2.25, -10.0, 0.5, 0.0, 0.0), (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
              (4294967295, 1e3, -1e3, 3.0, -0.0, 2.0, 1.0)]
    names = ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"]
    fields = {k: np.array([v[j] for v in values]) for j, k in enumerate(names)}
    seq = np.array([5, 6, 255], dtype=np.uint8)
    frames, lengths = enc.encode(fields, seq, np.full(3, 7, dtype=np.uint8))
    for r, v in enumerate(values):
        codec.mav.seq = int(seq[r])
        ref = codec.encode(ml.MAVLink_local_position_ned_message(*v))
        assert frames[r, :lengths[r]].tobytes() == ref, r
