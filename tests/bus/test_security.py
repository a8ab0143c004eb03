"""Mission keys and the TLS bus: real Zenoh sessions on loopback (a router with mutual TLS and
access control, agents as its clients), multicast scouting off; and ``gfmav keys``."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
import threading

import pytest

from gfmav.bus.keys import presence_key, ready_key, state_key
from gfmav.bus.security import MONITOR, SUPERVISOR, MissionKeyError, access_control, load_keys, write_mission_keys
from gfmav.bus.session import open_session
from gfmav.errors import LinkError
from tests.bus.conftest import free_port, wait_until

pytestmark = [pytest.mark.timeout(60)]

MISSION = "sec"
AGENTS = ("A", "B")


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    folder = tmp_path_factory.mktemp("keys")
    write_mission_keys(MISSION, AGENTS, folder, force=True)
    return load_keys(folder, MISSION)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    """Keys for the same mission and agent ids from another CA."""
    folder = tmp_path_factory.mktemp("foreign")
    write_mission_keys(MISSION, AGENTS, folder, force=True)
    return load_keys(folder, MISSION)


@pytest.fixture(scope="module")
def router(keys):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    session = open_session(listen=[endpoint], mode="router", tls=keys.identity(SUPERVISOR),
                           access_control=access_control(MISSION, AGENTS))
    yield endpoint
    session.close()


@pytest.fixture
def member(keys, router):
    """Open client sessions as mission identities, closed at the end of the test."""
    opened = []

    def open_as(name: str):
        session = open_session(connect=[router], mode="client", tls=keys.identity(name))
        opened.append(session)
        return session

    yield open_as
    for s in opened:
        s.close()


class Inbox:
    """What a subscriber received, (key, payload) in order; the callback only appends."""

    def __init__(self, session, key_expr: str) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(key_expr, self._hand_over)

    def _hand_over(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, p in self.items]


def _put_until_seen(publisher, key: str, inboxes, payload: bytes, what: str) -> None:
    """Put `payload` on `key` until every inbox has it (a new subscription takes a moment to
    reach the publisher through the router)."""
    inboxes = inboxes if isinstance(inboxes, list) else [inboxes]

    def seen():
        if all(payload in i.payloads() for i in inboxes):
            return True
        publisher.put(key, payload)
        return False

    wait_until(seen, timeout_s=5.0, what=what)


def test_two_agent_identities_exchange_states(member):
    a, b = member("A"), member("B")
    at_a = Inbox(a, state_key(MISSION, "B"))
    at_b = Inbox(b, state_key(MISSION, "A"))
    _put_until_seen(a, state_key(MISSION, "A"), at_b, b"state of A", "A's state at B")
    _put_until_seen(b, state_key(MISSION, "B"), at_a, b"state of B", "B's state at A")


def test_agent_cannot_put_on_another_agents_keys(member):
    a, b, mon = member("A"), member("B"), member(MONITOR)
    at_b = Inbox(b, f"gfmav/{MISSION}/**")
    at_mon = Inbox(mon, f"gfmav/{MISSION}/**")
    _put_until_seen(a, state_key(MISSION, "A"), [at_b, at_mon], b"warm-up",
                    "A's own state at B and the monitor")
    # the forgeries go first on the same link: once the marker behind them is delivered,
    # they would have been too
    for key in (state_key(MISSION, "B"), ready_key(MISSION, "B"), "gfmav/other/B/state"):
        a.put(key, b"forged")
    a.delete(state_key(MISSION, "B"))
    a.put(state_key(MISSION, "A"), b"marker")
    wait_until(lambda: b"marker" in at_b.payloads() and b"marker" in at_mon.payloads(),
               what="the marker behind the forgeries")
    assert [k for k, p in at_b.items if k != state_key(MISSION, "A")] == []
    assert b"forged" not in at_mon.payloads()


def test_agent_cannot_announce_another_agents_presence(member):
    a, mon = member("A"), member(MONITOR)
    seen: list[str] = []
    lock = threading.Lock()

    def hand_over(sample):
        with lock:
            seen.append(str(sample.key_expr))

    watcher = mon.liveliness().declare_subscriber(f"gfmav/{MISSION}/*/presence", hand_over,
                                                  history=True)
    forged = a.liveliness().declare_token(presence_key(MISSION, "B"))
    own = a.liveliness().declare_token(presence_key(MISSION, "A"))
    wait_until(lambda: presence_key(MISSION, "A") in seen, what="A's own presence")
    with lock:
        assert presence_key(MISSION, "B") not in seen
    forged.undeclare()
    own.undeclare()
    watcher.undeclare()


def test_monitor_identity_reads_but_cannot_put(member, keys, router):
    a, b = member("A"), member("B")
    # as gfmav monitor --zenoh-config DIR/monitor.json5 --zenoh-mode client opens it
    with open_session(connect=[router], config_file=keys.folder / "monitor.json5",
                      mode="client") as mon:
        at_b = Inbox(b, f"gfmav/{MISSION}/**")
        at_mon = Inbox(mon, f"gfmav/{MISSION}/**")
        _put_until_seen(a, state_key(MISSION, "A"), [at_b, at_mon], b"warm-up",
                        "A's state at B and the monitor")
        for key in (state_key(MISSION, "A"), ready_key(MISSION, "A"),
                    f"gfmav/{MISSION}/{MONITOR}/state"):
            mon.put(key, b"from the monitor")
        # a liveliness query behind the puts on the monitor's link: once the router answered
        # it, it had dealt with the puts, and a marker put after that reaches B behind
        # anything the router forwarded of them
        for _ in mon.liveliness().get(f"gfmav/{MISSION}/*/presence"):
            pass
        a.put(state_key(MISSION, "A"), b"marker")
        wait_until(lambda: b"marker" in at_b.payloads(), what="the marker at B")
        assert b"from the monitor" not in at_b.payloads()


def test_client_without_certificate_cannot_open_a_session(router, keys, tmp_path):
    # it trusts the mission CA (so the server side checks out) but presents no certificate
    config = tmp_path / "nocert.json5"
    config.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(keys.folder / "ca.crt")}}}}))
    with pytest.raises(LinkError, match="cannot open a Zenoh session"):
        open_session(connect=[router], mode="client", config_file=config)
    plain = "tcp/" + router.removeprefix("tls/")
    with pytest.raises(LinkError, match="cannot open a Zenoh session"):
        open_session(connect=[plain], mode="client")


def test_certificate_of_another_ca_cannot_open_a_session(router, foreign):
    with pytest.raises(LinkError, match="cannot open a Zenoh session"):
        open_session(connect=[router], mode="client", tls=foreign.identity("A"))


def test_tls_identity_refuses_plain_endpoints(keys):
    with pytest.raises(LinkError, match="must be tls/"):
        open_session(connect=[f"tcp/127.0.0.1:{free_port()}"], tls=keys.identity("A"))


def test_access_control_gives_each_agent_only_its_own_keys():
    acl = access_control(MISSION, AGENTS)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    rules = {r["id"]: r for r in acl["rules"]}
    by_subject: dict[str, set] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            by_subject.setdefault(subject, set()).update(policy["rules"])
    puts = {s: sorted(k for r in ids for k in rules[r]["key_exprs"]
                      if "put" in rules[r]["messages"] and "ingress" in rules[r]["flows"])
            for s, ids in by_subject.items()}
    assert puts["cn:A"] == sorted(["gfmav/sec/A/state", "gfmav/sec/A/telemetry",
                                   "gfmav/sec/A/ready"])
    assert puts[f"cn:{MONITOR}"] == []
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {
        "cn:A": ["A"], "cn:B": ["B"], f"cn:{MONITOR}": [MONITOR]}


# ---- the key folder


def test_keys_are_private_and_never_silently_overwritten(tmp_path):
    written = write_mission_keys(MISSION, AGENTS, tmp_path / "k")
    for path in written:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o600 if path.suffix == ".key" else 0o644), path
    before = (tmp_path / "k" / "A.key").read_bytes()
    with pytest.raises(MissionKeyError, match=r"ca\.crt: exists"):
        write_mission_keys(MISSION, AGENTS, tmp_path / "k")
    assert (tmp_path / "k" / "A.key").read_bytes() == before
    write_mission_keys(MISSION, AGENTS, tmp_path / "k", force=True)
    assert (tmp_path / "k" / "A.key").read_bytes() != before
    assert stat.S_IMODE((tmp_path / "k" / "A.key").stat().st_mode) == 0o600


def test_certificate_for_the_wrong_agent_is_refused_naming_the_file(keys, tmp_path):
    folder = tmp_path / "k"
    shutil.copytree(keys.folder, folder)
    for ext in (".crt", ".key"):
        shutil.copy2(folder / f"B{ext}", folder / f"A{ext}")
    with pytest.raises(MissionKeyError, match=r"A\.crt: certificate is for B, not 'A'"):
        load_keys(folder).identity("A")


def test_expired_certificate_is_refused_naming_the_file(tmp_path):
    then = dt.datetime.now(dt.UTC) - dt.timedelta(days=40)
    write_mission_keys(MISSION, AGENTS, tmp_path, days=30, now=then)
    with pytest.raises(MissionKeyError, match=r"ca\.crt: certificate expired on"):
        load_keys(tmp_path).identity("A")


def test_other_ca_key_readable_or_foreign_files_are_refused(keys, foreign, tmp_path):
    folder = tmp_path / "k"
    shutil.copytree(keys.folder, folder)
    shutil.copy2(foreign.folder / "A.crt", folder / "A.crt")
    with pytest.raises(MissionKeyError, match=r"A\.crt: not signed by the mission CA"):
        load_keys(folder).identity("A")
    shutil.copy2(keys.folder / "A.crt", folder / "A.crt")
    shutil.copy2(foreign.folder / "A.key", folder / "A.key")
    with pytest.raises(MissionKeyError, match=r"A\.key: private key does not match"):
        load_keys(folder).identity("A")
    (folder / "B.key").chmod(0o644)
    with pytest.raises(MissionKeyError, match=r"B\.key: private key readable by others"):
        load_keys(folder).identity("B")
    with pytest.raises(MissionKeyError, match="keys are for mission 'sec', not 'other'"):
        load_keys(folder, "other")
    with pytest.raises(MissionKeyError, match="no such key folder"):
        load_keys(tmp_path / "nowhere")


def test_gfmav_keys_writes_a_folder_and_bad_input_is_one_line(tmp_path, capsys, mission):
    from gfmav.cli import main

    out = tmp_path / "keys"
    assert main(["keys", "--out", str(out), "--days", "2"]) == 0
    k = load_keys(out, mission.name)
    assert set(k.agents) == {a.id for a in mission.agents}
    assert k.identity(mission.agents[0].id).not_after < dt.datetime.now(dt.UTC) + dt.timedelta(days=2)
    capsys.readouterr()
    assert main(["keys", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ca.crt: exists" in err[0]
    (out / f"{mission.agents[0].id}.crt").unlink()
    for argv in (["run", "--zenoh-tls", str(out)],
                 ["agent", mission.path, "--id", mission.agents[0].id, "--zenoh-tls", str(out),
                  "--zenoh-connect", "tls/127.0.0.1:7447"],
                 ["agent", mission.path, "--id", mission.agents[1].id, "--zenoh-connect",
                  "tls/127.0.0.1:7447", "--zenoh-tls", str(tmp_path / "nowhere")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gfmav: error: ") and "Traceback" not in err[0]
        assert str(out) in err[0] or "nowhere" in err[0], err


def test_monitor_connects_with_its_identity_and_plain_is_refused(router, keys, member, capsys):
    """`gfmav monitor --secure DIR` reaches the TLS router as the monitor identity and sees an
    agent's telemetry; the same command without the key folder sees nothing."""
    from gfmav.bus.telemetry import TelemetryPublisher
    from gfmav.cli import main
    from tests.bus.test_telemetry import _telemetry as sample_telemetry

    agent = member("A")
    pub = TelemetryPublisher(agent, MISSION, "A")
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            pub.publish(sample_telemetry("A"))
            stop.wait(0.1)
    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        argv = ["monitor", "--mission", MISSION, "--zenoh-connect", router.replace("tls/", "tcp/"),
                "--once", "--json", "--timeout", "5"]
        assert main(argv + ["--secure", str(keys.folder)]) == 0
        snap = json.loads(capsys.readouterr().out)
        assert "A" in snap["agents"]
        # a plain peer session cannot join the TLS router: it sees nothing
        code = main(argv)
        out = capsys.readouterr().out
        assert code != 0 or json.loads(out)["agents"] == {}
    finally:
        stop.set()
        t.join()
