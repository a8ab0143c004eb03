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

:class:`AgentProcess` is put together from its concerns, one module each: the vehicle's
lifecycle (:mod:`gfmav.runtime.lifecycle`: prepare, engage, hold, watch, prepare again,
release), the clocks (:mod:`gfmav.runtime.clocks`), what it publishes
(:mod:`gfmav.runtime.publishing`), its options and counters (:mod:`gfmav.runtime.options`)
and the in-process host (:mod:`gfmav.runtime.hosted`). This module keeps the flight's
sequence and the tick loop: the tick, its inputs (the vehicle's sample propagated to the
tick, the neighbours) and its command, one idea at about 700 lines.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import math
import signal
import time
from collections import deque

import numpy as np

from gfmav.bus.barrier import StartBarrier
from gfmav.bus.neighbours import NeighbourTable, StatePublisher
from gfmav.bus.payload import StateMsg
from gfmav.bus.plausibility import for_mission as plausibility_for
from gfmav.bus.presence import declare_presence
from gfmav.bus.session import open_session
from gfmav.bus.telemetry import TelemetryPublisher
from gfmav.core.barrier import BarrierPlan
from gfmav.core.design import Design, design, design_tracker
from gfmav.core.dynamics import LinearPropagator
from gfmav.core.memo import IdentityMemo
from gfmav.core.potential import pair_indices
from gfmav.core.sampled import Peer, SampledFollower, SampledLeader, TickInput
from gfmav.core.vertical import ALT_MAX_CLIMB_M_S, ESCAPE_CLIMB_M_S
from gfmav.errors import ConfigError, GfmavError, LinkError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint
from gfmav.mission import Mission
from gfmav.runtime.autopilot import strategy_for
from gfmav.runtime.clocks import FREE_RUNNING_HOLD_S, AgentClocks, _Stopped
from gfmav.runtime.follow import FollowMonitor
from gfmav.runtime.hosted import HostedStart, TickBatcher
from gfmav.runtime.lifecycle import (
    CLOCK_SPREAD_S,
    SAMPLE_STALE_S,
    VehicleLifecycle,
    _state_from_output,
)
from gfmav.runtime.options import AgentOptions, LoopStats, default_mavlink_url
from gfmav.runtime.preflight import VerdictFollower
from gfmav.runtime.priority import raise_priority
from gfmav.runtime.publishing import TELEMETRY_EVERY, Publishing, _tick_line
from gfmav.runtime.vehicle import VehicleClient
from gfmav.runtime.vehicle_params import read_and_check
from gfmav.sampled_sim import (
    bound_for,
    follower_barrier,
    follower_vertical,
    follower_vertical_barrier,
)

__all__ = ["AgentOptions", "AgentProcess", "HostedStart", "TickBatcher", "default_mavlink_url",
           "SAMPLE_STALE_S", "FREE_RUNNING_HOLD_S"]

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
"""On the vehicles' clock, the run ends once the mission's clock (the vehicle's, or with it
silent the neighbours') has not moved for this long (real s). A lockstep clock may run far
slower than real time (it waits for the slowest controller and for lost datagrams), but it
never stands still longer than the stub's gate timeout (5 s) while anybody flies."""


def _tls_session(mission: str, agent_id: str, folder) -> dict:
    """Extra :func:`gfmav.bus.session.open_session` arguments for ``--zenoh-tls``: the
    agent's checked identity and client mode (every message passes the router's access
    control); none without a key folder."""
    if folder is None:
        return {}
    from gfmav.bus.security import load_keys

    return {"tls": load_keys(folder, mission).identity(agent_id), "mode": "client"}


class AgentProcess(AgentClocks, VehicleLifecycle, Publishing):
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
        self.alt_offset_m = 0.0
        """Flown above (or below) the group altitude: the altitude slot (:meth:`_fly_slot`)."""
        self.climb_max_m_s = (ESCAPE_CLIMB_M_S if mission.safety.vertical == "slots"
                              else ALT_MAX_CLIMB_M_S)
        """The altitude loop's largest climb or sink rate (faster with altitude slots)."""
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
                               disturbance=a.vehicle.estimates_disturbance)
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
            plant_jerk_m_s3=a.vehicle.limits.shaping_jerk_m_s3,
            vertical=follower_vertical(m, i),
            vertical_barrier=follower_vertical_barrier(m, a.vehicle))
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
        self._fly_slot(res.alt_offset_m, t)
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
                **({"alt_offset": res.alt_offset_m} if ctl.vertical is not None else {}),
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

    def _fly_slot(self, offset_m: float, t: float) -> None:
        """Fly the group altitude plus ``offset_m`` (its altitude slot while a pair is past
        what braking keeps: :mod:`gfmav.core.vertical`), and say when that changes."""
        if offset_m != self.alt_offset_m:
            self.log(f"vertical separation at t = {t:.2f} s: to the altitude slot "
                     f"{self.spec.altitude_m + offset_m:g} m ({offset_m:+g} m): braking cannot "
                     "keep a pair apart in the plane" if offset_m else
                     f"vertical separation over at t = {t:.2f} s: back to "
                     f"{self.spec.altitude_m:g} m, every pair separating")
            self.stats.vertical_escapes += bool(offset_m)
        self.alt_offset_m = offset_m

    def _check_follow(self, at: float, x_meas, vel, u) -> None:
        if self.override is not None:
            return                       # flown by somebody else: not our setpoints
        line = self.follow.update(at, x_meas, vel, u)
        if line is not None:
            self.log(f"{'warning: ' if not self.follow.following else ''}vehicle "
                     f"{self.vehicle.sysid} ({self.strategy.mode_name(self.vehicle)}): {line}")


    # ------------------------------------------------------------------ publishing


    # ------------------------------------------------------------------ the end


_FROZEN_AT = [-math.inf]


def _freeze_heap() -> None:
    """What exists at the start lives for the whole run: collect once and keep it out of
    later collections. Once per process: the agents a process hosts start together, and a
    full collection of a large heap each would hold the start (56 agents: about 6 s)."""
    if time.monotonic() - _FROZEN_AT[0] > 10.0:
        gc.collect()
        gc.freeze()
        _FROZEN_AT[0] = time.monotonic()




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
                plan=plan, alt_m=msg.alt_m)


