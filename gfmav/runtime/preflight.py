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
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from dataclasses import dataclass

import numpy as np

from gfmav.bus.keys import all_state_key, check_name
from gfmav.bus.payload import PayloadError, StateMsg, decode
from gfmav.core.dynamics import state_from_output
from gfmav.errors import GfmavError

__all__ = ["Verdict", "preflight_key", "predict", "PreflightGate", "wait_verdict"]

PUBLISH_EVERY_S = 0.2
"""The verdict is put again at this interval until the run ends (an agent may subscribe late)."""


def preflight_key(mission: str) -> str:
    """Key of the supervisor's verdict: ``gfmav/<mission>/preflight``."""
    return f"gfmav/{check_name(mission, 'mission')}/preflight"


@dataclass(frozen=True)
class Verdict:
    ok: bool
    line: str
    """``go`` with the closest approach and widest spread predicted, or the refusal."""

    def encode(self) -> bytes:
        return json.dumps({"ok": self.ok, "line": self.line}).encode()

    @staticmethod
    def decode(data: bytes) -> Verdict:
        doc = json.loads(bytes(data))
        if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool) \
                or not isinstance(doc.get("line"), str):
            raise ValueError("not a pre-flight verdict")
        return Verdict(doc["ok"], doc["line"][:400])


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
    """The supervisor's side: collect every agent's pre-start state, predict, publish.

    ``done`` is set once the verdict is known (:attr:`verdict`); it is then put on
    :func:`preflight_key` every :data:`PUBLISH_EVERY_S` until :meth:`close`."""

    def __init__(self, session, mission, d, log=print, t_end: float | None = None):
        self.mission, self.d, self.log, self.t_end = mission, d, log, t_end
        self._ids = {a.id for a in mission.agents}
        self._states: dict[str, StateMsg] = {}
        self._lock = threading.Lock()
        self._all_in = threading.Event()
        self.verdict: Verdict | None = None
        self._pub = session.declare_publisher(preflight_key(mission.name))
        self._sub = session.declare_subscriber(all_state_key(mission.name), self._on_state)

    def _on_state(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except PayloadError:
            return
        if not isinstance(msg, StateMsg) or msg.agent not in self._ids:
            return
        with self._lock:
            self._states[msg.agent] = msg
            if len(self._states) == len(self._ids):
                self._all_in.set()

    async def run(self) -> None:
        """Wait for every agent's state, predict (in a thread: a second or two of numpy),
        then publish the verdict until cancelled."""
        while not self._all_in.is_set():
            await asyncio.sleep(0.05)
        with self._lock:
            states = dict(self._states)
        self._sub.undeclare()
        t0 = time.monotonic()
        try:
            self.verdict = await asyncio.to_thread(predict, self.mission, self.d, states, self.t_end)
        except GfmavError as e:
            self.verdict = Verdict(False, f"pre-flight: the twin could not be flown: {e}")
        self.log(f"{self.verdict.line} [{time.monotonic() - t0:.1f} s]")
        data = self.verdict.encode()
        while True:
            self._pub.put(data)
            await asyncio.sleep(PUBLISH_EVERY_S)

    def close(self) -> None:
        self._pub.undeclare()


async def wait_verdict(session, mission: str, timeout_s: float) -> Verdict:
    """An agent's side: the supervisor's verdict, or a :class:`GfmavError` after ``timeout_s``."""
    got: list[Verdict] = []
    arrived = threading.Event()

    def on(sample):
        try:
            got.append(Verdict.decode(sample.payload.to_bytes()))
            arrived.set()
        except (ValueError, UnicodeDecodeError):
            pass

    sub = session.declare_subscriber(preflight_key(mission), on)
    try:
        deadline = time.monotonic() + timeout_s
        while not arrived.is_set():
            if time.monotonic() > deadline:
                raise GfmavError(f"pre-flight: no verdict from the supervisor on "
                                 f"{preflight_key(mission)} within {timeout_s:g} s")
            await asyncio.sleep(0.05)
        return got[0]
    finally:
        sub.undeclare()
