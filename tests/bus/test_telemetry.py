import pytest

from gfmav.bus.keys import telemetry_key
from gfmav.bus.payload import PayloadError, TelemetryMsg, encode
from gfmav.bus.telemetry import TelemetryPublisher, TelemetryTable

from .conftest import FakeClock, wait_until

MISSION = "t2"


def _telemetry(agent, seq=0, **kw):
    base = dict(
        agent=agent,
        seq=seq,
        stamp_s=1.0,
        wall_s=1.7e9,
        role="follower",
        group="g1",
        mode="OFFBOARD",
        armed=True,
        degraded=False,
        heartbeat_age_s=0.05,
        neighbour_ages_s={"l0": 0.02},
        loop_rate_hz=50.0,
        tracking_error_m=0.2,
        leader_observer_error=0.01,
        state_observer_error=0.03,
        nearest_distance_m=2.5,
        safety_events=0,
        alt_m=10.0,
        y=(1.0, 2.0),
    )
    base.update(kw)
    return TelemetryMsg(**base)


def test_monitor_table_sees_every_agents_latest_telemetry(mesh):
    monitor, a, b = mesh(3)
    clock = FakeClock(5.0)
    with (
        TelemetryTable(monitor, MISSION, clock=clock) as table,
        TelemetryPublisher(a, MISSION, "f1") as pub_a,
        TelemetryPublisher(b, MISSION, "f2") as pub_b,
    ):
        wait_until(lambda: pub_a.matched and pub_b.matched, what="monitor subscribed")
        pub_a.publish(_telemetry("f1", seq=1))
        pub_a.publish(_telemetry("f1", seq=2, degraded=True))
        pub_b.publish(_telemetry("f2", seq=1, nearest_distance_m=None))
        wait_until(
            lambda: {a: e.msg.seq for a, e in table.snapshot().items()} == {"f1": 2, "f2": 1},
            what="latest telemetry of both agents",
        )
        seen = table.snapshot(now=6.0)
        assert seen["f1"].msg.degraded and seen["f1"].age_s == 1.0
        assert seen["f2"].msg == _telemetry("f2", seq=1, nearest_distance_m=None)


def test_malformed_telemetry_is_counted_not_shown(mesh):
    monitor, a = mesh(2)
    with TelemetryTable(monitor, MISSION) as table, TelemetryPublisher(a, MISSION, "f1") as pub:
        wait_until(lambda: pub.matched, what="monitor subscribed")
        a.put(telemetry_key(MISSION, "f1"), b"GF\x01\x02\x05\x00{oops")
        wait_until(lambda: table.malformed() == {"f1": 1}, what="the malformed payload counted")
        a.put(telemetry_key(MISSION, "f1"), encode(_telemetry("f9")))
        wait_until(lambda: table.malformed() == {"f1": 2}, what="another agent's telemetry refused")
        assert table.snapshot() == {}


def test_telemetry_publisher_refuses_another_agent(mesh):
    (a,) = mesh(1)
    with TelemetryPublisher(a, MISSION, "f1") as pub, pytest.raises(PayloadError, match="'f2'"):
        pub.publish(_telemetry("f2"))
