"""What an agent tells the others: its state for its neighbours (every tick), its telemetry for
the monitor (every :data:`TELEMETRY_EVERY` ticks), its safety events, its refusals of
neighbours' states, and its tick log's lines.

:class:`Publishing` is a part of :class:`gfmav.runtime.agent.AgentProcess`.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import orjson

from gfmav.bus.payload import StateMsg, TelemetryMsg
from gfmav.core.sampled import Peer
from gfmav.errors import GfmavError

TELEMETRY_EVERY = 5
"""Telemetry goes out every 5th tick (10 Hz at 50 Hz)."""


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



class Publishing:
    """The bus side of :class:`gfmav.runtime.agent.AgentProcess` (see the module)."""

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
        if self.mission.safety.vertical == "slots" and self.vehicle.sample is not None:
            # followers in altitude slots: a pair is as far apart as in three dimensions
            alt = float(self.vehicle.sample.alt_m)
            Ds = [D if p.alt_m is None else math.hypot(D, alt - p.alt_m)
                  for D, (_, p) in zip(Ds, others, strict=True)]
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
                plan=None if plan is None else (plan.t_s, plan.y, plan.vel),
                alt_m=float(v.sample.alt_m) if self.mission.safety.vertical == "slots" else None))
        except GfmavError as e:
            self.log(f"state not published: {e}")

    def _warning(self) -> str | None:
        """The telemetry's one-line warning: the worst thing wrong now."""
        if self.override is not None:
            return f"operator override: {self.override}"[:64]
        if not self.follow.following:
            return "not following its setpoints"
        recent = [n for n, t in self._refusal_said.items() if time.monotonic() - t < 5.0]
        if recent:
            return f"refusing states of {', '.join(recent)}"[:64]
        if self.alt_offset_m:
            # not a fault: the monitor shows it beside the mode while the slot is flown
            return f"vertical separation: slot {self.alt_offset_m:+g} m"
        return None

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
