"""``gfmav monitor``: a live dashboard of a running mission, fed by its Zenoh traffic.

The monitor subscribes to ``gfmav/<mission>/*/telemetry``, ``gfmav/<mission>/*/state`` and
the agents' liveliness tokens (``gfmav/<mission>/*/presence``), over a Zenoh session that
connects to ``tcp/127.0.0.1:7447`` by default, where ``gfmav run`` listens (multicast
scouting off). It can be started before, during or after a mission: before, it shows
"waiting for agents"; an agent whose telemetry stops for more than :data:`SILENT_AFTER_S`,
or whose presence token is withdrawn, stays on screen as SILENT with its age. Malformed
payloads are counted and shown.

Command line
------------
``gfmav monitor [--mission NAME_OR_FILE] [--zenoh-connect EP ...] [--zenoh-mode peer|client]
[--zenoh-config FILE] [--once] [--json] [--timeout S] [--record FILE] [--refresh-hz HZ]``

``--mission`` is a mission name (default ``atmospheric_monitoring``) or a mission file
(``*.toml``, or any path that names a file). From a file come the roster (shown even before
an agent is heard), group membership, the safe band ``[D_CA_min, D_CM_max]`` and the
communication topology. With a name only, roles and groups come from telemetry, the band
from the default mission if the names match (else none), and every in-range follower pair
of a group counts as a link.

``--once`` waits up to ``--timeout`` s (default 3) for data, then prints one snapshot and
exits 0; it stops early once every agent it knows of has sent telemetry and no new agent
has appeared for :data:`SETTLE_S`. With ``--json`` the snapshot is one JSON object; without
``--once``, ``--json`` prints one object per refresh (JSON lines) instead of the dashboard.

Snapshot (``--json``)
---------------------
::

    {"mission": str,
     "limits": {"D_CA_min": float|null, "D_CM_max": float|null},
     "agents": {id: {"role", "group", "status" ("live"|"waiting"|"silent"), "silent",
                     "age_s", "mode", "armed", "degraded", "heartbeat_age_s",
                     "neighbour_age_max_s", "loop_rate_hz", "tracking_error_m",
                     "leader_observer_error", "state_observer_error",
                     "nearest_distance_m", "safety_events", "alt_m", "warning", "y"}},
     "groups": {g: {"followers": int, "live_followers": int, "min_distance": float|null,
                    "max_distance": float|null, "lambda2": float|null}},
     "malformed": int}

``age_s`` is the time since the agent's latest telemetry arrived (null if never), the
telemetry fields are those of its latest valid :class:`~gfmav.bus.payload.TelemetryMsg`
(null before the first), ``y`` is its latest position from state or telemetry, whichever
arrived last. ``waiting`` is an agent that is present (token, or state) but has sent no
telemetry yet, e.g. while it arms and waits at the start barrier; a roster agent never heard
from is ``silent`` with ``age_s`` null. Per group, over its followers: min and max pairwise
distance among the live ones, and the algebraic connectivity λ2 (second-smallest
eigenvalue of the Laplacian) of the in-range communication graph, whose nodes are all the
group's followers and whose edges are the group's topology edges (weights symmetrised,
``(a_ij + a_ji) / 2``; weight 1 between every pair without a mission file) with both ends
live and at most ``D_CM_max`` apart. A silent follower is an isolated node, so λ2 = 0 says
the group's graph is disconnected. λ2 is null with fewer than two followers or none live.

Recording (``--record FILE``)
-----------------------------
An MCAP file of what arrived from the network, readable by any MCAP tool (Foxglove,
PlotJuggler); it is not a ``gfmav.run`` recording, so ``gfmav report`` refuses it. Every
channel has ``message_encoding = "json"`` and a ``jsonschema`` schema; the header's library
starts with ``gfmav-monitor/``. ``log_time`` is the arrival time (unix ns, monitor's clock);
``publish_time`` is the sender's ``wall_s`` where a message carries one, else the arrival.
Chunks are closed every :data:`FLUSH_PERIOD_S` s, so a killed monitor leaves a file whose
complete chunks can be read.

===============================  =====================  ========================================
channel                          schema                 message
===============================  =====================  ========================================
``/gfmav/net/meta``              ``gfmav.NetMeta``      first, once: ``format`` ``"gfmav.net"``,
                                                        ``version`` 1, ``mission``,
                                                        ``mission_file``, ``connect``,
                                                        ``started_wall_s``, ``roster``
                                                        (id → role, group), ``D_CA_min_m``,
                                                        ``D_CM_max_m``
``/gfmav/net/telemetry/<id>``    ``gfmav.NetTelemetry`` each valid telemetry message: the fields
                                                        of ``TelemetryMsg``
``/gfmav/net/state/<id>``        ``gfmav.NetState``     each valid state message: the fields of
                                                        ``StateMsg`` (``vel``, ``eta`` null when
                                                        not sent)
``/gfmav/net/presence``          ``gfmav.NetPresence``  each token change: ``agent``, ``alive``
``/gfmav/net/malformed``         ``gfmav.NetMalformed`` each refused payload: ``key``,
                                                        ``reason``, ``size``, ``head_hex``
                                                        (first 32 bytes)
===============================  =====================  ========================================
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from gfmav.errors import ConfigError, GfmavError
from gfmav.monitor_record import (
    FLUSH_PERIOD_S,
    NET_SCHEMAS,
    TOPIC_NET_MALFORMED,
    TOPIC_NET_META,
    TOPIC_NET_PRESENCE,
    TOPIC_NET_STATE,
    TOPIC_NET_TELEMETRY,
    NetRecorder,
)
from gfmav.monitor_render import render
from gfmav.monitor_snapshot import (
    DEFAULT_MISSION,
    SILENT_AFTER_S,
    AgentEntry,
    MissionInfo,
    algebraic_connectivity,
    mission_info,
    snapshot,
)

__all__ = [
    "DEFAULT_CONNECT",
    "SILENT_AFTER_S",
    "SETTLE_S",
    "FLUSH_PERIOD_S",
    "AgentEntry",
    "MissionInfo",
    "mission_info",
    "algebraic_connectivity",
    "snapshot",
    "render",
    "NET_SCHEMAS",
    "NetRecorder",
    "add_subcommands",
    "DEFAULT_MISSION",
    "TOPIC_NET_META",
    "TOPIC_NET_TELEMETRY",
    "TOPIC_NET_STATE",
    "TOPIC_NET_PRESENCE",
    "TOPIC_NET_MALFORMED",
]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where ``gfmav run`` listens (``gfmav.runtime.supervisor.DEFAULT_ZENOH_LISTEN``)."""

SETTLE_S = 0.5
"""``--once`` stops early only after this long without a new agent, in s."""

_INBOX_MAX = 200_000  # samples between two drains; minutes of a large mission's traffic


# --------------------------------------------------------------------------- the live side


class _Inbox:
    """Zenoh subscribers of one mission; the callbacks only queue what arrives."""

    def __init__(self, session, mission: str, clock: Callable[[], float]) -> None:
        import zenoh

        from gfmav.bus.keys import all_presence_key, all_state_key, all_telemetry_key

        self._put_kind = zenoh.SampleKind.PUT
        self._clock = clock
        # Bounded, so a stalled terminal cannot exhaust memory: the oldest samples go first.
        self._queue: deque[tuple[str, str, bytes, float]] = deque(maxlen=_INBOX_MAX)
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(all_telemetry_key(mission),
                                       lambda s: self._hand_over("telemetry", s)),
            session.declare_subscriber(all_state_key(mission),
                                       lambda s: self._hand_over("state", s)),
            session.liveliness().declare_subscriber(
                all_presence_key(mission), lambda s: self._hand_over("presence", s),
                history=True),
        ]

    def _hand_over(self, topic: str, sample) -> None:
        # Runs on Zenoh's thread. A DELETE on a liveliness key is a withdrawn token.
        put = sample.kind == self._put_kind
        data = sample.payload.to_bytes() if topic != "presence" else (b"1" if put else b"")
        if topic != "presence" and not put:
            return
        with self._lock:
            self._queue.append((topic, str(sample.key_expr), data, self._clock()))

    def drain(self) -> list[tuple[str, str, bytes, float]]:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self._subscribers = []


class _Monitor:
    """Decodes what the inbox received into :class:`AgentEntry` values (and records it)."""

    def __init__(self, info: MissionInfo, inbox: _Inbox, recorder: NetRecorder | None,
                 clock: Callable[[], float], wall_offset_s: float) -> None:
        self.info = info
        self.entries: dict[str, AgentEntry] = {}
        self.malformed = 0
        self.last_new_s = clock()
        self._inbox = inbox
        self._recorder = recorder
        self._clock = clock
        self._wall = wall_offset_s

    def pump(self) -> None:
        from gfmav.bus.keys import parse_key
        from gfmav.bus.payload import PayloadError, StateMsg, TelemetryMsg, decode

        expected = {"telemetry": TelemetryMsg, "state": StateMsg}
        rec = self._recorder
        for topic, key, data, t in self._inbox.drain():
            try:
                mission, agent, _ = parse_key(key)
            except ConfigError:
                continue  # the wildcards match only gfmav keys; a name may still be bad
            if mission != self.info.name:
                continue
            if topic == "presence":
                self._update(agent, t, present=bool(data))
                if rec:
                    rec.presence(agent, bool(data), t + self._wall)
                continue
            try:
                msg = decode(data)
                if not isinstance(msg, expected[topic]):
                    raise PayloadError(f"a {type(msg).__name__} on a {topic} key")
                if msg.agent != agent:
                    raise PayloadError(f"{topic} of {msg.agent!r} on the key of {agent!r}")
            except PayloadError as exc:
                self.malformed += 1
                if rec:
                    rec.malformed(key, str(exc), data, t + self._wall)
                continue
            if topic == "telemetry":
                self._update(agent, t, telemetry=msg, telemetry_s=t)
                if rec:
                    rec.telemetry(msg, t + self._wall)
            else:
                self._update(agent, t, state=msg, state_s=t)
                if rec:
                    rec.state(msg, t + self._wall)
        if rec:
            rec.tick()

    def _update(self, agent: str, t: float, **changes: Any) -> None:
        old = self.entries.get(agent)
        if old is None:
            self.last_new_s = t
            old = AgentEntry()
        self.entries[agent] = replace(old, **changes)

    def snapshot(self) -> dict:
        return snapshot(self.entries, self.info, self._clock(), self.malformed)

    def settled(self) -> bool:
        """Every agent known (roster, token, traffic) has sent telemetry, none new of late."""
        known = set(self.entries) | set(self.info.roles)
        if not known or self._clock() - self.last_new_s < SETTLE_S:
            return False
        return all(a in self.entries and self.entries[a].telemetry is not None for a in known)


def _positive(value: float, flag: str, allow_zero: bool = False) -> float:
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise GfmavError(f"{flag} must be {'>= 0' if allow_zero else '> 0'}, got {value:g}")
    return value


def cmd_monitor(args) -> int:
    """Run ``gfmav monitor`` (see the module docstring)."""
    from gfmav.bus.session import open_session

    info = mission_info(args.mission)
    refresh_hz = _positive(args.refresh_hz, "--refresh-hz")
    timeout_s = _positive(args.timeout, "--timeout", allow_zero=True)
    connect = list(args.zenoh_connect) or [DEFAULT_CONNECT]
    secure = {}
    folder = args.secure
    if folder is None:
        # as gfmav run finds its keys: gfmav keys output beside the mission file
        from gfmav.bus.security import keys_beside

        beside = keys_beside(args.mission if args.mission and args.mission.endswith(".toml")
                             else None, info.name)
        folder = str(beside) if beside.is_dir() else None
    if folder is not None:
        # the read-only monitor identity of the mission's key folder, through its router
        from gfmav.bus.security import MONITOR, load_keys

        secure = {"tls": load_keys(folder, info.name).identity(MONITOR)}
        connect = [e.replace("tcp/", "tls/", 1) if e.startswith("tcp/") else e for e in connect]
    clock = time.monotonic
    # The session first: a bad endpoint must not leave an empty recording behind.
    with open_session(connect, (), args.zenoh_config,
                      mode="client" if secure else args.zenoh_mode, **secure) as session:
        recorder = NetRecorder(args.record, info, connect) if args.record else None
        try:
            inbox = _Inbox(session, info.name, clock)
            try:
                mon = _Monitor(info, inbox, recorder, clock, time.time() - clock())
                note = f"recording {args.record}" if args.record else None
                if args.once:
                    _once(mon, timeout_s, args.json, note)
                else:
                    _watch(mon, refresh_hz, args.json, note)
            finally:
                inbox.close()
        finally:
            if recorder is not None:
                recorder.close()
    return 0


def _once(mon: _Monitor, timeout_s: float, as_json: bool, note: str | None) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        mon.pump()
        if mon.settled() or time.monotonic() >= deadline:
            break
        time.sleep(0.02)
    snap = mon.snapshot()
    if as_json:
        print(json.dumps(snap), flush=True)
    else:
        from rich.console import Console

        Console().print(render(snap, note))


def _watch(mon: _Monitor, refresh_hz: float, as_json: bool, note: str | None) -> None:
    from rich.console import Console
    from rich.live import Live

    period = 1.0 / refresh_hz
    try:
        if as_json:
            while True:
                mon.pump()
                print(json.dumps(mon.snapshot()), flush=True)
                time.sleep(period)
        mon.pump()
        with Live(render(mon.snapshot(), note), console=Console(), auto_refresh=False) as live:
            while True:
                time.sleep(period)
                mon.pump()
                live.update(render(mon.snapshot(), note), refresh=True)
    except KeyboardInterrupt:
        pass  # the normal way to leave the monitor


def add_subcommands(sub) -> None:
    """Register ``gfmav monitor`` on the CLI's subparsers."""
    s = sub.add_parser("monitor", help="live dashboard of a running mission (Zenoh telemetry)")
    s.add_argument("--mission", metavar="NAME_OR_FILE", default=None,
                   help=f"mission name or mission file (default: {DEFAULT_MISSION})")
    s.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT})")
    s.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="Zenoh mode (client: through a zenohd router)")
    s.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    s.add_argument("--secure", metavar="DIR",
                   help="key folder of gfmav keys: connect over mutual TLS as the mission's "
                        "read-only monitor identity (tcp/ endpoints become tls/; default: the "
                        "folder beside the mission file, as gfmav run finds it, else plain)")
    s.add_argument("--once", action="store_true", help="print one snapshot and exit")
    s.add_argument("--json", action="store_true", help="JSON snapshots instead of the dashboard")
    s.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="with --once: longest wait for data, s (default 3)")
    s.add_argument("--record", metavar="FILE", help="record the received traffic as MCAP")
    s.add_argument("--refresh-hz", type=float, default=4.0, metavar="HZ",
                   help="dashboard refresh rate (default 4)")
    s.set_defaults(func=cmd_monitor)
