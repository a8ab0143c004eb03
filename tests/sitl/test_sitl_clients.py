"""Client flows of a real ArduCopter, each written once and run against the stub's ArduPilot
flavour and against ArduCopter SITL. The expectations are what ArduCopter does; windows are
measured on the vehicle's clock (``time_boot_ms``), which runs at the speedup."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import time

import numpy as np
import pytest

from gfmav.mavlink.codec import mavlink2 as ml
from tests.stub.conftest import until

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]

MASK_VEL_YAW_RATE = 2503
"""vx, vy, vz and yaw rate used: a velocity setpoint ArduCopter flies."""
MASK_VEL_YAW = 3527
"""vx, vy, vz and yaw used: also flown."""
MASK_VEL_NE_POS_D = 2531
"""vx, vy with position z: neither a whole velocity nor a whole position group, so ArduCopter
drops to its "stop and hold" target."""
UNSOLICITED = {"HEARTBEAT", "TIMESYNC", "STATUSTEXT"}
"""What ArduCopter sends on SERIAL0 before any stream is asked for."""


def north_east(m) -> np.ndarray:
    return np.array([m.x, m.y])


def test_heartbeat_is_an_ardupilot_quadrotor(vehicle):
    hb = vehicle.recv("HEARTBEAT")
    assert hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.type == ml.MAV_TYPE_QUADROTOR
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (vehicle.sysid, 1)


def test_only_heartbeats_until_streams_are_requested_then_local_position_at_the_rate(vehicle, observe):
    for _ in range(3):
        vehicle.recv("HEARTBEAT")
    kinds = {m.get_type() for m in vehicle.seen}
    observe(before_request=sorted(kinds))
    assert kinds <= UNSOLICITED, kinds - UNSOLICITED
    ack = vehicle.set_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    samples = [vehicle.recv("LOCAL_POSITION_NED") for _ in range(31)]
    stamps = np.array([m.time_boot_ms for m in samples]) / 1000.0
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    observe(requested_hz=10.0, vehicle_clock_hz=rate)
    assert 8.5 < rate < 11.5, rate


def test_velocity_setpoint_with_all_three_components_moves_north_then_land_disarms(vehicle, observe):
    top = vehicle.take_off(10.0)
    observe(takeoff_z_m=top.z)
    for mask in (MASK_VEL_YAW_RATE, MASK_VEL_YAW):
        samples = vehicle.stream_for(6.0, lambda mask=mask: vehicle.velocity(mask, 1.0, 0.0))
        moved = north_east(samples[-1]) - north_east(samples[0])
        observe(mask=mask, d_north_m=moved[0], d_east_m=moved[1], vx_end=samples[-1].vx)
        assert 4.0 < moved[0] < 6.5 and abs(moved[1]) < 0.5, (mask, moved)
        assert 0.8 < samples[-1].vx < 1.2, (mask, samples[-1].vx)
        vehicle.stream_for(5.0)                               # GUID_TIMEOUT: stops
    last = vehicle.land()
    observe(landed_z_m=last.z, armed=vehicle.armed)
    assert abs(last.z) < 0.5, last.z
    assert not vehicle.armed


def test_unsupported_mask_velocity_ne_with_position_d_leaves_the_vehicle_holding(vehicle, observe):
    vehicle.take_off(10.0)
    vehicle.stream_for(2.0)
    samples = vehicle.stream_for(6.0, lambda: vehicle.velocity(MASK_VEL_NE_POS_D, 1.0, 0.0))
    moved = north_east(samples[-1]) - north_east(samples[0])
    observe(mask=MASK_VEL_NE_POS_D, d_north_m=moved[0], d_east_m=moved[1],
            vx_max=max(abs(m.vx) for m in samples))
    assert abs(moved[0]) < 0.5 and abs(moved[1]) < 0.5, moved
    assert max(abs(m.vx) for m in samples) < 0.3
    vehicle.land()


def test_guided_velocity_decays_to_zero_after_3_s_of_setpoint_silence(vehicle, observe):
    vehicle.take_off(10.0)
    vehicle.stream_for(4.0, lambda: vehicle.velocity(MASK_VEL_YAW_RATE, 1.0, 0.0))
    silent = vehicle.stream_for(7.0)
    t0 = silent[0].time_boot_ms

    def window(a_s, b_s):
        return [m for m in silent if a_s * 1000 <= m.time_boot_ms - t0 <= b_s * 1000]

    before, stopped = window(0.0, 2.5), window(6.0, 7.0)
    observe(vx_min_0_2_5_s=min(m.vx for m in before), vx_min_3_7_s=min(m.vx for m in window(3.0, 7.0)),
            speed_max_6_7_s=max(np.hypot(m.vx, m.vy) for m in stopped))
    assert min(m.vx for m in before) > 0.7, [round(m.vx, 2) for m in before]    # no early stop
    assert max(np.hypot(m.vx, m.vy) for m in stopped) < 0.1, [round(m.vx, 2) for m in stopped]
    vehicle.land()


def test_mavsdk_connects_reads_position_and_health_arms_takes_off_and_lands(backend, reset_after, observe):
    pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.mavlink_direct import MavlinkMessage

    wall = 30.0

    async def fly():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(backend.mavsdk_url)
            system = await m.first_autopilot(timeout_s=10.0)
            assert system is not None and await system.get_system_id() == backend.system_id
            tel, action = TelemetryAsync(system), ActionAsync(system)
            # ArduPilot streams only what is asked for, and MAVSDK asks for no SYS_STATUS,
            # which carries the health (sensor and pre-arm bits)
            ack = await MavlinkDirectAsync(system).send_command(MavlinkMessage(
                message_name="COMMAND_LONG", system_id=245, component_id=190,
                target_system_id=backend.system_id, target_component_id=1, fields_json=json.dumps({
                    "target_system": backend.system_id, "target_component": 1, "confirmation": 0,
                    "command": ml.MAV_CMD_SET_MESSAGE_INTERVAL, "param1": ml.MAVLINK_MSG_ID_SYS_STATUS,
                    "param2": 500000, **{f"param{k}": 0 for k in range(3, 8)}})))
            assert json.loads(ack.fields_json)["result"] == ml.MAV_RESULT_ACCEPTED
            await tel.set_rate_position(10.0)
            await tel.set_rate_position_velocity_ned(10.0)
            pos = await until(tel.position, lambda p: abs(p.latitude_deg) > 1, wall, "position")
            assert abs(pos.latitude_deg - (-35.363262)) < 1e-3 and abs(pos.longitude_deg - 149.165237) < 1e-3
            await until(tel.health_all_ok, bool, wall, "health all ok")
            ground = (await tel.position_velocity_ned()).position
            await action.set_takeoff_altitude(5.0)
            await action.arm()
            await until(tel.armed, bool, wall, "armed")
            await action.takeoff()
            await until(tel.in_air, bool, wall, "in air")
            pv = await until(tel.position_velocity_ned, lambda p: p.position.down_m < -4.0, wall, "5 m up")
            observe(lat_deg=pos.latitude_deg, lon_deg=pos.longitude_deg, up_m=-pv.position.down_m,
                    drift_m=float(np.hypot(pv.position.north_m - ground.north_m, pv.position.east_m - ground.east_m)))
            drift = np.hypot(pv.position.north_m - ground.north_m, pv.position.east_m - ground.east_m)
            assert drift < 1.0, drift
            await action.land()
            await until(tel.in_air, lambda a: not a, wall * 2, "landed")
            await until(tel.armed, lambda a: not a, wall, "disarmed after landing")

    asyncio.run(fly())


def test_qgroundcontrol_handshake_capabilities_parameters_plans_and_home(vehicle, observe):
    """What QGroundControl asks of a vehicle it has just heard: AUTOPILOT_VERSION (it needs
    MAVLink 2, MISSION_INT, COMMAND_INT and the fence and rally plan types), the protocol
    version, every parameter (all indices of PARAM_VALUE.param_count), the plan of each type
    (MISSION_REQUEST_LIST for missions 0, fences 1 and rally points 2, each item read; the
    ArduPilot mission holds home as item 0) and HOME_POSITION."""
    mav = vehicle.mav
    ack = vehicle.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    ver = vehicle.recv("AUTOPILOT_VERSION")
    need = (ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | ml.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | ml.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | ml.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
    assert ver.capabilities & need == need, hex(ver.capabilities)
    # ArduPilot answers no PROTOCOL_VERSION request (QGroundControl then stays on MAVLink 2,
    # which the capabilities announce)
    assert vehicle.command(ml.MAV_CMD_REQUEST_PROTOCOL_VERSION).result != ml.MAV_RESULT_ACCEPTED

    got = download_parameters(vehicle)
    count, rereads = got.count, got.requests
    assert count >= 10

    counts = {}
    for kind in (ml.MAV_MISSION_TYPE_MISSION, ml.MAV_MISSION_TYPE_FENCE, ml.MAV_MISSION_TYPE_RALLY):
        mav.mission_request_list_send(vehicle.sysid, 1, kind)
        c = vehicle.recv("MISSION_COUNT", cond=lambda m, kind=kind: m.mission_type == kind)
        counts[kind] = c.count
        for seq in range(c.count):
            mav.mission_request_int_send(vehicle.sysid, 1, seq, kind)
            item = vehicle.recv("MISSION_ITEM_INT",
                                cond=lambda m, kind=kind: m.mission_type == kind)
            assert item.seq == seq
        mav.mission_ack_send(vehicle.sysid, 1, ml.MAV_MISSION_ACCEPTED, kind)
    assert counts[ml.MAV_MISSION_TYPE_MISSION] >= 1   # home
    assert counts[ml.MAV_MISSION_TYPE_FENCE] == 0 and counts[ml.MAV_MISSION_TYPE_RALLY] == 0

    ack = vehicle.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    home = vehicle.recv("HOME_POSITION")
    assert abs(home.latitude * 1e-7 - (-35.363262)) < 1e-3
    observe(params=count, rereads=rereads, capabilities=hex(ver.capabilities),
            mission_items=counts[0])


class _NotingReads:
    """A MAVLink sender that notes the indices read again by PARAM_REQUEST_READ."""

    def __init__(self, mav, requested: set[int]):
        self._mav, self._requested = mav, requested

    def __getattr__(self, name):
        return getattr(self._mav, name)

    def param_request_read_send(self, system, component, name, index, *args, **kwargs):
        self._requested.add(index)
        return self._mav.param_request_read_send(system, component, name, index, *args, **kwargs)


class _DroppingParams:
    """The client's view of ``vehicle`` with a share of the PARAM_VALUE list lost before it
    reads it: a full UDP receive buffer on a loaded machine did this to 946 of 1,363 while
    the whole list came at once; what is read again by index, ten at a time, arrives."""

    def __init__(self, vehicle, share: float, seed: int = 5):
        import random

        self.vehicle, self.share, self.rng = vehicle, share, random.Random(seed)
        self.dropped: set[int] = set()
        self.requested: set[int] = set()

    def __getattr__(self, name):
        return getattr(self.vehicle, name)

    @property
    def mav(self):
        return _NotingReads(self.vehicle.mav, self.requested)

    def recv(self, types, timeout_s: float = 10.0, cond=None):
        def keep(m):
            if m.get_type() == "PARAM_VALUE" and m.param_index not in self.dropped \
                    and m.param_index not in self.requested \
                    and m.param_index != 0xFFFF and self.rng.random() < self.share:
                self.dropped.add(m.param_index)
                return False
            return cond is None or cond(m)
        return self.vehicle.recv(types, timeout_s, cond=keep)


def test_parameters_lost_on_the_way_are_read_again_by_index(vehicle, observe):
    """30 % of the PARAM_VALUE list lost: every parameter still arrives, each lost one read
    again by index once, and the re-reads go batch after batch (one quiet gap at the end of
    the list, not one per batch: with a gap per batch 946 lost parameters took over 120 s)."""
    lossy = _DroppingParams(vehicle, 0.3)
    t0 = time.monotonic()
    got = download_parameters(lossy)
    took = time.monotonic() - t0
    assert got.count >= 10 and lossy.dropped
    # every parameter lost here was missing when the list ended (ArduPilot sends a parameter
    # again when it changes, so now and then a lost one comes anyway); more can be missing:
    # on a busy machine the kernel drops datagrams of the list too (a run that counted
    # against the losses made here alone: 480 read again for 430 lost)
    assert len(lossy.dropped - got.listed) >= len(lossy.dropped) - 5, (got, len(lossy.dropped))
    # each missing one read again once (an answer the kernel drops is asked for again)
    assert got.missing - 5 <= got.reread <= got.missing and got.asked_again <= 10, \
        (got.missing, got.reread, got.asked_again)
    batches = math.ceil(got.requests / 10)
    assert took < vehicle.wall(2.0) * 2 + batches * 1.0, (took, batches)
    observe(params=got.count, dropped=len(lossy.dropped), missing=got.missing,
            rereads=got.requests, download_wall_s=round(took, 2))


@dataclasses.dataclass
class Download:
    """What :func:`download_parameters` did."""

    count: int
    """Parameters the vehicle has."""
    listed: set
    """Indices that came in the list."""
    missing: int
    """Indices missing when the list was over."""
    reread: int
    """Distinct indices read again by index."""
    requests: int
    """PARAM_REQUEST_READ sent."""

    @property
    def asked_again(self) -> int:
        return self.requests - self.reread


def download_parameters(vehicle, gap_s: float = 2.0, batch: int = 10) -> Download:
    """Every parameter, as QGroundControl's parameter manager reads them: PARAM_REQUEST_LIST,
    then, once the stream has been quiet for ``gap_s`` vehicle seconds, PARAM_REQUEST_READ by
    index for whatever is missing (UDP drops datagrams, and the list is sent once). ArduPilot
    queues at most 20 read requests and drops the rest
    (``libraries/GCS_MAVLink/GCS_Param.cpp``, ``param_requests(20)``), so they go out in
    batches of ``batch``. Fails when a whole round of requests brings nothing new."""
    def listed(m) -> bool:
        # ArduPilot announces a parameter that changes with index -1 (65535) outside the
        # list (GCS::send_parameter_value in libraries/GCS_MAVLink/GCS_Param.cpp)
        return m.param_index != 0xFFFF

    vehicle.mav.param_request_list_send(vehicle.sysid, 1)
    first = vehicle.recv("PARAM_VALUE", cond=listed)
    count, seen = first.param_count, {first.param_index}
    asked: list[int] = []
    listing = True
    while len(seen) < count:
        if listing:
            try:
                m = vehicle.recv("PARAM_VALUE", gap_s, cond=listed)
            except AssertionError:
                listing = False   # the list is over: from now on, batch after batch
                in_list, missing = set(seen), count - len(seen)
                continue
            assert m.param_count == count
            seen.add(m.param_index)
            continue
        wanted = sorted(set(range(count)) - seen)[:batch]
        before = len(seen)
        for index in wanted:
            vehicle.mav.param_request_read_send(vehicle.sysid, 1, b"", index)
        asked += wanted
        with contextlib.suppress(AssertionError):
            while len(seen) - before < len(wanted):
                seen.add(vehicle.recv("PARAM_VALUE", gap_s, cond=listed).param_index)
        assert len(seen) > before, f"{len(seen)} of {count} parameters; re-reads unanswered"
    assert seen == set(range(count)), sorted(seen - set(range(count)))[:5]
    if listing:   # nothing was missing
        in_list, missing = seen, 0
    return Download(count, in_list, missing, len(set(asked)), len(asked))


class _Console:
    """MAVProxy as a user runs it, driven through its console (stdin), its output read line
    by line; its ``--out`` copy of the vehicle's stream goes to a pymavlink monitor."""

    def __init__(self, backend, workdir):
        import queue
        import shutil
        import subprocess
        import sys
        import threading
        from pathlib import Path

        from pymavlink import mavutil

        from tests.stub.conftest import free_ports

        exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
        if not Path(exe).exists():
            pytest.skip("MAVProxy is not installed (make test installs it)")
        mon = free_ports(1, span=1)
        self.monitor = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mon}")
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, exe, f"--master=udpin:127.0.0.1:{backend.port}",
             f"--out=udp:127.0.0.1:{mon}", "--nowait", "--default-modules=link,param,wp,mode,arm,"
             "cmdlong,misc,ftp,fence,rally,signing,log,terrain,battery,relay",
             f"--state-basedir={workdir}"],
            cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, start_new_session=True)   # its helpers: one group to stop
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.backend = backend

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip())

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, vehicle_s: float = 20.0):
        import queue
        import re

        deadline = time.monotonic() + vehicle_s / self.backend.speedup * 2.0 + 10.0
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"MAVProxy never printed {pattern!r}; last: {self.log[-8:]}") from None
            self.log.append(line)
            if m := re.search(pattern, line):
                return m

    def close(self) -> None:
        import contextlib
        import os
        import signal

        with contextlib.suppress(OSError):
            self.send("exit")
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=3)
        # it unloads its modules one by one (no need to wait for that), and a helper process
        # of its outlives it: stop the whole group
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=5)
        self.monitor.close()


def test_mavproxy_downloads_parameters_lists_waypoints_changes_mode_arms_takes_off_and_lands(
        backend, reset_after, observe, tmp_path):
    """MAVProxy (ArduPilot's own ground station) driven through its console: it finds the
    vehicle, downloads every parameter (by MAVLink FTP on ArduCopter; the stub NAKs FTP and
    MAVProxy falls back at once to PARAM_REQUEST_LIST), lists the mission (home as item 0),
    switches to GUIDED, arms, takes off to 5 m and lands; the vehicle disarms on the ground."""
    from tests.sitl.conftest import Vehicle

    v = Vehicle(backend)   # on the ground and disarmed, whatever an earlier test left
    try:
        v.reset()
        v.recv("HEARTBEAT", cond=lambda m: not m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
    finally:
        v.close()
    c = _Console(backend, tmp_path)
    try:
        c.expect(r"Detected vehicle \d+:1 on link")
        t_found = time.monotonic()
        n = int(c.expect(r"Received (\d+) parameters", 60).group(1))
        t_params = time.monotonic() - t_found
        assert n >= 10
        c.send("wp list")
        assert int(c.expect(r"Requesting (\d+) waypoints").group(1)) >= 1   # home
        c.expect(r"Saved \d+ waypoints")
        c.send("mode GUIDED")
        c.expect(r"GUIDED>|Mode GUIDED")
        deadline = time.monotonic() + 30
        while True:
            c.send("arm throttle")
            try:
                c.expect(r"^ARMED", 5)   # MAVProxy's line when a heartbeat shows it armed
                break
            except AssertionError:
                assert time.monotonic() < deadline, c.log[-8:]
        c.send("takeoff 5")
        c.expect(r"NAV_TAKEOFF: ACCEPTED")
        alt = c.monitor.recv_match(type="GLOBAL_POSITION_INT", blocking=True,
                                   timeout=40 / backend.speedup * 2 + 10,
                                   condition="GLOBAL_POSITION_INT.relative_alt > 4500")
        assert alt is not None, c.log[-8:]
        c.send("mode LAND")
        c.expect(r"DISARMED", 60)
        observe(params=n, params_wall_s=t_params)
        # the parameter download took no FTP timeout (MAVProxy waits seconds for one)
        assert t_params < 10.0
    finally:
        c.close()
