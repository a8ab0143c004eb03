"""gfmav monitor: the pure snapshot, the dashboard, the recording, and the CLI over real Zenoh."""

from __future__ import annotations

import io
import json
import math
import socket
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from rich.console import Console

from gfmav.bus.payload import StateMsg, TelemetryMsg
from gfmav.monitor import (
    SILENT_AFTER_S,
    AgentEntry,
    MissionInfo,
    NetRecorder,
    algebraic_connectivity,
    mission_info,
    render,
    snapshot,
)

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MISSION = ROOT / "mission" / "atmospheric_monitoring.toml"

AGENT_FIELDS = {
    "role", "group", "status", "mode", "armed", "degraded", "silent", "age_s",
    "heartbeat_age_s", "neighbour_age_max_s", "loop_rate_hz", "tracking_error_m",
    "leader_observer_error", "state_observer_error", "nearest_distance_m", "safety_events",
    "alt_m", "warning", "y",
}


def _telemetry(agent, y=(0.0, 0.0), seq=1, **kw):
    base = dict(
        agent=agent, seq=seq, stamp_s=12.5, wall_s=1.7e9, role="follower", group="g",
        mode="OFFBOARD", armed=True, degraded=False, heartbeat_age_s=0.04,
        neighbour_ages_s={"x": 0.02, "z": 0.11}, loop_rate_hz=49.8, tracking_error_m=0.31,
        leader_observer_error=0.012, state_observer_error=0.004, nearest_distance_m=2.5,
        safety_events=0, alt_m=30.0, y=y,
    )
    base.update(kw)
    return TelemetryMsg(**base)


def _state(agent, y, seq=1, leader=False):
    return StateMsg(agent=agent, seq=seq, stamp_s=12.5, wall_s=1.7e9, y=y, yhat=y, leader=leader)


def _ring(nodes):
    return {frozenset((nodes[k], nodes[(k + 1) % len(nodes)])): 1.0 for k in range(len(nodes))}


def _square(side=3.0, t=10.0):
    """Four live followers on the corners of a square, in ring order a-b-c-d."""
    corners = {"a": (0.0, 0.0), "b": (side, 0.0), "c": (side, side), "d": (0.0, side)}
    return {k: AgentEntry(telemetry=_telemetry(k, y), telemetry_s=t, present=True)
            for k, y in corners.items()}


# --------------------------------------------------------------------------- λ2


def test_lambda2_of_a_four_ring_is_two():
    nodes = ["a", "b", "c", "d"]
    assert algebraic_connectivity(nodes, _ring(nodes)) == pytest.approx(2.0, abs=1e-12)


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_lambda2_of_a_path_is_two_minus_two_cos_pi_over_n(n):
    nodes = [f"n{k}" for k in range(n)]
    path = {frozenset((nodes[k], nodes[k + 1])): 1.0 for k in range(n - 1)}
    assert algebraic_connectivity(nodes, path) == pytest.approx(2 - 2 * math.cos(math.pi / n))


def test_lambda2_is_zero_for_a_disconnected_graph_and_ignores_foreign_edges():
    links = {frozenset(("a", "b")): 1.0, frozenset(("c", "zz")): 1.0}
    assert algebraic_connectivity(["a", "b", "c"], links) == 0.0
    with pytest.raises(ValueError, match="two nodes"):
        algebraic_connectivity(["a"], {})


# --------------------------------------------------------------------------- snapshot


def test_with_altitude_slots_a_groups_distances_are_three_dimensional():
    """Two followers passing over each other: 0.5 m apart in the plane, 2.5 m in altitude."""
    entries = {k: AgentEntry(telemetry=_telemetry(k, y, alt_m=alt), telemetry_s=10.0, present=True)
               for k, y, alt in (("a", (0.0, 0.0), 15.0), ("b", (0.5, 0.0), 17.5))}
    plane = snapshot(entries, MissionInfo(name="m"), now=10.5)["groups"]["g"]
    slots = snapshot(entries, MissionInfo(name="m", vertical=True), now=10.5)["groups"]["g"]
    assert plane["min_distance"] == pytest.approx(0.5)
    assert slots["min_distance"] == pytest.approx(math.hypot(0.5, 2.5))


def test_group_distances_and_lambda2_of_a_square_against_the_topology_and_range():
    ring = _ring(["a", "b", "c", "d"])
    info = MissionInfo(name="m", D_CA_min=1.0, D_CM_max=5.0, links=ring)
    g = snapshot(_square(3.0), info, now=10.5)["groups"]["g"]
    assert g["followers"] == 4 and g["live_followers"] == 4
    assert g["min_distance"] == pytest.approx(3.0)
    assert g["max_distance"] == pytest.approx(3.0 * math.sqrt(2))
    assert g["lambda2"] == pytest.approx(2.0)  # the ring, every edge in range
    out_of_range = MissionInfo(name="m", D_CM_max=2.9, links=ring)
    assert snapshot(_square(3.0), out_of_range, now=10.5)["groups"]["g"]["lambda2"] == 0.0


def test_without_a_topology_every_in_range_pair_is_a_link():
    complete = snapshot(_square(3.0), MissionInfo(name="m"), now=10.5)["groups"]["g"]
    assert complete["lambda2"] == pytest.approx(4.0)  # K4
    sides_only = MissionInfo(name="m", D_CM_max=3.5)  # the diagonals (4.24 m) are out of range
    assert snapshot(_square(3.0), sides_only, now=10.5)["groups"]["g"]["lambda2"] == \
        pytest.approx(2.0)


def test_silence_follows_telemetry_age_and_the_presence_token():
    entries = {
        "fresh": AgentEntry(telemetry=_telemetry("fresh"), telemetry_s=10.0, present=True),
        "gone": AgentEntry(telemetry=_telemetry("gone"), telemetry_s=10.0, present=False),
        "tokenless": AgentEntry(telemetry=_telemetry("tokenless"), telemetry_s=10.0),
        "arming": AgentEntry(present=True),
    }
    info = MissionInfo(name="m", roles={"roster": "follower"}, groups={"roster": "g"})
    early = snapshot(entries, info, now=10.0 + SILENT_AFTER_S - 0.1)["agents"]
    assert {a: r["status"] for a, r in early.items()} == {
        "fresh": "live", "gone": "silent", "tokenless": "live", "arming": "waiting",
        "roster": "silent"}
    late = snapshot(entries, info, now=10.0 + SILENT_AFTER_S + 0.1)["agents"]
    assert late["fresh"]["silent"] and late["fresh"]["age_s"] == pytest.approx(2.1)
    assert late["fresh"]["mode"] == "OFFBOARD"  # the last values stay on screen
    assert late["roster"]["silent"] and late["roster"]["age_s"] is None
    assert late["roster"]["mode"] is None and late["roster"]["role"] == "follower"
    assert not late["arming"]["silent"]


def test_a_silent_follower_is_left_out_of_distances_and_cuts_the_graph():
    entries = _square(3.0, t=10.0)
    entries["d"] = AgentEntry(telemetry=_telemetry("d", (0.0, 0.1)), telemetry_s=5.0)
    g = snapshot(entries, MissionInfo(name="m", links=_ring(list("abcd"))), now=10.5)["groups"]
    assert g["g"]["live_followers"] == 3
    assert g["g"]["min_distance"] == pytest.approx(3.0)  # d's stale 0.1 m to a is ignored
    assert g["g"]["lambda2"] == 0.0


def test_the_latest_of_state_and_telemetry_gives_the_position():
    e = AgentEntry(telemetry=_telemetry("a", (1.0, 1.0)), telemetry_s=10.0,
                   state=_state("a", (2.0, 2.0)), state_s=10.2)
    assert snapshot({"a": e}, MissionInfo(name="m"), now=10.3)["agents"]["a"]["y"] == [2.0, 2.0]
    e = AgentEntry(telemetry=_telemetry("a", (1.0, 1.0)), telemetry_s=10.2,
                   state=_state("a", (2.0, 2.0)), state_s=10.0)
    assert snapshot({"a": e}, MissionInfo(name="m"), now=10.3)["agents"]["a"]["y"] == [1.0, 1.0]


def test_snapshot_is_json_with_the_documented_fields_and_order():
    entries = _square(3.0)
    entries["L"] = AgentEntry(telemetry=_telemetry("L", role="leader", leader_observer_error=None),
                              telemetry_s=10.0)
    entries["only_state"] = AgentEntry(state=_state("only_state", (9.0, 9.0), leader=True),
                                       state_s=10.0)
    snap = json.loads(json.dumps(snapshot(entries, MissionInfo(name="m"), now=10.1, malformed=3)))
    assert set(snap) == {"mission", "limits", "agents", "groups", "malformed"}
    assert snap["malformed"] == 3
    assert list(snap["agents"])[:5] == ["L", "a", "b", "c", "d"]  # group g, leader first
    for row in snap["agents"].values():
        assert set(row) == AGENT_FIELDS
    assert snap["agents"]["a"]["neighbour_age_max_s"] == pytest.approx(0.11)
    assert snap["agents"]["only_state"]["role"] == "leader"
    assert snap["agents"]["only_state"]["status"] == "waiting"
    assert set(snap["groups"]["g"]) == {"followers", "live_followers", "min_distance",
                                        "max_distance", "lambda2"}


# --------------------------------------------------------------------------- mission info


def test_mission_info_from_the_default_file_and_from_names():
    info = mission_info(str(DEFAULT_MISSION))
    assert info.name == "atmospheric_monitoring"
    assert info.roles["L1"] == "leader" and info.groups["7"] == "2"
    assert set(info.links) == {frozenset(p) for p in
                               [("1", "2"), ("2", "3"), ("3", "4"), ("4", "1"),
                                ("5", "6"), ("6", "7"), ("7", "5")]}
    assert (info.D_CA_min, info.D_CM_max) == (0.65, 55.0)
    by_name = mission_info(None)
    assert by_name.name == "atmospheric_monitoring" and by_name.D_CM_max == 55.0
    assert by_name.roles == {} and by_name.links is None
    other = mission_info("survey")
    assert other.D_CA_min is None and other.D_CM_max is None


def test_mission_info_errors_are_one_line_gfmav_errors(tmp_path):
    from gfmav.errors import ConfigError

    with pytest.raises(ConfigError, match="no such mission file"):
        mission_info(str(tmp_path / "nope.toml"))
    with pytest.raises(ConfigError, match="key chunk"):
        mission_info("two words")


# --------------------------------------------------------------------------- dashboard


def _text(renderable) -> str:
    console = Console(record=True, width=160, file=io.StringIO())
    console.print(renderable)
    return console.export_text()


def test_dashboard_renders_agents_groups_and_silence():
    entries = _square(3.0)
    entries["L"] = AgentEntry(telemetry=_telemetry("L", role="leader"), telemetry_s=10.0)
    entries["d"] = AgentEntry(telemetry=_telemetry("d", (0.0, 0.3), degraded=True,
                                                   safety_events=4), telemetry_s=6.8)
    info = MissionInfo(name="demo", D_CA_min=0.65, D_CM_max=55.0, links=_ring(list("abcd")))
    text = _text(render(snapshot(entries, info, now=10.0, malformed=2), "recording x.mcap"))
    assert "mission demo" in text and "malformed 2" in text and "recording x.mcap" in text
    assert "SILENT 3.2s" in text and text.count("LIVE") == 4
    for header in ("agent", "hb s", "nbr s", "loop Hz", "track m", "ldr obs", "st obs",
                   "near m", "safety", "min dist m", "max dist m", "λ2"):
        assert header in text
    assert "[0.65, 55]" in text and "3/4" in text
    assert "49.8" in text and "0.012" in text


def test_free_text_from_the_network_is_not_read_as_markup():
    e = AgentEntry(telemetry=_telemetry("a", mode="[/oops] [bold]", group="[g]"), telemetry_s=1.0)
    text = _text(render(snapshot({"a": e}, MissionInfo(name="m"), now=1.0)))
    assert "[/oops] [bold]" in text and "[g]" in text


def test_dashboard_before_any_agent_says_waiting():
    text = _text(render(snapshot({}, MissionInfo(name="m"), now=0.0)))
    assert "waiting for agents" in text and "safe band unknown" in text


# --------------------------------------------------------------------------- recording


def _records(path: Path) -> list:
    """Records of an MCAP file up to its end or its first damage (a killed writer)."""
    out = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                out.append(rec)
        except Exception:  # noqa: BLE001 - a cut-off file ends in any of several errors
            pass
    return out


def test_recording_of_a_killed_monitor_keeps_its_flushed_chunks(tmp_path):
    path = tmp_path / "net.mcap"
    rec = NetRecorder(path, MissionInfo(name="m"), ["tcp/127.0.0.1:1"], flush_period_s=0.0)
    rec.telemetry(_telemetry("a"), 1.7e9 + 1)
    rec.state(_state("a", (1.0, 2.0)), 1.7e9 + 1.01)
    rec.tick()  # flushes: the period is zero
    # no close(): the file has no footer, as when the monitor is killed
    messages = [r for r in _records(path) if isinstance(r, Message)]
    assert len(messages) == 3  # meta, telemetry, state
    rec.close()


# --------------------------------------------------------------------------- over real Zenoh


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class _FakeRun:
    """A listening session standing in for ``gfmav run``: three agents' traffic, one bad payload.

    Publishing starts once the monitor's subscriber matches; the malformed payload goes out
    first, on the same priority as telemetry, so it arrives before any valid telemetry.
    """

    POSITIONS = {"L1": (10.0, 10.0), "f1": (0.0, 0.0), "f2": (3.0, 4.0)}

    def __init__(self, mission: str) -> None:
        import zenoh

        from gfmav.bus import (
            StatePublisher,
            TelemetryPublisher,
            declare_presence,
            open_session,
            telemetry_key,
        )

        self.endpoint = _endpoint()
        self.session = open_session(listen=[self.endpoint])
        self.tokens = [declare_presence(self.session, mission, a) for a in self.POSITIONS]
        self.tele = {a: TelemetryPublisher(self.session, mission, a) for a in self.POSITIONS}
        self.state = {a: StatePublisher(self.session, mission, a) for a in self.POSITIONS}
        self.bad = self.session.declare_publisher(
            telemetry_key(mission, "f9"), priority=zenoh.Priority.DATA_LOW, express=True)
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            deadline = time.monotonic() + 10.0
            while not self.bad.matching_status.matching:
                if self.stop.is_set() or time.monotonic() > deadline:
                    return
                time.sleep(0.002)
            self.bad.put(b"GF\x01\x02\x05\x00{oops")
            seq = 0
            while not self.stop.is_set():
                seq += 1
                for a, y in self.POSITIONS.items():
                    leader = a.startswith("L")
                    self.state[a].publish(_state(a, y, seq=seq, leader=leader))
                    self.tele[a].publish(_telemetry(
                        a, y, seq=seq, role="leader" if leader else "follower",
                        leader_observer_error=None if leader else 0.012,
                        tracking_error_m=0.5 if a == "f2" else 0.31,
                        safety_events=2 if a == "f1" else 0))
                self.stop.wait(0.02)  # pacing of the fake agents, 50 Hz
        except BaseException as exc:  # reported by close()
            self.error = exc

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.session.close()
        if self.error is not None:
            raise self.error


@pytest.fixture
def fake_run():
    runs = []

    def start(mission: str) -> _FakeRun:
        runs.append(_FakeRun(mission))
        return runs[-1]

    yield start
    for run in runs:
        run.close()


def test_monitor_once_json_over_zenoh_shows_three_agents_and_records_them(
        fake_run, capsys, tmp_path):
    from gfmav.cli import main

    run = fake_run("mon_it")
    net = tmp_path / "net.mcap"
    t0 = time.monotonic()
    code = main(["monitor", "--zenoh-connect", run.endpoint, "--mission", "mon_it", "--once",
                 "--json", "--timeout", "20", "--record", str(net)])
    elapsed = time.monotonic() - t0
    out = capsys.readouterr().out
    assert code == 0
    assert elapsed < 15.0  # stopped early, once every present agent had sent telemetry
    snap = json.loads(out)
    assert snap["mission"] == "mon_it" and snap["malformed"] == 1
    agents = snap["agents"]
    assert list(agents) == ["L1", "f1", "f2"]
    assert all(r["status"] == "live" and not r["silent"] for r in agents.values())
    assert agents["L1"]["role"] == "leader" and agents["L1"]["leader_observer_error"] is None
    assert agents["f1"]["safety_events"] == 2 and agents["f2"]["tracking_error_m"] == 0.5
    assert agents["f2"]["y"] == [3.0, 4.0] and agents["f1"]["mode"] == "OFFBOARD"
    assert agents["f1"]["neighbour_age_max_s"] == pytest.approx(0.11)
    group = snap["groups"]["g"]
    assert group["followers"] == 2
    assert group["min_distance"] == pytest.approx(5.0) == group["max_distance"]
    assert group["lambda2"] == pytest.approx(2.0)  # two nodes, one link of weight 1
    assert snap["limits"] == {"D_CA_min": None, "D_CM_max": None}

    with open(net, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        messages = [(c.topic, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert {"/gfmav/net/meta", "/gfmav/net/presence", "/gfmav/net/malformed",
            "/gfmav/net/telemetry/f1", "/gfmav/net/state/L1"} <= topics
    assert messages[0][0] == "/gfmav/net/meta" and messages[0][1]["format"] == "gfmav.net"
    tele = [m for t, m in messages if t == "/gfmav/net/telemetry/f2"]
    assert tele and tele[-1]["y"] == [3.0, 4.0] and tele[-1]["tracking_error_m"] == 0.5
    assert [m["key"] for t, m in messages if t == "/gfmav/net/malformed"] == \
        ["gfmav/mon_it/f9/telemetry"]


def test_monitor_after_a_mission_shows_the_roster_silent(capsys):
    from gfmav.cli import main

    code = main(["monitor", "--zenoh-connect", _endpoint(), "--mission", str(DEFAULT_MISSION),
                 "--once", "--json", "--timeout", "0.3"])
    snap = json.loads(capsys.readouterr().out)
    assert code == 0 and len(snap["agents"]) == 9 and snap["malformed"] == 0
    assert all(r["silent"] and r["age_s"] is None for r in snap["agents"].values())
    assert snap["groups"]["1"]["followers"] == 4 and snap["groups"]["1"]["lambda2"] is None


def test_monitor_once_without_json_prints_the_dashboard(capsys):
    from gfmav.cli import main

    assert main(["monitor", "--zenoh-connect", _endpoint(), "--mission", "nobody",
                 "--once", "--timeout", "0"]) == 0
    assert "waiting for agents" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--zenoh-connect", "tcp/nowhere"], "Zenoh endpoint 'tcp/nowhere'"),
    (["--mission", "missing/plan.toml"], "no such mission file"),
    (["--refresh-hz", "0"], "--refresh-hz must be > 0"),
    (["--record", "/nonexistent-dir/x.mcap"], "cannot write the recording"),
])
def test_bad_arguments_are_one_line_errors(argv, message, capsys, tmp_path):
    from gfmav.cli import main

    record = tmp_path / "net.mcap"
    assert main(["monitor", "--once", "--timeout", "0", "--record", str(record), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    if "--record" not in argv:
        assert not record.exists()  # no empty recording left behind

