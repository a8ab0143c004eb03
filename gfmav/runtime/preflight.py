"""The pre-flight check: before the start, the sampled twin flown from where the vehicles are.

A mission's ``x0`` is checked by ``gfmav design``; the vehicles need not be there. A run
started from wherever an earlier mission left them (or from homes set by hand) can put two
followers on a collision course the barrier cannot stop in time, or beyond the radio range
the connectivity field keeps. So the supervisor of a run (``gfmav run``, ``gfmav demo``)
holds the start until it has checked: every agent, prepared and holding at its altitude,
publishes its pre-start state as always; the supervisor takes the followers' positions and
velocities from them, flies the sampled twin (:func:`gfmav.sampled_sim.simulate_sampled`,
the profiles' inner loops included) from there for the mission's horizon, and publishes its
verdict on ``gfmav/<mission>/preflight``. Agents started with ``--preflight`` wait for it
before the start barrier: on ``go`` they join it; on a refusal they log the supervisor's
line (the pair, the time, the distance and the bound) and exit 2, their vehicles holding
(``--on-exit``).

On a TLS bus only the router (the supervisor) can put on that key: the access control gives
no agent a rule for it (:func:`gfmav.bus.security.access_control`).

With ``assemble`` (``gfmav run|demo --assemble``) a refused start is not the end: the
supervisor first brings every vehicle to its designed start, in three phases it moves on
from only once every agent's telemetry shows its vehicle there (:func:`assembly_plan`):

1. every vehicle climbs straight up to a transit altitude of its own, above every mission
   altitude and :data:`ASSEMBLE_STEP_M` apart, in the order of the mission altitudes (the
   vehicles of one altitude side by side): nobody climbs through another's altitude;
2. every vehicle flies level to above its start: no two at one altitude;
3. every vehicle descends straight down to its mission altitude, the order kept.

Then it checks again from where the vehicles now are, and says ``go`` or refuses (no second
assembly). A phase not reached within :data:`ASSEMBLE_PHASE_S` refuses, naming the agent.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from gfmav.bus.keys import all_state_key, all_telemetry_key, check_name
from gfmav.bus.payload import PayloadError, StateMsg, TelemetryMsg, decode
from gfmav.core.dynamics import state_from_output
from gfmav.errors import GfmavError

__all__ = ["Verdict", "VerdictFollower", "assembly_plan", "preflight_key", "predict",
           "PreflightGate"]

PUBLISH_EVERY_S = 0.2
"""The verdict is put again at this interval until the run ends (an agent may subscribe late)."""

ASSEMBLE_STEP_M = 3.0
"""Vertical distance between two transit altitudes (more than ``D_CA,min`` of the SITL
missions, and a multirotor's downwash at these sizes)."""
ASSEMBLE_TOL_M = 0.5
"""A vehicle is at its phase's target within this much, horizontally and vertically."""
ASSEMBLE_SETTLE_S = 1.0
"""... and has stayed there this long."""
ASSEMBLE_PHASE_S = 120.0
"""The longest a phase may take."""
PHASES = ("climb", "traverse", "descend")


def preflight_key(mission: str) -> str:
    """Key of the supervisor's verdict: ``gfmav/<mission>/preflight``."""
    return f"gfmav/{check_name(mission, 'mission')}/preflight"


@dataclass(frozen=True)
class Verdict:
    ok: bool
    line: str
    """``go`` with the closest approach and widest spread predicted, or the refusal."""
    phase: int = 0
    """While assembling: the phase (1 to 3, :data:`PHASES`); 0 for a final verdict."""
    targets: dict | None = None
    """While assembling: every agent's target ``(north, east, altitude)``, m."""

    @property
    def final(self) -> bool:
        return self.phase == 0

    def encode(self) -> bytes:
        doc = {"ok": self.ok, "line": self.line}
        if self.phase:
            doc.update(phase=self.phase, targets={k: list(v) for k, v in self.targets.items()})
        return json.dumps(doc).encode()

    @staticmethod
    def decode(data: bytes) -> Verdict:
        doc = json.loads(bytes(data))
        if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool) \
                or not isinstance(doc.get("line"), str):
            raise ValueError("not a pre-flight verdict")
        phase = doc.get("phase", 0)
        if phase == 0:
            return Verdict(doc["ok"], doc["line"][:400])
        targets = doc.get("targets")
        if phase not in (1, 2, 3) or not isinstance(targets, dict) or not all(
                isinstance(v, list) and len(v) == 3 and all(
                    isinstance(x, int | float) and np.isfinite(x) for x in v)
                for v in targets.values()):
            raise ValueError("not an assembly phase")
        return Verdict(False, doc["line"][:400], phase,
                       {str(k): tuple(float(x) for x in v) for k, v in targets.items()})


def assembly_plan(mission, states: dict[str, StateMsg]) -> list[dict[str, tuple]]:
    """The targets ``(north, east, altitude)`` of every agent in each phase of an assembly:
    straight up from where it is to its transit altitude, level to above its start, straight
    down to its mission altitude. Transit altitudes: above the highest mission altitude, one
    :data:`ASSEMBLE_STEP_M` apart, in the order of the agents' mission altitudes (where they
    wait now), the mission's order among equals."""
    agents = list(mission.agents)
    order = sorted(range(len(agents)), key=lambda k: (agents[k].altitude_m, k))
    top = max(a.altitude_m for a in agents)
    transit = {agents[k].id: top + ASSEMBLE_STEP_M * (r + 1) for r, k in enumerate(order)}
    out: list[dict[str, tuple]] = [{}, {}, {}]
    for a in agents:
        here = tuple(float(v) for v in states[a.id].y)
        C = mission.C0 if a.is_leader else a.vehicle.model.C
        start = tuple(float(v) for v in C @ np.asarray(a.x0, float))
        out[0][a.id] = (*here, transit[a.id])
        out[1][a.id] = (*start, transit[a.id])
        out[2][a.id] = (*start, float(a.altitude_m))
    return out


def initial_states(mission, states: dict[str, StateMsg]) -> list[np.ndarray]:
    """Every follower's state from its published position and velocity (position-velocity
    profiles: ``[C; C A] x = [y; y']``), else its mission ``x0`` (the twin cannot know more)."""
    out = []
    for a in mission.followers:
        model = a.vehicle.model
        P = state_from_output(model)
        s = states[a.id]
        out.append(np.asarray(a.x0, float) if P is None or s.vel is None
                   else P @ np.concatenate([s.y, s.vel]))
    return out


def _predict_unraised(mission, d, states, t_end) -> Verdict:
    """:func:`predict` in a worker thread of the supervisor at the default policy: a twin of
    the whole fleet is computation, and the supervisor's threads run at the agents'
    real-time priority (:func:`gfmav.runtime.priority.raised_priority`), above the
    autopilots and stubs at the default one."""
    from gfmav.runtime.priority import normal_priority

    normal_priority()
    return predict(mission, d, states, t_end)


def predict(mission, d, states: dict[str, StateMsg], t_end: float | None = None) -> Verdict:
    """The twin from the measured followers' states: a refusal naming the first pair that
    leaves ``(D_CA,min, D_CM,max)``, or ``go``."""
    from gfmav.metrics import safety_events
    from gfmav.sampled_sim import simulate_sampled

    run = simulate_sampled(mission, d, t_end=t_end, initial_states=initial_states(mission, states))
    s = mission.safety.params
    events = sorted(safety_events(run), key=lambda e: e["t_start_s"])
    if events:
        e = events[0]
        i, j = e["pair"]
        bound = (f"D_CA,min {s.D_CA_min:g} m" if e["kind"] == "collision"
                 else f"D_CM,max {s.D_CM_max:g} m")
        return Verdict(False, f"pre-flight: from where the vehicles are, the twin brings "
                              f"{i} and {j} to {e['distance_m']:.2f} m at t = {e['t_start_s']:.1f} s "
                              f"({bound}; {len(events)} event(s) in {run.t[-1]:g} s); move the "
                              f"vehicles to the mission's starts (x0) and fly again")
    D = run.pair_distances()
    closest = float(np.nanmin(D)) if D.size else float("inf")
    return Verdict(True, f"pre-flight: go (the twin from where the vehicles are keeps every pair "
                         f"in the band for {run.t[-1]:g} s; closest {closest:.2f} m)")


class PreflightGate:
    """The supervisor's side: collect every agent's pre-start state, predict, publish; with
    ``assemble``, bring a refused start to the mission's starts first (module docstring).

    ``done`` is set once the verdict is known (:attr:`verdict`); it is then put on
    :func:`preflight_key` every :data:`PUBLISH_EVERY_S` until :meth:`close`."""

    def __init__(self, session, mission, d, log=print, t_end: float | None = None,
                 assemble: bool = False):
        self.mission, self.d, self.log, self.t_end = mission, d, log, t_end
        self.assemble = assemble
        self._ids = {a.id for a in mission.agents}
        self._states: dict[str, StateMsg] = {}
        self._where: dict[str, tuple[float, float, float, float]] = {}
        """Every agent's latest telemetry: north, east, altitude and when it came (monotonic)."""
        self._lock = threading.Lock()
        self._all_in = threading.Event()
        self._since = 0.0
        """States are taken from this wall time on (after an assembly: the new ones)."""
        self.verdict: Verdict | None = None
        self._current: Verdict | None = None
        self._pub = session.declare_publisher(preflight_key(mission.name))
        self._sub = session.declare_subscriber(all_state_key(mission.name), self._on_state)
        self._tele = session.declare_subscriber(all_telemetry_key(mission.name), self._on_telemetry) \
            if assemble else None

    def _on_state(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except PayloadError:
            return
        if not isinstance(msg, StateMsg) or msg.agent not in self._ids or msg.wall_s < self._since:
            return
        with self._lock:
            self._states[msg.agent] = msg
            if len(self._states) == len(self._ids):
                self._all_in.set()

    def _on_telemetry(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except PayloadError:
            return
        if isinstance(msg, TelemetryMsg) and msg.agent in self._ids and len(msg.y) == 2:
            with self._lock:
                self._where[msg.agent] = (msg.y[0], msg.y[1], msg.alt_m, time.monotonic())

    async def _states_now(self) -> dict[str, StateMsg]:
        while not self._all_in.is_set():
            await asyncio.sleep(0.05)
        with self._lock:
            return dict(self._states)

    async def _predict(self, states, say: bool = True) -> Verdict:
        t0 = time.monotonic()
        try:
            v = await asyncio.to_thread(_predict_unraised, self.mission, self.d, states,
                                        self.t_end)
        except GfmavError as e:
            v = Verdict(False, f"pre-flight: the twin could not be flown: {e}")
        self._took_s = time.monotonic() - t0
        if say:
            self.log(f"{v.line} [{self._took_s:.1f} s]")
        return v

    async def run(self) -> None:
        """Wait for every agent's state, predict (in a thread: a second or two of numpy),
        assemble when asked to and refused, then publish the verdict until cancelled."""
        publisher = asyncio.create_task(self._publish())
        try:
            states = await self._states_now()
            verdict = await self._predict(states)
            if not verdict.ok and self.assemble:
                verdict = await self._assemble(states, verdict)
            self.verdict = self._current = verdict
            self._unsubscribe()  # every agent's states at 50 Hz: not for this process to read
            await publisher
        finally:
            publisher.cancel()
            self._unsubscribe()

    def _unsubscribe(self) -> None:
        for sub in (self._sub, self._tele):
            if sub is not None:
                sub.undeclare()
        self._sub = self._tele = None

    async def _publish(self) -> None:
        while True:
            if self._current is not None:
                self._pub.put(self._current.encode())
            await asyncio.sleep(PUBLISH_EVERY_S)

    async def _assemble(self, states, refusal: Verdict) -> Verdict:
        """The three phases, then the check again from the new states."""
        plan = assembly_plan(self.mission, states)
        self.log(f"pre-flight: assembling instead (--assemble): climb to transit altitudes "
                 f"{ASSEMBLE_STEP_M:g} m apart, fly to the starts, descend")
        for phase, targets in enumerate(plan, start=1):
            name = PHASES[phase - 1]
            self._current = Verdict(False, f"pre-flight: assembling, phase {phase}/3 ({name})",
                                    phase, targets)
            t0 = time.monotonic()
            if not await self._reached(targets, t0):
                late = sorted(a for a in targets if not self._at(a, targets[a], t0))
                return Verdict(False, f"pre-flight: assembly phase {phase} ({name}) not reached "
                                      f"within {ASSEMBLE_PHASE_S:g} s by {', '.join(late)}; "
                                      f"the vehicles hold where they are")
            self.log(f"pre-flight: assembly phase {phase}/3 ({name}) done in "
                     f"{time.monotonic() - t0:.1f} s")
        # the check again, from states published after the descent
        with self._lock:
            self._since = time.time()
            self._states.clear()
            self._all_in.clear()
        verdict = await self._predict(await self._states_now(), say=False)
        final = Verdict(verdict.ok, verdict.line.replace("pre-flight: go", "pre-flight: go after assembly")
                        if verdict.ok else verdict.line.replace("pre-flight:", "pre-flight: after assembly:"))
        self.log(f"{final.line} [{self._took_s:.1f} s]")
        return final

    def _at(self, agent: str, target, since: float) -> bool:
        w = self._where.get(agent)
        return w is not None and w[3] > since and math.hypot(w[0] - target[0], w[1] - target[1]) \
            <= ASSEMBLE_TOL_M and abs(w[2] - target[2]) <= ASSEMBLE_TOL_M

    async def _reached(self, targets, t0: float) -> bool:
        """Every agent at its target for ASSEMBLE_SETTLE_S, or False after ASSEMBLE_PHASE_S."""
        settled_since = None
        while time.monotonic() - t0 < ASSEMBLE_PHASE_S:
            with self._lock:
                there = all(self._at(a, xyz, t0) for a, xyz in targets.items())
            now = time.monotonic()
            if not there:
                settled_since = None
            elif settled_since is None:
                settled_since = now
            elif now - settled_since >= ASSEMBLE_SETTLE_S:
                return True
            await asyncio.sleep(0.1)
        return False

    def close(self) -> None:
        self._pub.undeclare()


class VerdictFollower:
    """An agent's side: the supervisor's latest verdict as it changes (assembly phases, then
    the final one)."""

    def __init__(self, session, mission: str) -> None:
        self.latest: Verdict | None = None
        self._arrived = threading.Event()

        def on(sample):
            try:
                self.latest = Verdict.decode(sample.payload.to_bytes())
                self._arrived.set()
            except (ValueError, UnicodeDecodeError):
                pass
        self._key = preflight_key(mission)
        self._sub = session.declare_subscriber(self._key, on)

    async def first(self, timeout_s: float) -> Verdict:
        deadline = time.monotonic() + timeout_s
        while not self._arrived.is_set():
            if time.monotonic() > deadline:
                raise GfmavError(f"pre-flight: no verdict from the supervisor on "
                                 f"{self._key} within {timeout_s:g} s")
            await asyncio.sleep(0.05)
        return self.latest

    def close(self) -> None:
        self._sub.undeclare()
