"""What an agent is told (:class:`AgentOptions`: its vehicle link, its bus, its clock, its
limits) and what it counts while it flies (:class:`LoopStats`); the default MAVLink URL of an
agent's vehicle in the stub's (PX4 SITL's) port layout.

Imports nothing of the runtime: the agent, the supervisor and the command line read it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gfmav.mission import Agent as AgentSpec

RESEND_S = 0.02
"""On the vehicle's clock, the last setpoint is repeated this often (real s) while the
vehicle's next sample is awaited: a lost setpoint would hold a lockstep clock."""

def default_mavlink_url(agent: AgentSpec) -> str:
    """The PX4-SITL port layout of the stub: instance i streams to udp 14540+i
    (ArduPilot profiles: 14550+10 i)."""
    if agent.vehicle.autopilot == "ardupilot":
        return f"udpin:127.0.0.1:{14550 + 10 * agent.instance}"
    return f"udpin:127.0.0.1:{14540 + agent.instance}"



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
    vertical_escapes: int = 0
    """How many times the vehicle took its altitude slot (:mod:`gfmav.core.vertical`)."""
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
            "vertical_escapes": self.vertical_escapes,
            "degraded_ticks": self.degraded_ticks,
            "skipped_ticks": self.skipped,
            "resent_setpoints": self.resent,
            "behind_real_time_s": round(self.behind_real_time_s, 2),
            "vehicle_rate_min": self.vehicle_rate_min,
            "vehicle_params": self.vehicle_params,
            "cpu_s": time.process_time(),
        }
