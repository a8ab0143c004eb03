"""One agent of a mission as its own process: a follower running law (21) (or a leader flying
its reference) against one vehicle over MAVLink, with its neighbours over Zenoh.

Sequence: heartbeat (expected system id and autopilot) → telemetry streams requested →
ready (position estimate, arming accepted; the autopilot's refusals shown) → armed → take
off to the group altitude → hold setpoints streaming → start barrier over Zenoh (every agent
agrees on the start epoch) → external mode (OFFBOARD/GUIDED) confirmed from the heartbeat →
the mission's ticks → HOLD/LOITER (or land) at the end, on Ctrl-C or SIGTERM.

Each tick (default 50 Hz): the latest vehicle sample propagated to the tick time is ``y_i``;
the neighbours' latest state (stale ones, older than ``max_neighbour_age_s``, left out and
reported) feeds the observers; :class:`gfmav.core.sampled.SampledFollower` gives the
command; it is sent as the profile's setpoint kind; the own state goes out for the
neighbours, telemetry for the monitor, and a line to the agent's log.

Two clocks (:attr:`AgentOptions.clock`): ``wall`` ticks on this computer's clock at
staggered phases (real vehicles); ``vehicle`` ticks on each sample stamped at a tick time
and stamps its command with that time, so that a lockstep stub (``gfmav stub --lockstep``)
waits for it — the simulation then does not depend on how busy the computer is.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import math
import signal
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson

from gfmav.bus.barrier import BarrierError, StartBarrier
from gfmav.bus.neighbours import NeighbourTable, StatePublisher
from gfmav.bus.payload import StateMsg, TelemetryMsg
from gfmav.bus.plausibility import for_mission as plausibility_for
from gfmav.bus.presence import declare_presence
from gfmav.bus.session import open_session
from gfmav.bus.telemetry import TelemetryPublisher
from gfmav.core.barrier import BarrierPlan
from gfmav.core.design import Design, design, design_tracker
from gfmav.core.dynamics import LinearPropagator, state_from_output
from gfmav.core.memo import IdentityMemo
from gfmav.core.potential import pair_indices
from gfmav.core.sampled import Peer, SampledFollower, SampledLeader, TickInput, tick_many
from gfmav.errors import ConfigError, GfmavError, LinkError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint
from gfmav.mission import Agent as AgentSpec
from gfmav.mission import Mission
from gfmav.runtime.autopilot import strategy_for
from gfmav.runtime.follow import FollowMonitor
from gfmav.runtime.preflight import PHASES, Verdict, VerdictFollower
from gfmav.runtime.priority import raise_priority
from gfmav.runtime.vehicle import HEARTBEAT_TIMEOUT_S, VehicleClient
from gfmav.runtime.vehicle_params import read_and_check
from gfmav.sampled_sim import bound_for, follower_barrier

__all__ = ["AgentOptions", "AgentProcess", "default_mavlink_url", "SAMPLE_STALE_S"]

SAMPLE_STALE_S = 0.5
"""Vehicle telemetry older than this makes the agent degraded."""
FREE_RUNNING_HOLD_S = 0.2
"""On the wall clock a command may be held this long (a stalled host): the barrier is
predicted over it. The offline twin with a 160 ms stall at the worst moment of the default
mission leaves the band with one period's horizon and holds with 0.2 s
(``tests/core/test_sampled.py``); the nominal tracking error is unchanged."""
PRESTART_SILENCE_S = 10.0
"""On the vehicle's clock, no telemetry this long before the start is an error."""
CLOCK_SPREAD_S = 2.0
"""On the vehicles' clock, a start this much later than this agent proposed means the
vehicles' clocks differ (the barrier's wait is far shorter)."""
HOLD_STAMP_AHEAD_S = 0.5
"""Without ``AgentOptions.engage_early``, a hold setpoint is stamped with the start when that
is this close (the stub accepts stamps within 1 s behind its clock); with it, from the
agreement on."""
TELEMETRY_EVERY = 5
HEARTBEAT_LOST_S = 10.0
"""With fresh telemetry, a vehicle is lost only after this long without a heartbeat: ten
lost in a row at 1 Hz, one in 10 million on a link losing 20 % (about 1 in 3,000 an hour).
At 5 s (five in a row, one in 3,125) the 20 % loss fault test, about 100 heartbeats of nine
agents, would take a vehicle for lost about once in 30 runs (its CI run did); fresh
telemetry already says the link is up, and a heartbeat only adds its mode."""
NEIGHBOUR_WAIT_S = 4.0
"""On the vehicles' clock, the longest a tick waits for a neighbour's previous state (real s).
A lockstep clock waits for this tick's setpoint meanwhile, so the wait costs real time only;
shorter than the stub's gate (5 s), so that a neighbour that stopped does not get this
agent's own vehicle released. A clock that does not wait (SITL faster than real time) ends
the wait with its next sample. At 10 ms a loaded host (a SITL tier beside the lockstep one)
left neighbours 100-150 ms old at the 99th percentile, two and three ticks where the twin
has one, and a crossing run 0.73 m from its twin; at 0.3 s an overloaded one still did now
and then, and at 2 s a CI run starved by its SITL tier once. A neighbour waited for in vain
is not waited for again until a newer state of it comes: a neighbour that stops costs one
wait."""
STALLED_CLOCK_S = 20.0
EXPLAINED_S = 5.0
"""A vehicle that leaves the external mode, or is disarmed, within this long (real s) of its
agent's last interruption (the vehicle lost or restarted, the setpoints paused longer than
:data:`SETPOINT_PAUSE_S`) left it for that reason: the autopilot's setpoint-loss failsafe
(PX4 ``COM_OF_LOSS_T``, a restarted ArduCopter), and the agent takes it back. Otherwise
somebody else changed it (a pilot, a ground station, the autopilot's battery or geofence
failsafe): an operator override, which the agent does not fight."""
SETPOINT_PAUSE_S = 0.5
"""A gap between two setpoints longer than this is an interruption (PX4's ``COM_OF_LOSS_T``
is 1 s by default: half of it, so that an override is never taken for a failsafe)."""
REAL_TIME_MIN = 0.9
"""On the wall clock, a vehicle whose clock runs slower than this against ours (over
:class:`~gfmav.runtime.vehicle.ClockRate`'s window) is reported behind real time: a
simulated autopilot its host starves answers every command late, which no delay the
profile was identified with allows for."""
"""On the vehicles' clock, the run ends once the mission's clock (the vehicle's, or with it
silent the neighbours') has not moved for this long (real s). A lockstep clock may run far
slower than real time (it waits for the slowest controller and for lost datagrams), but it
never stands still longer than the stub's gate timeout (5 s) while anybody flies."""
RELEASE_TIMEOUT_S = 8.0
"""The longest the end of a run waits for the vehicle to take ``--on-exit``'s mode (real s)."""
RESEND_S = 0.02
"""On the vehicle's clock, the last setpoint is repeated this often (real s) while the
vehicle's next sample is awaited: a lost setpoint would hold a lockstep clock."""
"""Telemetry goes out every 5th tick (10 Hz at 50 Hz)."""


def default_mavlink_url(agent: AgentSpec) -> str:
    """The PX4-SITL port layout of the stub: instance i streams to udp 14540+i
    (ArduPilot profiles: 14550+10 i)."""
    if agent.vehicle.autopilot == "ardupilot":
        return f"udpin:127.0.0.1:{14550 + 10 * agent.instance}"
    return f"udpin:127.0.0.1:{14540 + agent.instance}"


def _tls_session(mission: str, agent_id: str, folder) -> dict:
    """Extra :func:`gfmav.bus.session.open_session` arguments for ``--zenoh-tls``: the
    agent's checked identity and client mode (every message passes the router's access
    control); none without a key folder."""
    if folder is None:
        return {}
    from gfmav.bus.security import load_keys

    return {"tls": load_keys(folder, mission).identity(agent_id), "mode": "client"}


@dataclass
class AgentOptions:
    mavlink_url: str | None = None
    system_id: int | None = None
    """Expected system id (default: instance + 1)."""
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    zenoh_tls: str | Path | None = None
    """A key folder of ``gfmav keys``: connect over mutual TLS as this agent's identity, as a
    client of the mission router (whose access control lets it put on its own keys only)."""
    safety: bool = True
    on_exit: str = "hold"
    """``hold`` (hover where it is), ``brake``, ``land`` or ``rtl``
    (:meth:`gfmav.runtime.autopilot.Autopilot.release`)."""
    log_path: Path | None = None
    """JSON lines, one per tick."""
    t_end: float | None = None
    max_neighbour_age_s: float = 0.5
    start_timeout_s: float = 180.0
    preflight: bool = False
    """Wait for the supervisor's pre-flight verdict before the start barrier
    (:mod:`gfmav.runtime.preflight`); refused, exit 2 with its line."""
    barrier_lead_s: float = 3.0
    lead_s: float | None = None
    """Actuation latency the law compensates (default: measured, :meth:`AgentProcess._lead`)."""
    barrier_hold_s: float | None = None
    """Horizon over which the barrier is predicted, i.e. how long a command may be held
    (default: on the vehicle's clock one period, which is exact; on the wall clock
    :data:`FREE_RUNNING_HOLD_S` or the longest recent tick period, whichever is longer)."""
    phase_s: float | None = None
    """Offset of this agent's ticks within a period (default: spread by instance)."""
    priority: bool = True
    """Ask for a higher CPU priority (:mod:`gfmav.runtime.priority`)."""
    telemetry_rate_hz: float | None = None
    """Rate requested for LOCAL_POSITION_NED (default: twice the mission's tick rate)."""
    timesync_hz: float = 4.0
    """TIMESYNC requests per real second, at least 1 (the link's delay, which the wall
    clock's lead compensates; on the vehicle's clock the lead is 0 and the delay is only
    reported)."""
    plausibility: bool = True
    """Refuse neighbours' states that are physically impossible (:mod:`gfmav.bus.plausibility`)."""
    zenoh_loss: float = 0.0
    """Fault injection: drop this fraction of the neighbours' states on arrival (a lossy
    network between agents; ``gfmav demo --zenoh-loss``)."""
    handle_signals: bool = True
    """Stop on SIGINT/SIGTERM (off when several agents share a process: its owner stops them)."""
    session: object | None = None
    """An open Zenoh session the agent shares with others of its process (``gfmav run
    --in-process``); the agent declares its keys on it and leaves it open. None: the agent
    opens its own."""
    state_feed: object | None = None
    """With ``session``: the process's :class:`gfmav.bus.neighbours.StateFeed`, through
    which the agent publishes and follows states."""
    engage_early: bool = True
    """On the vehicle's clock, ask for the external mode before the start barrier, and stamp
    the hold with the start as soon as it is agreed, not 1 s and 0.5 s before the start. A
    lockstep clock waits at the start only for vehicles already in the external mode: a mode
    command lost 1 s before the start (its retry comes 1.5 s later) left the agent starting
    late (the 20 % loss fault test: agents up to 1.9 s late in 8 of 9 runs); and a host of
    many agents reads its vehicles up to a second late."""
    only_read_streams: bool = False
    """Stop the vehicle's fast streams the agent does not read (a host of many agents)."""
    start: object | None = None
    """The process's :class:`HostedStart` (agents sharing a process): one participant in
    the start barrier for all of them. None: the agent's own."""
    resend_s: float = RESEND_S
    """On the vehicle's clock, how often (real s) the last setpoint is repeated while the
    next sample is awaited."""
    batcher: object | None = None
    """The process's :class:`TickBatcher` (agents sharing a process): the followers' core
    steps that fall due together are computed together. None: each on its own."""
    clock: str = "wall"
    """``wall``: ticks on this computer's clock, the start epoch in unix time (real
    vehicles). ``vehicle``: ticks on the vehicle's clock (``time_boot_ms``), one per
    sample at a tick time, setpoints stamped with it, the epoch in vehicle time: for
    simulated vehicles sharing one simulation clock (``gfmav stub --lockstep``)."""


@dataclass
class LoopStats:
    periods_ms: list = field(default_factory=list)
    setpoint_gaps_ms: list = field(default_factory=list)
    neighbour_ages_ms: list = field(default_factory=list)
    late_ms: list = field(default_factory=list)
    compute_ms: list = field(default_factory=list)
    ticks: int = 0
    clipped: int = 0
    barrier: int = 0
    """Ticks whose command the braking barrier changed."""
    barrier_infeasible: int = 0
    """Ticks on which no command kept every pair's barrier (the least bad one was sent)."""
    degraded_ticks: int = 0
    skipped: int = 0
    resent: int = 0
    """Setpoints repeated while waiting for the vehicle's clock (lost datagrams)."""
    behind_real_time_s: float = 0.0
    """Seconds (ours) during which the vehicle's clock ran below ``REAL_TIME_MIN`` of ours."""
    vehicle_rate_min: float | None = None
    """The slowest the vehicle's clock ran against ours over a window (1: real time)."""
    vehicle_params: dict | None = None
    """The autopilot parameters read before the start (:mod:`gfmav.runtime.vehicle_params`)."""
    t_first: float | None = None
    t_last: float | None = None

    def summary(self) -> dict:
        def p(a, q):
            return float(np.percentile(a, q)) if len(a) else None
        dur = (self.t_last - self.t_first) if self.ticks > 1 else None
        return {
            "ticks": self.ticks,
            "rate_hz": (self.ticks - 1) / dur if dur else None,
            "period_p99_ms": p(self.periods_ms, 99),
            "period_max_ms": max(self.periods_ms) if self.periods_ms else None,
            "setpoint_gap_max_ms": max(self.setpoint_gaps_ms) if self.setpoint_gaps_ms else None,
            "neighbour_age_p99_ms": p(self.neighbour_ages_ms, 99),
            "neighbour_age_max_ms": max(self.neighbour_ages_ms) if self.neighbour_ages_ms else None,
            "late_p99_ms": p(self.late_ms, 99),
            "compute_p50_ms": p(self.compute_ms, 50),
            "compute_p99_ms": p(self.compute_ms, 99),
            "clipped_ticks": self.clipped,
            "barrier_ticks": self.barrier,
            "barrier_infeasible_ticks": self.barrier_infeasible,
            "degraded_ticks": self.degraded_ticks,
            "skipped_ticks": self.skipped,
            "resent_setpoints": self.resent,
            "behind_real_time_s": round(self.behind_real_time_s, 2),
            "vehicle_rate_min": self.vehicle_rate_min,
            "vehicle_params": self.vehicle_params,
            "cpu_s": time.process_time(),
        }


class HostedStart:
    """The start barrier of the agents one process hosts: one participant for all of them
    (:class:`gfmav.bus.barrier.StartBarrier` with ``hosted``).

    Each agent of its own proposes its clock plus the lead when it is ready. Here the
    process proposes once its last agent is ready, from that agent's clock: the same epoch
    the agents would have agreed on, without every agent's ready messages going to every
    other (agents × agents messages a round: with 112 agents the barrier alone took 9 s
    and held the process's event loop up long enough to miss the start).
    """

    def __init__(self, session, mission: str, hosted: list[str], expected: list[str],
                 lead_s: float) -> None:
        self.session, self.mission = session, mission
        self.hosted, self.expected, self.lead_s = list(hosted), list(expected), lead_s
        self._ready: set[str] = set()
        self._barrier: StartBarrier | None = None
        self._created = asyncio.Event()
        self._closing = None

    async def wait(self, agent: str, clock, timeout_s: float) -> float:
        """``agent`` is ready: the agreed start, once every hosted agent is and the other
        processes agree (BarrierError after ``timeout_s``, naming who is missing)."""
        self._ready.add(agent)
        if not self._created.is_set() and self._ready >= set(self.hosted):
            self._barrier = StartBarrier(self.session, self.mission, self.hosted[0],
                                         self.expected, clock=clock, lead_s=self.lead_s,
                                         hosted=self.hosted[1:])
            self._created.set()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            await asyncio.wait_for(self._created.wait(), timeout_s)
        except TimeoutError:
            missing = sorted(set(self.hosted) - self._ready)
            raise BarrierError(f"start barrier of mission {self.mission} timed out after "
                               f"{timeout_s:g} s; agents of this process not ready: "
                               f"{', '.join(missing)}") from None
        b = self._barrier
        while (epoch := b.poll()) is None:
            if loop.time() > deadline:
                raise BarrierError(b.describe_wait(timeout_s))
            await asyncio.sleep(0.02)
        if self._closing is None:
            # keep answering until the other processes have agreed too
            self._closing = loop.call_later(5.0, self.close)
        return epoch

    @property
    def conflict(self) -> str | None:
        """:attr:`gfmav.bus.barrier.StartBarrier.conflict` of the process's barrier."""
        return self._barrier.conflict if self._barrier is not None else None

    @property
    def refused(self) -> int:
        return self._barrier.refused if self._barrier is not None else 0

    @property
    def last_refusal(self) -> str | None:
        return self._barrier.last_refusal if self._barrier is not None else None

    def close(self) -> None:
        if self._barrier is not None:
            self._barrier.close()
            self._barrier = None


class TickBatcher:
    """The core steps of the followers one process hosts, computed together.

    An agent whose tick is due hands its inputs over and waits. The steps handed over are
    computed by one :func:`gfmav.core.sampled.tick_many` once every hosted follower has
    handed its step over, or ``window_s`` after the first one (a follower whose vehicle is
    lost ticks no step): on the vehicles' clock the followers tick at the same time, their
    samples arriving within a fraction of a millisecond. With ``window_s`` 0 the batch is
    what was handed over within one turn of the event loop. Each result is exactly the
    agent's own ``tick``: batching changes the cost, not the law.
    """

    def __init__(self, followers: int = 0, window_s: float = 0.0) -> None:
        self.followers = int(followers)
        self.window_s = float(window_s)
        self._pending: list[tuple[object, TickInput, asyncio.Future]] = []
        self._timer: asyncio.Handle | None = None
        self.batches = 0
        self.steps = 0

    def step(self, controller, x: TickInput) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._pending.append((controller, x, fut))
        if self.followers and len(self._pending) >= self.followers:
            if self._timer is not None:
                self._timer.cancel()
            self._flush()
        elif self._timer is None:
            self._timer = (loop.call_later(self.window_s, self._flush) if self.window_s > 0
                           else loop.call_soon(self._flush))
        return fut

    def _flush(self) -> None:
        self._timer = None
        pending, self._pending = self._pending, []
        live = [(c, x, f) for c, x, f in pending if not f.done()]
        if not live:
            return
        try:
            results = tick_many([(c, x) for c, x, _ in live])
        except Exception:
            # one agent's inputs broke the step: each one alone, so that only its tick fails
            for c, x, f in live:
                try:
                    f.set_result(tick_many([(c, x)])[0])
                except Exception as e:
                    f.set_exception(e)
            return
        self.batches += 1
        self.steps += len(live)
        for (_, _, f), r in zip(live, results, strict=True):
            f.set_result(r)


class AgentProcess:
    """Everything one agent does, from the vehicle's boot to letting it go."""

    def __init__(self, mission: Mission, agent_id: str, options: AgentOptions, log=print,
                 d: Design | None = None):
        self.mission = mission
        self.spec = mission.agent(agent_id)
        self.opt = options
        self.log = lambda s: log(f"[{agent_id}] {s}")
        self.d = d if d is not None else design(mission.problem())
        self.period = 1.0 / mission.rate_hz
        if options.clock not in ("wall", "vehicle"):
            raise ValueError(f"clock must be 'wall' or 'vehicle', got {options.clock!r}")
        self.vehicle_clock = options.clock == "vehicle"
        self._rate_checked: float | None = None
        self._behind_real_time = False
        # on the vehicle's clock every tick falls on a sample: no stagger
        self.phase_s = (0.0 if self.vehicle_clock else
                        self.period * self.spec.instance / len(mission.agents)
                        if options.phase_s is None else options.phase_s)
        self.t_end = mission.horizon_s if options.t_end is None else options.t_end
        self.profile = self.spec.vehicle
        self.strategy = strategy_for(self.profile.autopilot, self.profile.frame, self.log)
        self.stats = LoopStats()
        self.degraded = False
        self.safety_events = 0
        self._in_violation: set[str] = set()
        self._stop = asyncio.Event()
        self._last_setpoint_wall: float | None = None
        self._last_frame = None
        """The last setpoint message sent (repeated while a vehicle's clock waits for it)."""
        self._seq = 0
        self._tseq = 0
        self.epoch: float | None = None
        self.vehicle: VehicleClient | None = None
        self._reengaging = False
        self._preparing = False
        self.override: str | None = None
        """What somebody else did to the vehicle (``"switched to POSCTL"``, ``"disarmed"``).
        Until it is handed back (armed, in the external mode) the agent changes none of its
        modes, arms nothing and sends it only a position target where it is: a setpoint no
        other mode flies (ArduCopter takes them in GUIDED only, ``ArduCopter/
        GCS_MAVLink_Copter.cpp``: "exit if vehicle is not in Guided mode"; PX4 in OFFBOARD
        only), and the stream PX4 needs before it lets the operator switch to OFFBOARD. Its
        agent ticks on as a neighbour: its measured state is published, so the others keep
        avoiding it."""
        self._interrupted_at = -math.inf
        self._reboots_seen = 0
        """A restarted vehicle is being prepared again (armed, climbed, engaged)."""
        self._resume = False
        """The vehicle was lost: the next tick starts the own-state observer again."""
        self._streams_asked = 0.0
        self._table = None
        self._degraded_peers: list[str] = []
        self._released = False
        self._refused: dict[str, int] = {}
        self._refusal_said: dict[str, float] = {}
        self._nearest: float | None = None
        self._send_delays: deque = deque(maxlen=50)
        self._cmd_hist: deque = deque(maxlen=32)
        """(time sent on the agent's clock, command): to propagate the latest vehicle sample
        to a tick."""
        self._plant = LinearPropagator(self.profile.model.A)
        self._hold_gains = None
        self._waited_in_vain: dict[str, float] = {}
        """On the vehicles' clock: the neighbours a tick waited for in vain, with their latest
        stamp then (not waited for again until a newer state comes)."""
        self._start_barrier = None
        """The start barrier (own or the process's) once joined: a split seen before the start."""
        self.follow = FollowMonitor(self.profile.model)
        self.exit_code = 0
        self._build_controller()

    # ------------------------------------------------------------------ setup
    def _build_controller(self) -> None:
        m, d, a = self.mission, self.d, self.spec
        fids = [f.id for f in m.followers]
        groups = [g.id for g in m.groups]
        self.leader_id = m.leader_of(a.group).id
        if a.is_leader:
            g = design_tracker(a.id, a.vehicle.model, d.A0, d.C0, a.vehicle.K1, a.vehicle.L0,
                               a.vehicle.lqr_Q, a.vehicle.lqr_R,
                               disturbance=a.vehicle.disturbance == "input")
            self.controller = SampledLeader(g, d.A0, d.C0, a.x0, self.period, bound_for(a.vehicle))
            self.comm: list[tuple[float, str]] = []
            self.partners: list[str] = []
            self.watch = []
            self.index = None
            return
        i = fids.index(a.id)
        self.index = i
        gains = d.followers[i]
        params = m.safety.params if self.opt.safety else None
        self.controller = SampledFollower(
            gains, d, a.formation, float(d.topology.pinning[i]), self.period, bound_for(a.vehicle),
            params, barrier=follower_barrier(m, a.vehicle), plant_delay_s=a.vehicle.delay_s,
            plant_accel_m_s2=a.vehicle.limits.shaping_accel_m_s2,
            plant_jerk_m_s3=a.vehicle.limits.shaping_jerk_m_s3)
        adj = d.topology.adjacency
        self.comm = [(float(adj[i, j]), fids[j]) for j in np.flatnonzero(adj[i])]
        I, J = pair_indices(d.topology.group, m.safety.pairs, adj)
        self.partners = sorted({fids[int(j)] for ii, j in zip(I, J, strict=True) if ii == i}
                               | {fids[int(ii)] for ii, j in zip(I, J, strict=True) if j == i})
        self.pinned = float(d.topology.pinning[i]) > 0
        self.watch = sorted({n for _, n in self.comm} | set(self.partners) | {self.leader_id})
        self.group_index = groups.index(a.group)

    def stop(self) -> None:
        """Ask the agent to stop as on SIGTERM: it leaves its vehicle as ``on_exit`` says."""
        self._stop.set()

    # ------------------------------------------------------------------ run
    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        if self.opt.handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self._stop.set)
        m, a = self.mission, self.spec
        if self.opt.priority:
            raise_priority(self.log)
        url = self.opt.mavlink_url or default_mavlink_url(a)
        sysid = self.opt.system_id or a.instance + 1
        o = m.origin
        self.vehicle = v = VehicleClient(url, GeoPoint(o.lat_deg, o.lon_deg, o.alt_m), sysid)
        await v.open()
        self.log(f"{a.role} of group {a.group} on {url} (system id {sysid}, {self.strategy.name})")
        gcs = asyncio.create_task(self._gcs_heartbeat())
        logf = open(self.opt.log_path, "w") if self.opt.log_path else None
        try:
            shared = self.opt.session
            session = shared if shared is not None else open_session(
                self.opt.zenoh_connect, self.opt.zenoh_listen, self.opt.zenoh_config,
                **_tls_session(m.name, a.id, self.opt.zenoh_tls))
            try:
                token = declare_presence(session, m.name, a.id)
                try:
                    await self._fly(session, logf)
                finally:
                    await self._release()  # the vehicle first: closing Zenoh takes a while
                    token.undeclare()
            finally:
                # closing a session blocks for a while: not on the loop other agents share
                if self._table is not None:
                    self._table.close()
                if shared is None:
                    await asyncio.to_thread(session.close)
        except _Stopped:
            self.log("stopped")
        except GfmavError as e:
            self.log(f"error: {e}")
            self.exit_code = 2
        finally:
            gcs.cancel()
            if logf:
                logf.close()
            await self._release()
            v.close()
        return self.exit_code

    async def _gcs_heartbeat(self) -> None:
        """HEARTBEAT at 1 Hz (a ground station's), TIMESYNC at ``timesync_hz`` (the link's
        delay)."""
        v = self.vehicle
        every = 1.0 / max(self.opt.timesync_hz, 1.0)
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                v.send(v.link.mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID,
                                                   0, 0, ml.MAV_STATE_ACTIVE))
                next_hb = now + 1.0 - 1e-3
            v.send_timesync()
            await asyncio.sleep(every)

    def _lead(self) -> float:
        """Expected time from a tick to its command acting: our compute until the send plus
        the link's one-way delay (TIMESYNC); bounded by half a period."""
        if self.opt.lead_s is not None:
            return self.opt.lead_s
        if self.vehicle_clock:
            return 0.0  # a stamped command acts from its stamp on (lockstep)
        # statistics.median: the same value as np.median, without making an array per tick
        send = statistics.median(self._send_delays) if self._send_delays else 0.0
        link = self.vehicle.link_delay_s or 0.0
        return float(np.clip(send + link, 0.0, self.period / 2))

    def _barrier_hold(self) -> float:
        if self.opt.barrier_hold_s is not None:
            return self.opt.barrier_hold_s
        if self.vehicle_clock:
            return self.period
        recent = self.stats.periods_ms[-500:]
        longest = max(recent) * 1e-3 if recent else 0.0
        return min(max(FREE_RUNNING_HOLD_S, longest), SAMPLE_STALE_S)

    async def _fly(self, session, logf) -> None:
        m, a, v = self.mission, self.spec, self.vehicle
        feed = self.opt.state_feed
        state_pub = StatePublisher(session, m.name, a.id, feed=feed)
        tele_pub = TelemetryPublisher(session, m.name, a.id)
        bounds = plausibility_for(m, self.watch) if self.opt.plausibility and self.watch else None
        table = NeighbourTable(session, m.name, self.watch, self.opt.max_neighbour_age_s,
                               plausibility=bounds, loss=self.opt.zenoh_loss,
                               loss_seed=a.id, feed=feed) if self.watch else None
        self._state_pub, self._tele_pub, self._table = state_pub, tele_pub, table
        hb = await self._until(v.wait_heartbeat(60.0))
        expected = {"px4": ml.MAV_AUTOPILOT_PX4, "stub": ml.MAV_AUTOPILOT_PX4,
                    "ardupilot": ml.MAV_AUTOPILOT_ARDUPILOTMEGA}[self.profile.autopilot]
        if hb.autopilot != expected:
            raise LinkError(f"vehicle {v.sysid} on {v.link.url} reports autopilot {hb.autopilot}, "
                            f"the profile {self.profile.name} expects {self.profile.autopilot}")
        await self._request_streams()
        self.log(f"heartbeat from system {v.sysid}; preparing (arm, climb to {a.altitude_m:g} m)")
        await self._until(self.strategy.prepare(v, a.altitude_m))
        self.log(f"ready at {v.sample.alt_m:.1f} m; waiting at the start barrier")
        hold = v.sample.pos_ne.copy()
        streamer = asyncio.create_task(self._stream_hold(hold))
        # the external mode before the barrier on the vehicles' clock (AgentOptions.engage_early);
        # the hold is unstamped until the start is agreed, so the clock runs on meanwhile
        early = self.vehicle_clock and self.opt.engage_early
        ok = False
        try:
            # the parameters, read while the vehicle holds (a read that waits for lost replies
            # does not hold up its arming and takeoff); a refusal leaves it holding
            check = await self._until(read_and_check(v, self.profile, self.profile.autopilot,
                                                     f"agent {a.id} (vehicle {v.sysid})"))
            self.stats.vehicle_params = check.values
            self.log(f"vehicle {v.sysid} parameters: {check.summary}")
            if self.opt.preflight:
                follower = VerdictFollower(session, m.name)
                try:
                    verdict = await self._until(follower.first(self.opt.start_timeout_s))
                    if not verdict.final:
                        # the supervisor assembles the formation first (--assemble)
                        streamer.cancel()
                        verdict = await self._until(self._assemble(follower))
                        hold = v.sample.pos_ne.copy()
                        streamer = asyncio.create_task(self._stream_hold(hold))
                finally:
                    follower.close()
                if not verdict.ok:
                    raise GfmavError(verdict.line)
            if early:
                # the external mode needs setpoints streaming already (PX4: "Offboard
                # denied: no setpoint in the last COM_OF_LOSS_T"): 15 of them, so that a
                # lossy link (the 20 % fault test lost all of 3 now and then) delivers some
                await asyncio.sleep(15 * self.period)
                await self._engage()
            if self.opt.start is not None:
                self._start_barrier = self.opt.start
                self.epoch = await self._until(self.opt.start.wait(
                    a.id, self._barrier_clock, self.opt.start_timeout_s))
            else:
                barrier = StartBarrier(session, m.name, a.id, [x.id for x in m.agents],
                                       clock=self._barrier_clock,
                                       lead_s=self.opt.barrier_lead_s)
                self._start_barrier = barrier
                try:
                    self.epoch = await self._until(asyncio.to_thread(
                        barrier.wait, self.opt.start_timeout_s))
                finally:
                    # keep answering until everybody has agreed, then let the thread go
                    asyncio.get_running_loop().call_later(5.0, barrier.close)
            b = self._start_barrier
            if b.refused:
                self.log(f"start barrier: refused {b.refused} ready message(s), the latest: "
                         f"{b.last_refusal}")
            lead = self.epoch - self._now()
            if self.vehicle_clock and lead > self.opt.barrier_lead_s + CLOCK_SPREAD_S:
                raise ConfigError(
                    f"agent {a.id}: the agreed start is {lead:.1f} s ahead on vehicle "
                    f"{v.sysid}'s clock: --clock vehicle needs vehicles sharing one simulation "
                    f"clock (one gfmav stub --lockstep), use --clock wall otherwise")
            self.log(f"mission starts in {lead:.2f} s"
                     + (" (vehicle time)" if self.vehicle_clock else ""))
            before = min(1.0, max(lead - 0.2, 0.0))
            await self._until(self._wait_clock(self.epoch - before))
            self._refuse_a_split_start()
            if not early:
                # otherwise the external mode shortly before the start
                await self._engage()
            ok = True
        finally:
            if not ok:
                streamer.cancel()
        # the hold stream goes on until the first tick: no gap in the setpoints
        await self._ticks(logf, streamer)

    async def _assemble(self, follower) -> Verdict:
        """Fly the supervisor's assembly (:mod:`gfmav.runtime.preflight`): a position target
        for each phase, streamed until the verdict is final; telemetry at 5 Hz says where the
        vehicle is. The external mode is asked for once targets stream (PX4's OFFBOARD needs
        them; ArduPilot is in GUIDED since its takeoff)."""
        v, a = self.vehicle, self.spec
        said = [0]

        async def stream():
            next_tele = 0.0
            while True:
                verdict = follower.latest
                if verdict.final:
                    return
                target = verdict.targets.get(a.id)
                if target is None:
                    raise GfmavError(f"agent {a.id}: the supervisor's assembly has no target "
                                     f"for it")
                if verdict.phase != said[0]:
                    said[0] = verdict.phase
                    self.log(f"assembling: phase {verdict.phase}/3 "
                             f"({PHASES[verdict.phase - 1]}), to {target[0]:.1f} m N, "
                             f"{target[1]:.1f} m E, {target[2]:.1f} m")
                if v.sample is not None:
                    self._last_frame = self.strategy.position_setpoint(
                        v, np.array(target[:2]), target[2])
                    v.send(self._last_frame)
                    self._publish_state(None, time.time(), pre_start=True)
                    if time.monotonic() >= next_tele:
                        next_tele = time.monotonic() + 0.2
                        self._publish_telemetry(0.0, time.time(), None)
                await asyncio.sleep(self.period)

        task = asyncio.create_task(stream())
        try:
            await asyncio.sleep(15 * self.period)
            if not task.done():
                await self._engage()
            await task
        finally:
            task.cancel()
        return follower.latest

    def _refuse_a_split_start(self) -> None:
        """Before the start: a start barrier that has seen two own proposals of one agent
        since it agreed (:mod:`gfmav.bus.barrier`) means the others may start at another
        time, or not at all; the vehicle holds (``--on-exit``) and the agent says why."""
        b = self._start_barrier
        why = b.conflict if b is not None else None
        if why is not None:
            raise GfmavError(f"agent {self.spec.id}: not starting: {why}")

    async def _engage(self) -> None:
        """The external mode, confirmed by a heartbeat or, on the vehicles' clock, no longer
        awaited once that clock is at the start: a lockstep clock parks there (and sends no
        heartbeat) until every first tick is in, so a confirmation still missing then would
        hold the whole clock for the stub's gate timeout and start this agent late."""
        v = self.vehicle
        parked = (lambda: self.epoch is not None and
                  self._now() >= self.epoch - self.period - 5e-4) if self.vehicle_clock else None
        if await self._until(self.strategy.engage(v, stop_waiting=parked)):
            self.log(f"{self.strategy.mode_name(v)} confirmed")

    async def _until(self, aw):
        """Await ``aw`` unless a stop is requested first."""
        task = asyncio.ensure_future(aw)
        stop = asyncio.ensure_future(self._stop.wait())
        done, _ = await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            stop.cancel()
            return task.result()
        task.cancel()
        raise _Stopped()

    async def _sleep_until(self, wall: float) -> None:
        delay = wall - time.time()
        if delay > 0:
            await asyncio.sleep(delay)

    def _now(self) -> float:
        """Now on the agent's clock: unix time, or the latest vehicle time stamp."""
        if not self.vehicle_clock:
            return time.time()
        s = self.vehicle.sample
        return 0.0 if s is None else s.t_vehicle

    def _barrier_clock(self) -> float:
        """The agent's clock for its start proposal (which adds the barrier's lead); on the
        vehicle's clock such that the proposal is a whole number of periods, so that every
        tick falls on a sample."""
        if not self.vehicle_clock:
            return time.time()
        lead = self.opt.barrier_lead_s
        return math.ceil((self._now() + lead) / self.period - 1e-9) * self.period - lead

    async def _wait_clock(self, t: float) -> None:
        """Until ``t`` on the agent's clock."""
        if not self.vehicle_clock:
            return await self._sleep_until(t)
        v = self.vehicle
        for _ in range(int(PRESTART_SILENCE_S / SAMPLE_STALE_S)):
            if await v.wait_vehicle_time(t, SAMPLE_STALE_S):
                return
            if v.sample is None or time.time() - v.sample.t_rx > SAMPLE_STALE_S:
                self.log("waiting for the vehicle's clock (no telemetry)")
        raise LinkError(f"vehicle {self.vehicle.sysid}: no telemetry for {PRESTART_SILENCE_S:g} s "
                        f"before the start")

    def _sample_time(self, s) -> float:
        return s.t_vehicle if self.vehicle_clock else s.t_wall

    async def _request_streams(self) -> None:
        await self.vehicle.request_streams(self.opt.telemetry_rate_hz or 2 * self.mission.rate_hz,
                                           self.log, only_these=self.opt.only_read_streams)

    def _hold_command(self, hold_ne: np.ndarray) -> np.ndarray:
        """A command of the profile's input kind that keeps the vehicle near ``hold_ne``:
        the equilibrium input of the model at the measured state plus a damping term."""
        s = self.vehicle.sample
        model = self.profile.model
        x = _state_from_output(model, s.pos_ne, s.vel_ne)
        target = _state_from_output(model, hold_ne, np.zeros(2))
        if x is None or target is None:
            return np.zeros(2)
        if self._hold_gains is None:
            self._hold_gains = (-np.linalg.pinv(model.B) @ model.A, self.controller.g.K1,
                                bound_for(self.profile))
        eq, K, bound = self._hold_gains
        return bound.apply(eq @ target + K @ (x - target))[0]

    async def _stream_hold(self, hold_ne: np.ndarray) -> None:
        v = self.vehicle
        while True:
            if v.sample is not None:
                self._send(self._hold_command(hold_ne), self._hold_stamp())
                self._publish_state(None, time.time(), pre_start=True)
            await asyncio.sleep(self.period)

    def _hold_stamp(self) -> float | None:
        """On the vehicle's clock, once the start is near: the hold holds until the start
        (a lockstep vehicle's clock then waits there for the first tick's command, so that
        every agent's first tick is at the start); otherwise unstamped."""
        if not self.vehicle_clock or self.epoch is None:
            return None
        stamp = self.epoch - self.period
        # engaged early, the agent stamps from the agreement on (the stub takes stamps up to
        # 10 s ahead of its clock, sim_stub.protocol.STAMP_AHEAD_S): the clock then waits at
        # the start for everybody, however late an agent's view of the clock is
        ahead = 8.0 if self.opt.engage_early else HOLD_STAMP_AHEAD_S
        return stamp if 0 < stamp - self._now() < ahead else None

    async def _wait_vehicle_resending(self, t: float, timeout_s: float) -> bool:
        """Wait for the vehicle's sample at ``t``; meanwhile repeat the last setpoint every
        :data:`RESEND_S` of real time. A lockstep vehicle's clock waits for that setpoint,
        so one lost datagram would otherwise cost the stub's whole gate timeout (and every
        other vehicle's clock with it)."""
        v = self.vehicle
        waited = 0.0
        while waited < timeout_s:
            step = min(self.opt.resend_s, timeout_s - waited)
            if await v.wait_vehicle_time(t, step):
                return True
            waited += step
            if self._last_frame is not None:
                v.send(self._last_frame)
                self.stats.resent += 1
        return False

    def _send(self, u: np.ndarray, stamp: float | None = None) -> None:
        """Stream ``u``; ``stamp`` (vehicle time, s) marks it as the command from then on."""
        v = self.vehicle
        if self.override is not None:
            self._send_hold()            # never the law's command to an overridden vehicle
            return
        now = time.time()
        if self._last_setpoint_wall is not None and self.started:
            self.stats.setpoint_gaps_ms.append((now - self._last_setpoint_wall) * 1e3)
            if now - self._last_setpoint_wall > SETPOINT_PAUSE_S:
                self._interrupted_at = now
        self._last_setpoint_wall = now
        self._cmd_hist.append((self._now() if stamp is None else stamp,
                               np.asarray(u, float).copy()))
        ms = 0 if stamp is None else int(round(stamp * 1e3)) & 0xFFFFFFFF
        self._last_frame = self.strategy.setpoint(v, self.profile.input, u, self.spec.altitude_m,
                                                  ms)
        v.send(self._last_frame)

    def _hold_kind(self) -> str:
        return ("holding the last measured position (position target)"
                if self.vehicle.sample is not None else "no position known: nothing to hold")

    def _send_hold(self) -> None:
        """While degraded: a position target at the last measured position, so that the
        vehicle neither flies on a stale command nor waits out its setpoint timeout
        (ArduCopter GUID_TIMEOUT, PX4 COM_OF_LOSS_T) and its failsafe."""
        v = self.vehicle
        s = v.sample
        if s is None:
            return
        self._last_setpoint_wall = time.time()
        # what a wait for the vehicle repeats from now on: never an old command
        self._last_frame = self.strategy.position_setpoint(v, s.pos_ne, self.spec.altitude_m)
        v.send(self._last_frame)

    @property
    def started(self) -> bool:
        return self.epoch is not None and self._now() > self.epoch

    # ------------------------------------------------------------------ the loop
    def _measured(self, wall: float):
        """Own position and velocity at ``wall`` (on the agent's clock), propagated from the
        latest sample.

        For a model whose state is fixed by position and velocity (``[C; C A]`` of full rank)
        the sample's state is propagated through the model with the commands that were in
        force since the sample (the agent knows what it sent); otherwise the position is
        extrapolated with the sampled velocity.
        """
        s = self.vehicle.sample
        t_s = self._sample_time(s)
        tau = wall - t_s
        model = self.profile.model
        x = _state_from_output(model, s.pos_ne, s.vel_ne)
        if x is None or tau <= 0 or not self._cmd_hist:
            return s.pos_ne + s.vel_ne * max(tau, 0.0), s.vel_ne, tau, x
        hist = list(self._cmd_hist)
        # the command in force at the sample, then each later one
        u = np.zeros(model.m)
        for t_cmd, u_cmd in hist:
            if t_cmd <= t_s:
                u = u_cmd
        t = t_s
        for t_cmd, u_cmd in hist:
            if t < t_cmd < wall:
                Ad, Bd = self._plant.zoh(model.B, t_cmd - t)
                x = Ad @ x + Bd @ u
                t, u = t_cmd, u_cmd
        Ad, Bd = self._plant.zoh(model.B, wall - t)
        x = Ad @ x + Bd @ u
        return model.C @ x, model.output_rate(x, u), tau, x

    def _peers(self, now_mono: float, t: float):
        # on the vehicle's clock: the neighbours' previous tick, as in the offline twin
        before = t - self.period / 2 if self.vehicle_clock else None
        snap = self._table.snapshot(now_mono, before, mission_now_s=t,
                                    fresh_by_stamp=self.vehicle_clock) \
            if self._table is not None else {}
        out = {}
        self._degraded_peers = []
        for name, n in snap.items():
            msg = n.msg
            if msg.degraded and not msg.leader:
                # its estimate is frozen while its vehicle is lost: the observer sum and the
                # fields leave it out, as for a silent neighbour
                self._degraded_peers.append(name)
                continue
            out[name] = _peer_of(msg)
        return out

    async def _ticks(self, logf, streamer: asyncio.Task) -> None:
        a = self.spec
        K = int(round(self.t_end * self.mission.rate_hz))
        t_prev_wall = None
        _freeze_heap()
        # agents tick at staggered phases so that they do not all wake at once; every tick
        # uses its measured time, so the law does not care
        phase = self.phase_s
        v = self.vehicle
        # on the vehicle's clock the mission ends when that clock says, or once it has stood
        # still for STALLED_CLOCK_S
        moved_wall, moved_t = time.time(), -math.inf
        k = 0
        while k <= K:
            if self._stop.is_set():
                break
            t = k * self.period + phase
            if self.vehicle_clock:
                # a tick is the sample at its time: wait for it (the vehicle may wait for us)
                # without samples: check the link (and publish degraded state) at 10 Hz
                wait = self.period * TELEMETRY_EVERY
                # awaited directly (a wait is at most 0.1 s; a stop is seen after it): two
                # tasks less per tick than _until, which a host of 100 agents notices
                arrived = await self._wait_vehicle_resending(self.epoch + t, wait)
                if self._stop.is_set():
                    raise _Stopped()
                if not arrived:
                    wall = time.time()
                    s = v.sample
                    self._check_link(wall, 0.0 if s is None else self.epoch + t - s.t_vehicle)
                    if wall - moved_wall > STALLED_CLOCK_S:
                        self.log(f"the mission's clock has not moved for {wall - moved_wall:.0f} s "
                                 f"(at t = {max(moved_t, 0.0):.2f} s of {self.t_end:g} s); "
                                 f"stopping")
                        break
                    if self.degraded:
                        tm = self._mission_time_without_vehicle(t, wall)
                        if tm > moved_t:
                            moved_wall, moved_t = wall, tm
                        rec = await self._tick(tm, wall, k, wall)
                        if logf is not None:
                            logf.write(_tick_line(rec))
                        if tm > self.t_end:
                            self.log("the mission ended while the vehicle was silent")
                            break
                    continue
            else:
                await self._sleep_until(self.epoch + t)
            if k == 0:
                self._refuse_a_split_start()
                streamer.cancel()
            wall = time.time()
            at = v.sample.t_vehicle if self.vehicle_clock else wall
            behind = int((at - self.epoch - t) / self.period + 1e-6)
            if behind >= 1 and k + behind <= K:
                # a stalled loop skips the ticks it missed instead of running them back to back
                self.stats.skipped += behind
                k += behind
                t = k * self.period + phase
            t0 = time.perf_counter()
            late = wall - (v.sample.t_rx if self.vehicle_clock else self.epoch + t)
            self.stats.late_ms.append(late * 1e3)
            if t_prev_wall is not None:
                self.stats.periods_ms.append((wall - t_prev_wall) * 1e3)
            t_prev_wall = wall
            tm = at - self.epoch  # the tick's mission time, as measured
            moved_wall, moved_t = wall, max(moved_t, tm)
            self._check_link(wall)
            if not self.vehicle_clock:
                self._check_real_time(wall)
            if self.vehicle_clock and not self.degraded and k > 0:
                await self._await_neighbours(tm)
            rec = await self._tick(tm, wall, k, at)
            self.stats.compute_ms.append((time.perf_counter() - t0) * 1e3)
            if rec is not None:
                rec["compute_ms"] = self.stats.compute_ms[-1]
                rec["late_ms"] = late * 1e3
                rec["wall"] = wall
            self.stats.ticks += 1
            self.stats.t_first = self.stats.t_first or wall
            self.stats.t_last = wall
            if logf is not None and rec is not None:
                logf.write(_tick_line(rec))
            if k % TELEMETRY_EVERY == TELEMETRY_EVERY - 1:  # from the 5th tick: a measured rate
                self._publish_telemetry(tm, wall, rec)
            k += 1
        if logf is not None:
            logf.write(json.dumps({"summary": self.stats.summary(), "agent": a.id,
                                   "safety_events": self.safety_events,
                                   "follows": self.follow.following,
                                   "override": self.override,
                                   "neighbours": self._neighbour_counters()}) + "\n")
        self.log(f"done: {self.stats.ticks} ticks, {json.dumps(self.stats.summary())}")

    async def _await_neighbours(self, t: float) -> None:
        """On the vehicles' clock, up to :data:`NEIGHBOUR_WAIT_S` for the previous tick's
        state of every neighbour that is ticking: each published it before its setpoint, and
        the clock moved on only once every setpoint was in, so it is on its way; without the
        wait the race between Zenoh and the next sample now and then left a neighbour two
        ticks old (the offline twin's are one). A neighbour silent, degraded or refused is
        not waited for beyond the limit, and none once a sample past this tick has come (a
        clock that does not wait for the setpoint flies on meanwhile). Neighbours hosted in
        this process are not waited for: each one's state was in this table before its
        setpoint left, so before the clock moved on to this sample."""
        table = self._table
        if table is None:
            return
        feed = self.opt.state_feed
        if feed is not None and feed.hosts(self.watch):
            return
        due, recent = t - self.period - 1e-6, t - 10 * self.period
        deadline = time.monotonic() + NEIGHBOUR_WAIT_S
        # a sample past this tick: the vehicle's clock went on without this tick's setpoint
        moved_on = self.epoch + t + 0.5 * self.period
        gave_up = self._waited_in_vain
        v = self.vehicle
        while True:
            late = {n: s for n, s in table.ticking_before(recent, due).items()
                    if gave_up.get(n) != s}
            if not late or (v.sample is not None and v.sample.t_vehicle > moved_on):
                return
            if time.monotonic() > deadline:
                gave_up.update(late)
                self.log(f"warning: at t = {t:.2f} s no state of {', '.join(sorted(late))} for "
                         f"the previous tick within {NEIGHBOUR_WAIT_S:g} s; ticking without")
                return
            await asyncio.sleep(0.0005)

    def _mission_time_without_vehicle(self, t_tick: float, wall: float) -> float:
        """On the vehicles' clock with the own vehicle silent: the latest mission time a
        neighbour has published (a lockstep clock that waits for a stalled agent stops for
        everybody, and real time would run ahead of it), never less than the last sample's;
        with no neighbour heard, the last sample's plus the real time since it came."""
        s = self.vehicle.sample
        latest = self._table.latest_stamp() if self._table is not None else None
        if latest is not None:
            return max(latest, t_tick if s is None else self._sample_time(s) - self.epoch)
        return t_tick if s is None else s.t_vehicle - self.epoch + wall - s.t_rx

    def _heartbeat_age(self, wall: float) -> float:
        """Since the latest heartbeat: on the vehicle's clock in its time (a lockstep clock
        slowed by lost datagrams spaces its 1 Hz heartbeats out in real time), else real."""
        v = self.vehicle
        if self.vehicle_clock and (age := v.heartbeat_vehicle_age()) is not None:
            return age
        return v.heartbeat_age(wall)

    def _check_real_time(self, wall: float) -> None:
        """Once a second on the wall clock: is the vehicle's clock keeping up with ours? Said
        when it falls below ``REAL_TIME_MIN`` and when it is back; the time spent behind and
        the slowest rate go into the summary."""
        last = self._rate_checked
        if last is not None and wall - last < 1.0:
            return
        self._rate_checked = wall
        rate = self.vehicle.clock_rate.rate()
        if rate is None:
            return
        st = self.stats
        st.vehicle_rate_min = rate if st.vehicle_rate_min is None else min(st.vehicle_rate_min, rate)
        slow = rate < REAL_TIME_MIN
        if slow and last is not None:
            st.behind_real_time_s += wall - last
        if slow != self._behind_real_time:
            self._behind_real_time = slow
            sysid = self.vehicle.sysid
            self.log(f"vehicle {sysid}'s clock runs at {rate:.2f}x real time over the last "
                     f"{self.vehicle.clock_rate.window_s:g} s: its commands act late (is the host "
                     f"starving its autopilot?)" if slow else
                     f"vehicle {sysid} keeps real time again ({rate:.2f}x)")

    def _check_link(self, wall: float, clock_behind_s: float = 0.0) -> None:
        """Degraded while the vehicle is silent (or, on its clock, when fresh samples come
        from a clock far behind the mission: a restarted vehicle)."""
        v = self.vehicle
        s = v.sample
        # fresh telemetry is the vehicle's pulse; heartbeats (1 Hz) only count once several
        # in a row are missing, so that a lossy link is not taken for a lost vehicle
        hb_age = self._heartbeat_age(wall)
        hb_fresh = hb_age <= HEARTBEAT_LOST_S
        silent = not hb_fresh or s is None or \
            wall - (s.t_rx if self.vehicle_clock else s.t_wall) > SAMPLE_STALE_S
        if silent and hb_fresh and not self._preparing and wall - self._streams_asked > 2.0:
            # heartbeats without samples: a restarted ArduPilot streams nothing unasked
            self._streams_asked = wall
            asyncio.ensure_future(self._request_streams())
        lost = silent or clock_behind_s > CLOCK_SPREAD_S
        if lost or v.reboots != self._reboots_seen:
            self._interrupted_at, self._reboots_seen = wall, v.reboots
        explained = wall - self._interrupted_at <= EXPLAINED_S
        if self.override is not None:
            self.degraded = lost
            if not lost and v.armed and self.strategy.in_mode(v, self.strategy.external):
                self.log(f"vehicle {v.sysid} handed back ({self.strategy.mode_name(v)}); "
                         f"flying the mission again")
                self.override = None
                self._resume = True
            return
        # back, but disarmed: restarted (or landed by a failsafe); degraded until prepared
        down = not lost and (self._preparing or not v.armed)
        if down and not self._preparing and not explained:
            self._take_override(v, "disarmed")
            return
        if lost and not self.degraded:
            self.log(f"vehicle {v.sysid} lost ({_silence_cause(v, wall, hb_age, self.vehicle_clock)}); "
                     f"degraded, {self._hold_kind()}" if silent else
                     f"vehicle {v.sysid}'s clock is {clock_behind_s:.1f} s behind the mission "
                     f"(restarted?); degraded, {self._hold_kind()}")
        elif not lost and not down and self.degraded:
            self.log(f"vehicle {v.sysid} back")
        self.degraded = lost or down
        if down and not self._preparing:
            self._preparing = True
            asyncio.ensure_future(self._prepare_again())
        elif not self.degraded and not self.strategy.in_mode(v, self.strategy.external) \
                and not self._reengaging:
            if not explained:
                self._take_override(v, f"switched to {self.strategy.mode_name(v)}")
                return
            self._reengaging = True
            asyncio.ensure_future(self._reengage())

    def _take_override(self, v: VehicleClient, what: str) -> None:
        """Somebody else took the vehicle: hands off until it is handed back."""
        self.override = what
        self.log(f"warning: vehicle {v.sysid} {what} by somebody else (no lost link, restart "
                 f"or pause of the setpoints within {EXPLAINED_S:g} s explains it): operator "
                 f"override, not taking it back; arm it and switch it to "
                 f"{self.strategy.external} to hand it back")

    async def _prepare_again(self) -> None:
        """A vehicle that is back but disarmed (restarted, or landed by a failsafe): the
        preparation of the start again (streams, arm, climb to the mission altitude), then
        the external mode; meanwhile the agent is degraded (its hold setpoints stream, its
        neighbours leave it out). A failed attempt is logged and tried again at the next
        check."""
        v = self.vehicle
        try:
            self.log(f"vehicle {v.sysid} is back disarmed"
                     + (f" (restarted {v.reboots}x)" if v.reboots else "")
                     + f"; preparing it again (arm, climb to {self.spec.altitude_m:g} m)")
            await self._request_streams()
            await self.strategy.prepare(v, self.spec.altitude_m)
            await asyncio.sleep(self.period * 3)       # hold setpoints are streaming
            await self.strategy.engage(v)
            self.log(f"vehicle {v.sysid} prepared again; {self.strategy.mode_name(v)} confirmed")
        except GfmavError as e:
            self.log(f"preparing vehicle {v.sysid} again failed: {e}")
        finally:
            self._preparing = False

    async def _reengage(self) -> None:
        try:
            self.log(f"vehicle in {self.strategy.mode_name(self.vehicle)}; re-engaging "
                     f"{self.strategy.external}")
            await asyncio.sleep(1.0)  # setpoints are streaming again by now
            await self.strategy.engage(self.vehicle)
        except GfmavError as e:
            self.log(f"re-engage failed: {e}")
        finally:
            self._reengaging = False

    def _comm_peers(self, peers: dict) -> list:
        """``(a_ij, Peer)`` of the communication neighbours with fresh data."""
        return [(w, peers[n]) for w, n in self.comm if n in peers]

    async def _tick(self, t: float, wall: float, k: int, at: float) -> dict | None:
        """Tick ``k`` at mission time ``t`` (``at`` on the agent's clock)."""
        a = self.spec
        if self.degraded:
            self.stats.degraded_ticks += 1
            self._send_hold()
            self._resume = True
            if not a.is_leader and self.started and not self.vehicle_clock:
                # the leader observer needs only the neighbours: it runs on (on the wall
                # clock; on the vehicles' clock a silent vehicle's mission time is only the
                # neighbours' latest stamp, which may be ahead of its next tick)
                peers = self._peers(time.monotonic(), t)
                self.controller.observe(t, self._comm_peers(peers),
                                        peers.get(self.leader_id) if self.pinned else None)
            # stamped with its last measurement, never with the tick's fresh time
            s = self.vehicle.sample
            stamp = t if s is None or self.epoch is None else self._sample_time(s) - self.epoch
            self._publish_state(None, wall, pre_start=False, t=min(t, stamp))
            return {"k": k, "t": t, "degraded": True}
        stamp = at if self.vehicle_clock else None
        y, vel, age, x_meas = self._measured(at)
        if self._resume:
            # back from a lost vehicle: the own-state observer starts from the measurement
            self._resume = False
            x0 = _state_from_output(self.profile.model, y, vel)
            if a.is_leader:
                self.controller.xhat = None
            else:
                self.controller.resume(t, y, x0, vel)
        peers = self._peers(time.monotonic(), t)
        if a.is_leader:
            res = self.controller.tick(t, y, None if self.controller.xhat is not None else
                                       _state_from_output(self.profile.model, y, vel), v=vel)
            self._emit(res, stamp, wall, t, y, vel)
            self._check_follow(at, x_meas, vel, res.u)
            return {"k": k, "t": t, "y": y.tolist(), "v": vel.tolist(),
                    "x0": self.controller.reference(t).tolist(), "u": res.u.tolist(),
                    "alt": self.vehicle.sample.alt_m, "sample_age_ms": age * 1e3}
        comm = self._comm_peers(peers)
        leader = peers.get(self.leader_id)
        named = [(n, peers[n]) for n in self.partners if n in peers]
        others = [p for _, p in named]
        if k > 0:  # the first tick reads the states published while holding
            for n in list(peers):
                self.stats.neighbour_ages_ms.append((t - peers[n].stamp_s) * 1e3)
        self.controller.lead_s = lead = self._lead()
        self.controller.hold_s = self._barrier_hold()
        step = TickInput(t, y, vel, comm, leader if self.pinned else None, others)
        batcher = self.opt.batcher
        res = (self.controller.tick(t, y, vel, step.peers, step.leader, others) if batcher is None
               else await batcher.step(self.controller, step))
        if res.clipped:
            self.stats.clipped += 1
        self.stats.barrier += res.barrier_acted
        if not res.barrier_feasible:
            if not self.stats.barrier_infeasible:
                self.log(f"warning: at t = {t:.2f} s no command keeps every pair's braking barrier "
                         "within the vehicle's limits; the least bad one is sent")
            self.stats.barrier_infeasible += 1
        self._emit(res, stamp, wall, t, y, vel)
        self._check_follow(at, x_meas, vel, res.u)
        self._count_events(y, named, t, res.distances)
        ctl = self.controller
        dhat = ctl.dhat
        return {"k": k, "t": t, "y": y.tolist(), "v": vel.tolist(), "xhat": ctl.xhat.tolist(),
                **({} if dhat is None else {"dhat": dhat.tolist()}),
                "eta": ctl.eta.tolist(), "u": res.u_law.tolist(), "u_sent": res.u.tolist(),
                "F": res.F.tolist(), "h": a.formation.h(t).tolist(),
                "x": None if x_meas is None else x_meas.tolist(), "alt": self.vehicle.sample.alt_m,
                "x0_leader": None if leader is None or leader.eta is None else
                (ctl._P0.expm(t - leader.stamp_s) @ leader.eta).tolist(),
                "clipped": res.clipped, "barrier": res.barrier_acted, "sample_age_ms": age * 1e3, "lead_ms": lead * 1e3,
                "missing": [n for n in self.watch if n not in peers and n not in self._degraded_peers],
                "degraded_peers": list(self._degraded_peers)}

    def _emit(self, res, stamp: float | None, wall: float, t: float, y, vel) -> None:
        """Send the tick's command and publish its state. The command goes first on the
        wall clock (latency); on the vehicle's clock the state goes first: the clock moves on
        only once the command is in, so neighbours usually find this tick's state (as in the
        twin; Zenoh's delivery races the next sample)."""
        if self.vehicle_clock:
            self._publish_state(res, wall, pre_start=False, t=t, y=y, vel=vel)
        self._send(res.u, stamp)
        self._send_delays.append(time.time() - wall)
        if not self.vehicle_clock:
            self._publish_state(res, wall, pre_start=False, t=t, y=y, vel=vel)

    def _check_follow(self, at: float, x_meas, vel, u) -> None:
        if self.override is not None:
            return                       # flown by somebody else: not our setpoints
        line = self.follow.update(at, x_meas, vel, u)
        if line is not None:
            self.log(f"{'warning: ' if not self.follow.following else ''}vehicle "
                     f"{self.vehicle.sysid} ({self.strategy.mode_name(self.vehicle)}): {line}")

    def _count_events(self, y, others: list[tuple[str, Peer]], t: float,
                      distances: np.ndarray | None = None) -> None:
        """Count pairs entering the violated region; keep the nearest distance for telemetry.
        ``distances``: to ``others`` at ``t``, as the core's fields measured them (else
        measured here)."""
        if not others:
            self._nearest = None
            return
        s = self.mission.safety.params
        Ds = (distances.tolist() if distances is not None else
              [math.hypot(*(y - p.position_at(t)).tolist()) for _, p in others])
        self._nearest = min(Ds)
        if not self._in_violation and s.D_CA_min < self._nearest and max(Ds) < s.D_CM_max:
            return
        for (name, _), D in zip(others, Ds, strict=True):
            bad = D <= s.D_CA_min or D >= s.D_CM_max
            if bad and name not in self._in_violation:
                self._in_violation.add(name)
                self.safety_events += 1
                self.log(f"safety event: distance to {name} {D:.3f} m outside "
                         f"({s.D_CA_min:g}, {s.D_CM_max:g})")
            elif not bad:
                self._in_violation.discard(name)

    # ------------------------------------------------------------------ publishing
    def _publish_state(self, res, wall: float, pre_start: bool, t: float | None = None,
                       y=None, vel=None) -> None:
        v = self.vehicle
        if v.sample is None:
            return
        if t is None:
            t = self._now() - self.epoch if self.epoch is not None else 0.0
        if y is None:
            y, vel = v.sample.pos_ne, v.sample.vel_ne
        ctl = self.controller
        if self.spec.is_leader:
            eta = ctl.reference(t)
        else:
            eta = ctl.eta
        yhat = self.d.C0 @ eta
        self._seq += 1
        plan = getattr(res, "plan", None)
        try:
            self._state_pub.publish(StateMsg(
                agent=self.spec.id, seq=self._seq % 2**32, stamp_s=float(t), wall_s=wall,
                y=np.asarray(y, float), yhat=yhat, degraded=self.degraded,
                leader=self.spec.is_leader, vel=np.asarray(vel, float),
                eta=np.asarray(eta, float),
                plan=None if plan is None else (plan.t_s, plan.y, plan.vel)))
        except GfmavError as e:
            self.log(f"state not published: {e}")

    def _warning(self) -> str | None:
        """The telemetry's one-line warning: the worst thing wrong now."""
        if self.override is not None:
            return f"operator override: {self.override}"[:64]
        if not self.follow.following:
            return "not following its setpoints"
        recent = [n for n, t in self._refusal_said.items() if time.monotonic() - t < 5.0]
        return f"refusing states of {', '.join(recent)}"[:64] if recent else None

    def _neighbour_counters(self) -> dict:
        if self._table is None:
            return {}
        return {name: {"received": st.received, "malformed": st.malformed, "refused": st.refused,
                       "lost": st.lost, "last_refusal": st.last_refusal,
                       **({"dropped_injected": st.dropped} if st.dropped else {})}
                for name, st in self._table.stats().items()}

    def _report_refusals(self) -> None:
        """One line per neighbour whose states start being refused (again after 5 s)."""
        if self._table is None:
            return
        for name, st in self._table.stats().items():
            seen = self._refused.get(name, 0)
            if st.refused > seen:
                last = self._refusal_said.get(name, -math.inf)
                if time.monotonic() - last > 5.0:
                    self._refusal_said[name] = time.monotonic()
                    self.log(f"warning: refusing states of {name} ({st.refused} so far): "
                             f"{st.last_refusal}")
                self._refused[name] = st.refused

    def _publish_telemetry(self, t: float, wall: float, rec: dict | None) -> None:
        self._report_refusals()
        v = self.vehicle
        ages = self._table.ages(time.monotonic()) if self._table is not None else {}
        te = lo = so = None
        near = self._nearest if rec and "y" in rec else None
        if rec and not self.spec.is_leader and "y" in rec:
            if rec.get("x0_leader") is not None:
                x0 = np.array(rec["x0_leader"])
                te = float(np.linalg.norm(np.array(rec["y"]) - self.d.C0 @ np.array(rec["h"])
                                          - self.d.C0 @ x0))
                lo = float(np.linalg.norm(np.array(rec["eta"]) - x0))
            if rec.get("x") is not None:
                so = float(np.linalg.norm(np.array(rec["xhat"]) - np.array(rec["x"])))
        st = self.stats
        # the payload's loop rate is a number: 0 until two ticks have been timed
        rate = (st.ticks - 1) / (st.t_last - st.t_first) if st.ticks > 1 and st.t_last > st.t_first \
            else 0.0
        self._tseq += 1
        try:
            self._tele_pub.publish(TelemetryMsg(
                agent=self.spec.id, seq=self._tseq % 2**32, stamp_s=float(t), wall_s=wall,
                role=self.spec.role, group=self.spec.group,
                mode=self.strategy.mode_name(v), armed=v.armed, degraded=self.degraded,
                heartbeat_age_s=_finite_or_none(v.heartbeat_age()),
                neighbour_ages_s={k: float(x) for k, x in ages.items() if math.isfinite(x)},
                loop_rate_hz=rate, tracking_error_m=te, leader_observer_error=lo,
                state_observer_error=so, nearest_distance_m=near, safety_events=self.safety_events,
                alt_m=0.0 if v.sample is None else float(v.sample.alt_m),
                y=tuple(map(float, rec["y"])) if rec and "y" in rec else
                (tuple(map(float, v.sample.pos_ne)) if v.sample is not None else (0.0, 0.0)),
                warning=self._warning()))
        except GfmavError as e:
            self.log(f"telemetry not published: {e}")

    # ------------------------------------------------------------------ the end
    def _answers(self) -> bool:
        """Whether the vehicle is there to be released. On the vehicles' clock its heartbeats
        count in its time and its samples in real time: a lockstep clock parked at the end
        (waiting for every last setpoint) sends no heartbeat, only repeated samples, and one
        that ran slower than real time spaced its heartbeats out (judged in real time, the
        agents of the 20 % loss fault test left their vehicles in OFFBOARD, and the clock
        waited 5 s for each)."""
        v = self.vehicle
        age = v.heartbeat_vehicle_age() if self.vehicle_clock else None
        if age is None:
            return v.alive
        return age <= HEARTBEAT_LOST_S and time.time() - v.sample.t_rx <= HEARTBEAT_TIMEOUT_S

    async def _release(self) -> None:
        v = self.vehicle
        if self._released or v is None or v.heartbeat is None or not self._answers():
            return
        self._released = True
        if self.override is not None:
            self.log(f"vehicle {v.sysid} left to its operator ({self.override}, "
                     f"{self.strategy.mode_name(v)})")
            return
        try:
            left = await asyncio.wait_for(self.strategy.release(v, self.opt.on_exit),
                                          RELEASE_TIMEOUT_S)
            self.log(f"released in {left}")
        except TimeoutError:
            self.log(f"warning: could not switch to {self.opt.on_exit}: no confirmation "
                     f"within {RELEASE_TIMEOUT_S:g} s")
        except GfmavError as e:
            self.log(f"warning: could not switch to {self.opt.on_exit}: {e}")


_FROZEN_AT = [-math.inf]


def _freeze_heap() -> None:
    """What exists at the start lives for the whole run: collect once and keep it out of
    later collections. Once per process: the agents a process hosts start together, and a
    full collection of a large heap each would hold the start (56 agents: about 6 s)."""
    if time.monotonic() - _FROZEN_AT[0] > 10.0:
        gc.collect()
        gc.freeze()
        _FROZEN_AT[0] = time.monotonic()


class _Stopped(GfmavError):
    """Raised inside the agent when Ctrl-C/SIGTERM asks it to stop."""


def _silence_cause(v: VehicleClient, wall: float, hb: float, vehicle_clock: bool) -> str:
    """Why a vehicle counts as lost: no heartbeat (``hb``: the age judged, on the vehicle's
    clock in its time), or heartbeats without fresh telemetry."""
    s = v.sample
    if s is None:
        return f"no position telemetry, heartbeat age {hb:.1f} s"
    age = wall - (s.t_rx if vehicle_clock else s.t_wall)
    if hb > HEARTBEAT_LOST_S:
        return f"no heartbeat for {hb:.1f} s, telemetry {age:.1f} s old"
    return f"telemetry {age:.1f} s old while heartbeats arrive (age {hb:.1f} s)"


_PEERS = IdentityMemo(4096)
"""The core's view of the latest states, by message: the agents of one process share each
state message (:class:`gfmav.bus.neighbours.StateFeed`), and each of its followers would
otherwise make the same arrays of it."""


def _peer_of(msg: StateMsg) -> Peer:
    """A neighbour's state as the core reads it (arrays read-only: shared by its readers)."""
    return _PEERS.get(msg, None, lambda: _make_peer(msg))


def _make_peer(msg: StateMsg) -> Peer:
    arrays = [None if v is None else np.array(v) for v in (msg.y, msg.vel, msg.eta, msg.yhat)]
    for a in arrays:
        if a is not None:
            a.flags.writeable = False
    plan = None
    if msg.plan is not None:
        t_plan, y_plan, v_plan = msg.plan
        plan = BarrierPlan(t_s=t_plan, y=np.array(y_plan), vel=np.array(v_plan))
    return Peer(y=arrays[0], vel=arrays[1], eta=arrays[2], yhat=arrays[3], stamp_s=msg.stamp_s,
                plan=plan)


def _tick_line(rec: dict) -> str:
    """A tick's row as one line of JSON. orjson writes it (a host of 100 agents writes 5,000
    rows a second); it would write NaN and infinities as null, so a row that holds one (a
    diverged controller: what its log is read for) goes through json, which keeps them, as
    does one that orjson cannot write (a NumPy scalar)."""
    total = 0.0
    for v in rec.values():
        if isinstance(v, float):
            total += v
        elif type(v) is list and v and isinstance(v[0], float):
            total += sum(v)
    if math.isfinite(total):
        try:
            return orjson.dumps(rec).decode() + "\n"
        except TypeError:
            pass
    return json.dumps(rec) + "\n"


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


_RECONSTRUCT: dict[int, np.ndarray | None] = {}


def _state_from_output(model, y, vel) -> np.ndarray | None:
    """The state with output ``y`` and output rate ``vel`` (``[C; C A] x = [y; y']``), when
    that determines it (position-velocity models); None otherwise."""
    key = id(model)
    if key not in _RECONSTRUCT:
        _RECONSTRUCT[key] = state_from_output(model)
    P = _RECONSTRUCT[key]
    return None if P is None else P @ np.concatenate([y, vel])
