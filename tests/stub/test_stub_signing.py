"""MAVLink 2 signing: key files, the signing rules, and the stub and the agent's link over UDP."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time

import pytest

from gfmav.errors import ConfigError
from gfmav.mavlink.codec import Codec
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import PX4_MULTIROTOR
from gfmav.mavlink.signing import MAVLINK_EPOCH_UNIX_S, Signing, load_key, signing_timestamp, write_key
from gfmav.runtime.link import LinkKey, MavlinkLink, link_signing
from sim_stub.cli import add_vehicle
from sim_stub.server import StubServer

from .conftest import ROOT, free_ports, wait_for

pytestmark = pytest.mark.timeout(60)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(32 - i for i in range(32))
ARM = ml.MAV_CMD_COMPONENT_ARM_DISARM
QUIET_S = 1.0
"""How long an ignored command is given to be answered anyway (a wrong answer comes in ms)."""


# ---------------------------------------------------------------- keys and rules

def test_key_file_round_trip_is_private(tmp_path):
    path = tmp_path / "mission.key"
    key = write_key(path)
    assert len(key) == 32 and load_key(path) == key
    assert os.stat(path).st_mode & 0o777 == 0o600
    with pytest.raises(ConfigError):
        write_key(path)  # never overwrites a key


def test_world_readable_key_file_is_refused_naming_it(tmp_path):
    path = tmp_path / "open.key"
    path.write_text(KEY.hex())
    path.chmod(0o644)
    with pytest.raises(ConfigError) as e:
        load_key(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value) and "0644" in str(e.value)


@pytest.mark.parametrize("text", ["", "zz" * 32, "ab" * 31, "ab" * 33])
def test_malformed_key_file_is_refused(tmp_path, text):
    path = tmp_path / "bad.key"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match="64 hexadecimal digits"):
        load_key(path)


def test_timestamps_count_10us_since_2015_and_never_go_back():
    assert signing_timestamp(MAVLINK_EPOCH_UNIX_S) == 0
    assert signing_timestamp(MAVLINK_EPOCH_UNIX_S + 1.5) == 150_000
    now = [MAVLINK_EPOCH_UNIX_S + 100.0]
    s = Signing(KEY, clock=lambda: now[0])
    a = s.next_timestamp()
    now[0] -= 50.0  # the wall clock is set back
    b, c = s.next_timestamp(), s.next_timestamp()
    assert a == 100 * 100_000 + 1 and b == a + 1 and c == b + 1
    now[0] += 60.0
    assert s.next_timestamp() == 110 * 100_000


def _signed_frame(key: bytes, stamp: int, sysid: int = 255) -> bytes:
    codec = Codec(sysid, 190, Signing(key, initial_timestamp=stamp - 1, clock=lambda: 0.0))
    return codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 0))


def test_check_verifies_signature_before_recording_a_stamp():
    """A forged frame stamped far ahead must not lock the real sender out (pymavlink's
    ``check_signature`` records the stamp first; the C library checks the signature first)."""
    now = 10 ** 12
    s = Signing(KEY, initial_timestamp=now, clock=lambda: 0.0)
    assert s.check(_signed_frame(OTHER_KEY, now + 10 ** 9), 0) == "bad_signature"
    assert s.check(_signed_frame(KEY, now + 5), 0) is None
    assert s.check(_signed_frame(KEY, now + 5), 0) == "replayed"
    assert s.check(_signed_frame(KEY, now - 7_000_000, sysid=7), 0) == "stale_stream"
    assert s.timestamp == now + 5  # an accepted stamp ahead of ours moves ours on
    assert s.rejected == 3 and s.counts["signed"] == 1


# ---------------------------------------------------------------- over UDP

def _command(c, command: int, *params):
    """COMMAND_LONG from the client's MAVLink 2 codec (``conn.mav``: the one that signs)."""
    p = list(params) + [0.0] * (7 - len(params))
    c.conn.mav.command_long_send(1, 1, command, 0, *p)
    return c.recv("COMMAND_ACK", cond=lambda m: m.command == command)


def _stub(profile, key=KEY, name="multirotor_velocity", **kw):
    base = free_ports(1, span=41)
    server = StubServer()
    vehicle = add_vehicle(server, profile(name), 0, base_port=base,
                          boot_delay_s=0.0, mavlink_key=key, **kw)
    return base, server, vehicle


def test_signed_link_and_signed_stub_arm(profile, stub_thread):
    base, server, vehicle = _stub(profile)
    stub = stub_thread(server)

    async def fly():
        acks = asyncio.Queue()
        seen = []

        def on_message(m, t_rx):
            seen.append(m.get_type())
            if m.get_type() == "COMMAND_ACK":
                acks.put_nowait(m)

        link = MavlinkLink(f"udpin:127.0.0.1:{base}", on_message, key=LinkKey(KEY))
        await link.open()
        try:
            deadline = time.monotonic() + 5
            while "HEARTBEAT" not in seen:
                assert time.monotonic() < deadline, "no signed HEARTBEAT from the stub"
                await asyncio.sleep(0.02)
            link.send(link.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = await asyncio.wait_for(acks.get(), 5)
            return ack, link.signing
        finally:
            link.close()

    ack, signing = asyncio.run(fly())
    assert ack.command == ARM and ack.result == ml.MAV_RESULT_ACCEPTED
    assert stub.call(lambda: vehicle.armed)
    assert signing.rejected == 0 and signing.counts["signed"] > 0  # the stub signs
    assert stub.call(lambda: vehicle.counters.rx_signing_rejected) == 0


def test_link_with_key_drops_and_reports_an_unsigned_vehicle_once(profile, stub_thread):
    base, server, _ = _stub(profile, key=None)
    stub_thread(server)
    lines: list[str] = []

    async def listen():
        got = []
        with link_signing(LinkKey(KEY, log=lines.append)):
            link = MavlinkLink(f"udpin:127.0.0.1:{base}", lambda m, t: got.append(m))
        await link.open()
        try:
            deadline = time.monotonic() + 5
            while link.signing.rejected < 5:
                assert time.monotonic() < deadline
                await asyncio.sleep(0.02)
        finally:
            link.close()
        return got, link.signing

    got, signing = asyncio.run(listen())
    assert got == [] and signing.counts["unsigned"] >= 5
    assert len(lines) == 1 and "unsigned" in lines[0] and f"udpin:127.0.0.1:{base}" in lines[0]


def test_unsigned_forged_and_replayed_commands_are_ignored(profile, client, stub_thread):
    base, server, vehicle = _stub(profile)
    stub = stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")  # unsigned client without a key: it reads the signed stream
    counters = vehicle.counters
    mode0 = stub.call(lambda: vehicle.mode)

    c.conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.conn.mav.set_mode_send(1, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        PX4_MULTIROTOR.custom_mode("AUTO.LOITER"))
    wait_for(lambda: counters.rx_signing_rejected >= 2, what="two unsigned drops")

    c.conn.setup_signing(OTHER_KEY, sign_outgoing=True, link_id=0)  # a forger's key
    c.conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: counters.rx_signing_rejected >= 3, what="the forged frame dropped")

    c.conn.setup_signing(KEY, sign_outgoing=True, link_id=1)
    arm = c.conn.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.conn.mav)
    c.conn.write(arm)
    assert c.recv("COMMAND_ACK", cond=lambda m: m.command == ARM).result == 0
    c.conn.mav.command_long_send(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm, signed
    c.recv("COMMAND_ACK", cond=lambda m: m.command == ARM)
    wait_for(lambda: not stub.call(lambda: vehicle.armed), what="disarmed")
    c.conn.write(arm)  # an eavesdropper replays the recorded arm frame
    wait_for(lambda: counters.rx_signing_rejected >= 4, what="the replay dropped")

    deadline = time.monotonic() + QUIET_S
    while time.monotonic() < deadline:
        m = c.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        assert m is None, f"an ignored command was answered: {m}"
    assert not stub.call(lambda: vehicle.armed)
    assert stub.call(lambda: vehicle.mode) == mode0
    ep = server.endpoints[0]
    counts = stub.call(lambda: dict(ep.signing.signing.counts))
    assert counts["unsigned"] == 2 and counts["bad_signature"] == 1 and counts["replayed"] == 1
    assert counters.rx_signing_rejected == 4


@pytest.mark.parametrize("name, lead_s", [("arducopter_velocity", 60.0),
                                          ("multirotor_velocity", 0.0)])
def test_setup_signing_turns_signing_on_and_off(profile, client, stub_thread, name, lead_s):
    """ArduPilot starts the key's stamps a minute past ``initial_timestamp``, PX4 at it."""
    base, server, vehicle = _stub(profile, key=None, name=name)
    stub = stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    now = signing_timestamp(time.time())
    c.conn.mav.setup_signing_send(1, 1, list(KEY), now)
    ep = server.endpoints[0]
    wait_for(lambda: stub.call(lambda: ep.signing.signing is not None), what="signing on")
    c.conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: vehicle.counters.rx_signing_rejected >= 1, what="unsigned arm dropped")
    assert not stub.call(lambda: vehicle.armed)
    own = stub.call(lambda: ep.signing.signing.timestamp)
    assert now + lead_s * 100_000 <= own < now + (lead_s + 30.0) * 100_000

    assert stub.call(lambda: ep.signing.signing.counts["unsigned"]) == 1

    c.conn.setup_signing(KEY, sign_outgoing=True, link_id=2)
    assert _command(c, ARM, 1).result == ml.MAV_RESULT_ACCEPTED
    c.conn.mav.setup_signing_send(1, 1, [0] * 32, 0)  # signed, all zero: signing off
    wait_for(lambda: stub.call(lambda: ep.signing.signing is None), what="signing off")
    c.conn.disable_signing()
    assert _command(c, ARM, 0).result == ml.MAV_RESULT_ACCEPTED


def test_stub_cli_refuses_a_world_readable_key_and_signs_with_a_private_one(tmp_path):
    path = tmp_path / "k"
    path.write_text(KEY.hex())
    path.chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "sim_stub", "--profile", "multirotor_velocity",
                        "--mavlink-key", str(path), "--duration", "0.1"],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0], r.stderr
    path.chmod(0o600)
    r = subprocess.run([sys.executable, "-m", "sim_stub", "--profile", "multirotor_velocity",
                        "--mavlink-key", str(path), "--base-port", str(free_ports(1, span=41)),
                        "--duration", "0.3"],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0 and "signing: MAVLink 2 messages are signed" in r.stdout, r.stderr


@pytest.mark.parametrize("command", [["agent", "--id", "L1"], ["run"], ["stub"]])
def test_gfmav_commands_refuse_a_world_readable_key_in_one_line(tmp_path, command):
    path = tmp_path / "k"
    path.write_text(KEY.hex())
    path.chmod(0o604)
    mission = str(ROOT / "mission" / "atmospheric_monitoring.toml")
    argv = [sys.executable, "-m", "gfmav", command[0], mission, *command[1:],
            "--mavlink-key", str(path)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "0604" in lines[0], r.stderr


def test_the_agents_vehicle_link_signs_with_the_commands_key():
    """``gfmav agent --mavlink-key`` reaches the link through the agent's own code."""
    from gfmav.mavlink.geo import GeoPoint
    from gfmav.runtime.vehicle import VehicleClient

    port = free_ports(1)

    async def open_one():
        return VehicleClient(f"udpin:127.0.0.1:{port}", GeoPoint(0.0, 0.0, 0.0)).link

    with link_signing(LinkKey(KEY)):
        signed = asyncio.run(open_one())
    unsigned = asyncio.run(open_one())
    assert signed.signing is not None and signed.signing.key == KEY
    assert signed.codec.mav.signing.sign_outgoing
    assert unsigned.signing is None


def test_agents_vehicle_client_flies_a_signed_stub_only_with_the_key(profile, stub_thread):
    """The agent's own vehicle code under ``gfmav agent --mavlink-key``: heartbeat, streams and
    arming work with the key; without it the vehicle ignores every command."""
    from gfmav.errors import LinkError
    from gfmav.mavlink.geo import GeoPoint
    from gfmav.runtime.vehicle import VehicleClient

    base, server, vehicle = _stub(profile)
    stub = stub_thread(server)

    async def session():
        v = await VehicleClient(f"udpin:127.0.0.1:{base}", GeoPoint(0.0, 0.0, 0.0), 1).open()
        try:
            await v.wait_heartbeat(5)
            await v.set_message_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)
            result = await v.command(ARM, 1)
            await v.wait_for(lambda: v.sample is not None, 5, "a position sample")
            return result
        finally:
            v.close()

    with link_signing(LinkKey(KEY)):
        assert asyncio.run(session()) == ml.MAV_RESULT_ACCEPTED
    assert stub.call(lambda: vehicle.armed)
    stub.call(lambda: vehicle.handle(ml.MAVLink_command_long_message(1, 1, ARM, 0, 0, 0, 0, 0,
                                                                     0, 0, 0)))
    assert not stub.call(lambda: vehicle.armed)
    rejected = vehicle.counters.rx_signing_rejected
    with pytest.raises(LinkError, match="no COMMAND_ACK"):
        asyncio.run(session())  # unsigned: heard, but never obeyed
    assert not stub.call(lambda: vehicle.armed)
    assert vehicle.counters.rx_signing_rejected > rejected
