"""MAVLink 2 signing on a real ArduCopter SITL: SETUP_SIGNING, then unsigned commands are
ignored and signed ones obeyed (``libraries/GCS_MAVLink/GCS_Signing.cpp``).

ArduPilot accepts unsigned messages on its channel 0 whatever the key (taken to be USB),
which is SERIAL0 here; the test therefore talks to SERIAL1 (``tcp:127.0.0.1:5762+10 I``,
channel 1), where the key is enforced. The instance is this module's own, so that the key it
sets never reaches the session's shared SITL. The same flow runs against the stub's ArduCopter
flavour on its TCP port (``sim_stub.signing`` follows the same source).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.signing import signing_timestamp
from gfmav.sitl import SitlFleet, SitlInstance, find_defaults
from tests.sitl.conftest import BOOT_TIMEOUT_S, GCS_SYSID, HERE, HOME, SPEEDUP, lease_instance
from tests.stub.conftest import free_ports

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(180)]

KEY = bytes(range(101, 133))
ARM = ml.MAV_CMD_COMPONENT_ARM_DISARM
STABILIZE, GUIDED = 0, 4
QUIET_S = 3.0
"""Wall seconds an ignored command is given to be answered anyway (15 vehicle seconds)."""


@dataclass
class Copter:
    url: str
    """A TCP MAVLink port on which the key is enforced."""
    system_id: int
    log_path: Path | None = None


@pytest.fixture(scope="module", params=["stub", "sitl"])
def copter(request, tmp_path_factory):
    if request.param == "stub":
        from gfmav.vehicle import load_vehicle
        from sim_stub.cli import add_vehicle
        from sim_stub.server import StubServer, StubThread

        server = StubServer(speedup=SPEEDUP)
        tcp = free_ports(1)
        add_vehicle(server, load_vehicle(HERE / "vehicles" / "ardupilot_copter.toml"), 0,
                    base_port=free_ports(1, span=6), origin=HOME, boot_delay_s=0.0,
                    tcp_base_port=tcp)
        with StubThread(server):
            yield Copter(f"tcp:127.0.0.1:{tcp}", 1)
        return
    binary = request.getfixturevalue("sitl_binary")
    with lease_instance() as (i, serial0):
        inst = SitlInstance(agent_id="signing", instance=i, system_id=i + 1, home=HOME,
                            serial0_port=serial0, workdir=tmp_path_factory.mktemp("sitl-signing"))
        with SitlFleet([inst], binary=binary, defaults=find_defaults(binary),
                       speedup=SPEEDUP, detach=False) as fleet:
            fleet.wait_armable(BOOT_TIMEOUT_S)
            yield Copter(f"tcp:127.0.0.1:{5762 + 10 * i}", inst.system_id, inst.log_path)


class Serial1:
    """A pymavlink ground station on the copter's TCP port (SITL: SERIAL1)."""

    def __init__(self, copter: Copter):
        from pymavlink import mavutil

        self.sysid = copter.system_id
        self.conn = mavutil.mavlink_connection(copter.url, source_system=GCS_SYSID,
                                               source_component=190)
        self.log = copter.log_path

    def recv(self, kind: str, timeout_s: float = 10.0, cond=None):
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=min(left, 0.2))
            if m is not None and m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1 \
                    and (cond is None or cond(m)):
                return m
        return None

    def command(self, command: int, *params, timeout_s: float = 10.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s, cond=lambda m: m.command == command)

    def armed(self) -> bool:
        hb = self.recv("HEARTBEAT")
        assert hb is not None, f"no heartbeat; see {self.log}"
        return bool(hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)


def test_after_setup_signing_unsigned_arm_is_ignored_and_signed_arm_obeyed(copter):
    gcs = Serial1(copter)
    try:
        assert gcs.recv("HEARTBEAT") is not None, f"no heartbeat on SERIAL1; see {copter.log_path}"
        # the control: without a key the same unsigned command is answered
        ack = gcs.command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, STABILIZE)
        assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED, ack
        gcs.conn.mav.setup_signing_send(gcs.sysid, 1, list(KEY), signing_timestamp(time.time()))
        # ArduPilot signs from then on: its frames carry the signed flag
        hb = gcs.recv("HEARTBEAT", cond=lambda m: m.get_header().incompat_flags & 1)
        assert hb is not None, "ArduCopter does not sign after SETUP_SIGNING"

        for _ in range(2):  # unsigned: dropped before any handler, so not even a refusal
            assert gcs.command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                               GUIDED, timeout_s=QUIET_S / 2) is None
        assert gcs.command(ARM, 1, timeout_s=QUIET_S) is None
        assert not gcs.armed()
        assert gcs.recv("HEARTBEAT").custom_mode != GUIDED

        gcs.conn.setup_signing(KEY, sign_outgoing=True, link_id=1)
        ack = gcs.command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED, ack
        deadline = time.monotonic() + 30
        while (ack := gcs.command(ARM, 1)) is None or ack.result != ml.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, f"signed arm refused: {ack}"
        assert gcs.recv("HEARTBEAT", cond=lambda m: m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
        assert gcs.conn.mav.signing.goodsig_count > 0 and gcs.conn.mav.signing.badsig_count == 0

        ack = gcs.command(ARM, 0, 21196)
        assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED
        gcs.conn.mav.setup_signing_send(gcs.sysid, 1, [0] * 32, 0)  # signed: signing off
        gcs.conn.disable_signing()
        assert gcs.recv("HEARTBEAT", cond=lambda m: not m.get_header().incompat_flags & 1)
    finally:
        gcs.conn.close()
