"""Stub vehicles of one profile integrated as arrays: the hot path of a large fleet.

A :class:`Fleet` takes over the stepping of every vehicle of one profile on a
:class:`sim_stub.server.StubServer` (``StubServer(fleet=True)``, ``python -m sim_stub
--count N``). Each vehicle is in one of two representations, handed over explicitly:

- **a row** of the fleet's arrays while it is in steady external flight: armed, in the air,
  in its external mode (OFFBOARD, GUIDED) flying a setpoint that carries the profile's input
  itself (a velocity, acceleration or attitude setpoint), no plan, no transfer, no
  signing, no second link. Then one physics step of all such vehicles is
  one array operation: the exact zero-order hold ``x ← Ad x + Bd u`` of the profile's model
  (the same ``zoh`` map the vehicle uses; a setpoint that arrived within a step splits it,
  as :meth:`sim_stub.physics.VehiclePhysics.sync_to` does), the altitude's rate-limited lag,
  and the 50 Hz streams (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE) encoded as
  MAVLink 2 frames row-wise (payloads as a numpy record array, trailing zeros trimmed,
  X.25 CRC over all rows at once). Its other streams (HEARTBEAT, SYS_STATUS, ...) fall due a
  few times a second and are built by the vehicle itself from its synced state.
- **the vehicle object** itself otherwise: every datagram it receives, every mode, command
  and transfer, takeoff, landing, failsafe. The fleet writes the row back into the vehicle
  (:meth:`Fleet.leave`) before anything reads or changes it, steps it with its own
  :meth:`~sim_stub.physics.VehiclePhysics._step`, and takes it back as a row once it is in
  steady flight again.

So the rules stay in one place (:mod:`sim_stub.vehicle`, :mod:`sim_stub.flavours`): a row
is a vehicle for which those rules, at this step, reduce to the array update. When a row's
setpoint would time out (the flavour's :meth:`~sim_stub.flavours.Flavour.setpoint_timeout`:
PX4's COM_OF_LOSS_T, ArduPilot's GUID_TIMEOUT) or it would come down to the ground, it
leaves before that step and the vehicle's own step carries out the rule.

All vehicles of a fleet share its step count: the fleet advances them together, and a
datagram first brings the whole fleet to its arrival time.

The arrays, the hand-over between a row and its vehicle and the rows' physics are here
(:class:`Fleet`); what the rows send and receive is in :mod:`sim_stub.fleet_messaging`
(:class:`~sim_stub.fleet_messaging.RowMessaging`, a base class of :class:`Fleet`), the
row-wise MAVLink frames in :mod:`sim_stub.fleet_frames`. This module may import those two,
:mod:`gfmav.core.dynamics`, :mod:`gfmav.mavlink`, :mod:`sim_stub.modes`,
:mod:`sim_stub.physics` and :mod:`sim_stub.vehicle`; :mod:`sim_stub.endpoints` only under
``TYPE_CHECKING`` (the server, which imports this module, makes the endpoints).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from gfmav.core.dynamics import _phis, zoh
from gfmav.mavlink.codec import mavlink2 as ml
from sim_stub.fleet_frames import VECTOR_STREAMS, FrameEncoder, x25_crc
from sim_stub.fleet_messaging import RowMessaging
from sim_stub.modes import Behaviour
from sim_stub.physics import Setpoint
from sim_stub.vehicle import AIR_M

if TYPE_CHECKING:
    from sim_stub.endpoints import VehicleEndpoint

__all__ = ["Fleet", "FrameEncoder", "VECTOR_STREAMS", "x25_crc"]


class Fleet(RowMessaging):
    """The vehicles of ``endpoints`` (one profile, one physics rate, one flavour) stepped
    together, in steady flight as rows of arrays (see the module docstring).

    ``fast_steps`` counts vehicle-steps integrated as rows, ``slow_steps`` those stepped
    by the vehicle itself, ``handovers`` the times a vehicle left its row.
    """

    def __init__(self, endpoints: list[VehicleEndpoint]):
        if not endpoints:
            raise ValueError("a fleet needs at least one vehicle")
        self.endpoints = list(endpoints)
        self.vehicles = [ep.vehicle for ep in self.endpoints]
        v0 = self.vehicles[0]
        for v in self.vehicles:
            if v.profile is not v0.profile or v.dt != v0.dt or type(v.flavour) is not type(v0.flavour):
                raise ValueError(f"{v.name}: a fleet holds vehicles of one profile, physics "
                                 f"rate and autopilot ({v0.name}: {v0.profile.name})")
            if v.steps != v0.steps:
                raise ValueError(f"{v.name}: the vehicles of a fleet start at one step")
        for i, ep in enumerate(self.endpoints):
            ep.fleet, ep.fleet_index = self, i
        self.dt = v0.dt
        self.steps = v0.steps
        N, n = len(self.vehicles), v0.profile.model.n
        self._A, self._B = v0._A, v0._B
        self._AdT, self._BdT = v0._Ad.T.copy(), v0._Bd.T.copy()
        self._prop = v0._prop
        if self._prop.ok:
            self._VB = self._prop.Vi @ self._B
        self._CT, self._CAT, self._CBT = v0._C.T.copy(), v0._CA.T.copy(), v0._CB.T.copy()
        self._decay = v0._alt_decay
        self._climb_step = v0.profile.limits.climb_m_s * self.dt
        self._attitude_input = v0.profile.input == "attitude"

        self.fast = np.zeros(N, dtype=bool)
        self.detached = np.zeros(N, dtype=bool)
        self.MOVING = np.zeros(N, dtype=bool)
        """Rows in flight (the others are idle on the ground: state held, input zero)."""
        self.X = np.zeros((N, n))
        self.U = np.zeros((N, 2))
        self.UC = np.zeros((N, 2))
        """The setpoint's input within the limits (what ``_control`` and ``_clamp_u`` give)."""
        self.ALT, self.ALT_T, self.RATE = np.zeros(N), np.zeros(N), np.zeros(N)
        self.ALT_SP = np.full(N, math.nan)
        self.CLIMB = np.full(N, math.nan)
        self.XT = np.zeros(N)
        self.YAW = np.zeros(N)
        self.LOSS_T0, self.LOSS_LIMIT = np.zeros(N), np.full(N, math.inf)
        self.ENTRY = np.zeros(N, dtype=np.int64)
        self.HOME = np.array([v.home_ne for v in self.vehicles], dtype=float).reshape(N, 2)
        self.SYSID = np.array([v.system_id for v in self.vehicles], dtype=np.uint8)
        self.LAT0 = np.array([v.plane.origin.lat_deg for v in self.vehicles])
        self.LON0 = np.array([v.plane.origin.lon_deg for v in self.vehicles])
        self.ALT0 = np.array([v.plane.origin.alt_m for v in self.vehicles])
        self.DPM = np.array([v._deg_per_m for v in self.vehicles], dtype=float).reshape(N, 2)
        self.next_due = {mid: np.full(N, math.inf) for mid in VECTOR_STREAMS}
        self.interval = {mid: np.full(N, math.inf) for mid in VECTOR_STREAMS}
        self.OTHER_DUE = np.full(N, math.inf)
        self.SEQ = np.zeros(N, dtype=np.uint8)
        """A row's next MAVLink sequence number (its codec's, handed back on sync)."""
        self.SENT = np.zeros(N, dtype=np.int64)
        """Frames a row sent since its last sync (added to its counters then)."""
        self._sendto: list = [None] * N
        self.TAKEN = np.zeros(N, dtype=np.int64)
        """Setpoints a row took in batches since its last sync (added to its counters then)."""
        self.TCLOCK = np.zeros(N)
        """A row's ``_t_clock``: the latest arrival time of a datagram (TIMESYNC)."""
        self.STAMP = np.full(N, math.nan)
        """A row's latest controller stamp since its last sync (NaN: none)."""
        self.STAMP0 = np.full(N, -math.inf)
        """The vehicle's ``stamp_t`` when the row was last synced (-inf: none)."""
        self.GATE_RESET = np.zeros(N, dtype=bool)
        self.SEQ2 = np.zeros(N, dtype=np.uint8)
        """The sequence number of a row's GCS link (its own MAVLink instance), if it has one."""
        self._gcs: list = [None] * N
        self.SP_T = np.zeros(N)
        """Simulated time a row's latest batched setpoint was taken (``Setpoint.t``)."""
        self.SP_DIRTY = np.zeros(N, dtype=bool)
        """Rows whose setpoint came in a batch (the vehicle's ``target`` is rebuilt on sync)."""
        self._velocity_input = v0.profile.input == "velocity"
        self._speed = v0.profile.limits.speed_m_s
        self._climb = v0.profile.limits.climb_m_s
        self._masks: dict[int, bool | None] = {}
        self._spt = FrameEncoder(ml.MAVLink_set_position_target_local_ned_message)
        self._socks: list = [None] * N
        self._epoll = None
        self._loop = None
        self._fd_index: dict[int, int] = {}
        self.batched_setpoints = 0
        """Setpoints taken as rows of a batch (the others went to the vehicle itself)."""
        self.fast_steps = 0
        self.slow_steps = 0
        self.handovers = 0

    # hand-over -------------------------------------------------------------------------
    def eligible(self, i: int) -> bool:
        """Whether vehicle ``i``'s rules reduce to the array step now: in steady external
        flight (a moving row) or disarmed on the ground with nothing to time out (an idle
        row)."""
        v, ep = self.vehicles[i], self.endpoints[i]
        if not (v.plan is None and v.missions.upload is None
                and self._links_ok(ep) and ep.codec.signing is None and self._socks[i] is not None
                and v.steps == self.steps):
            return False
        if not v.armed:
            return v.alt_m == 0.0 and v.flavour.setpoint_timeout(v) is None
        sp = v.target
        return (v.behaviour is Behaviour.EXTERNAL and v.in_air and sp is not None
                and sp.u is not None and sp.pos_ne is None)

    @staticmethod
    def _links_ok(ep) -> bool:
        """A row sends on its UDP port and on at most one GCS link (PX4); a TCP port may be
        served while no client is connected."""
        gcs = 0
        for link in ep.links:
            if hasattr(link, "connections"):
                if link.connections:
                    return False
            else:
                gcs += 1
        return gcs <= 1

    def enter(self, i: int) -> None:
        """Vehicle ``i`` becomes a row."""
        v = self.vehicles[i]
        self.X[i] = v.x
        self.U[i] = v.u
        self.MOVING[i] = v.armed
        if v.armed:
            sp = v.target
            self.UC[i] = v._clamp_u(sp.u)
            self.ALT_SP[i] = math.nan if sp.alt_m is None else sp.alt_m
            self.CLIMB[i] = math.nan if sp.climb_m_s is None else sp.climb_m_s
        else:
            self.UC[i] = 0.0
            self.ALT_SP[i] = self.CLIMB[i] = math.nan
        self.ALT[i], self.ALT_T[i], self.RATE[i] = v.alt_m, v.alt_target_m, v.alt_rate_m_s
        self.XT[i] = v._x_t
        self.YAW[i] = v.yaw_rad
        loss = v.flavour.setpoint_timeout(v)
        self.LOSS_T0[i], self.LOSS_LIMIT[i] = (0.0, math.inf) if loss is None else loss
        self.ENTRY[i] = self.steps
        ep = self.endpoints[i]
        self.SEQ[i] = ep.codec.mav.seq
        self.SENT[i] = 0
        self.TAKEN[i] = 0
        self.TCLOCK[i] = v._t_clock
        self.STAMP[i] = math.nan
        self.STAMP0[i] = -math.inf if v.stamp_t is None else v.stamp_t
        self.GATE_RESET[i] = False
        self._gcs[i] = next((ln for ln in ep.links if not hasattr(ln, "connections")), None)
        if self._gcs[i] is not None:
            self.SEQ2[i] = self._gcs[i].codec.mav.seq
        for mid in VECTOR_STREAMS:
            if mid in v._next_due:
                self.next_due[mid][i] = v._next_due.pop(mid)
                self.interval[mid][i] = v.streams[mid]
            else:
                self.next_due[mid][i] = self.interval[mid][i] = math.inf
        v._earliest_due = min(v._next_due.values(), default=math.inf)
        self.OTHER_DUE[i] = v._earliest_due
        self.fast[i] = True

    def sync(self, i: int) -> None:
        """Write row ``i`` into its vehicle (it stays a row)."""
        v = self.vehicles[i]
        if self.SP_DIRTY[i]:
            vel = self.UC[i].copy()
            v.target = Setpoint(t=float(self.SP_T[i]), vel_ne=vel, u=vel.copy(),
                                climb_m_s=float(self.CLIMB[i]), times_out=True)
            v.last_setpoint_t = float(self.SP_T[i])
            self.SP_DIRTY[i] = False
        v.x = self.X[i].copy()
        v.u = self.U[i].copy()
        v.alt_m, v.alt_target_m = float(self.ALT[i]), float(self.ALT_T[i])
        v.alt_rate_m_s = float(self.RATE[i])
        v._x_t = float(self.XT[i])
        v.counters.physics_steps += self.steps - int(self.ENTRY[i])
        self.ENTRY[i] = self.steps
        mav = self.endpoints[i].codec.mav
        mav.seq = int(self.SEQ[i])
        if self._gcs[i] is not None:
            self._gcs[i].codec.mav.seq = int(self.SEQ2[i])
        sent = int(self.SENT[i])
        mav.total_packets_sent += sent
        v.counters.tx_messages += sent
        self.SENT[i] = 0
        taken = int(self.TAKEN[i])
        if taken:
            v.counters.rx_messages += taken
            v.counters.setpoints += taken
            self.TAKEN[i] = 0
        v._t_clock = max(v._t_clock, float(self.TCLOCK[i]))
        if not math.isnan(self.STAMP[i]):
            if self.GATE_RESET[i]:
                v._gate_released = False
            v.stamp_t = float(self.STAMP[i])
            self.STAMP0[i] = v.stamp_t
            self.STAMP[i] = math.nan
            self.GATE_RESET[i] = False
        v.steps = self.steps
        v.t = self.steps * self.dt
        v._t_requested = max(v._t_requested, v.t)

    def leave(self, i: int) -> None:
        """Row ``i`` becomes its vehicle again (before anything reads or changes it)."""
        if not self.fast[i]:
            return
        self.sync(i)
        v = self.vehicles[i]
        for mid in VECTOR_STREAMS:
            if self.interval[mid][i] != math.inf:
                v._next_due[mid] = float(self.next_due[mid][i])
        v._earliest_due = min(v._next_due.values(), default=math.inf)
        self.fast[i] = False
        self.handovers += 1

    def gate_t(self, i: int) -> float:
        """Row ``i``'s lockstep gate (:meth:`sim_stub.vehicle.StubVehicle.gate_t` on the row's
        stamps: a moving row is armed in its external mode; an idle one holds nothing)."""
        v = self.vehicles[i]
        hold = v.lockstep_hold_s
        if hold is None or not self.MOVING[i]:
            return math.inf
        stamp = self.STAMP[i] if not math.isnan(self.STAMP[i]) else self.STAMP0[i]
        if stamp == -math.inf or (v._gate_released and not self.GATE_RESET[i]):
            return math.inf
        return float(stamp) + hold

    def reconsider(self, i: int) -> None:
        """After the vehicle itself handled something: a row again if it may be one."""
        if not self.fast[i] and not self.detached[i] and self.eligible(i):
            self.enter(i)

    def detach(self, i: int) -> None:
        """Vehicle ``i`` leaves the fleet for good (a reboot restarts its clock): the server
        steps it on its own from now on; its socket is still read here."""
        self.leave(i)
        self.detached[i] = True
        ep = self.endpoints[i]
        ep.fleet, ep.fleet_index = None, -1

    def sync_all(self) -> None:
        for i in np.flatnonzero(self.fast):
            self.sync(int(i))

    # time ------------------------------------------------------------------------------
    def advance_to(self, t: float) -> None:
        """Run every physics step of every vehicle up to simulated time ``t``."""
        target = int(math.floor(float(t) / self.dt + 1e-6))
        while self.steps < target:
            self._step()

    def _step(self) -> None:
        dt = self.dt
        t_old, t_new = self.steps * dt, (self.steps + 1) * dt
        rows = np.flatnonzero(self.fast)
        idx = rows[self.MOVING[rows]]
        if idx.size:
            # leave before the step whose start trips the setpoint timeout (check_setpoint_loss)
            trip = t_old - self.LOSS_T0[idx] > self.LOSS_LIMIT[idx]
            # the altitude step of sim_stub.physics._step_altitude in external flight
            old, at = self.ALT[idx], self.ALT_T[idx]
            sp_alt, climb = self.ALT_SP[idx], self.CLIMB[idx]
            at = np.where(np.isnan(sp_alt), np.where(np.isnan(climb), at, at + climb * dt), sp_alt)
            at = np.maximum(at, 0.0)
            new = at + (old - at) * self._decay
            alt = np.maximum(0.0, np.minimum(old + self._climb_step,
                                             np.maximum(old - self._climb_step, new)))
            ground = alt <= AIR_M       # not moving after this altitude step: the vehicle's
            out = trip | ground
            if out.any():
                for i in idx[out]:
                    self.leave(int(i))
                keep = ~out
                idx, old, at, alt = idx[keep], old[keep], at[keep], alt[keep]
            self.ALT_T[idx], self.ALT[idx] = at, alt
            self.RATE[idx] = (alt - old) / dt
            self._step_rows(idx, t_new)
        idle = rows[~self.MOVING[rows]]
        if idle.size:             # disarmed on the ground: held, no input, altitude 0
            self.U[idle] = 0.0
            self.XT[idle] = t_new
        for i in np.flatnonzero(~self.fast & ~self.detached):
            v = self.vehicles[i]
            v._step()
            self.slow_steps += 1
            if v.outbox:
                self.endpoints[i].flush()
        self.steps += 1
        rows = np.flatnonzero(self.fast)
        self.fast_steps += rows.size
        if rows.size:
            self._emit_rows(rows, t_new)
        for i in np.flatnonzero(~self.fast & ~self.detached):
            self.reconsider(int(i))

    def _step_rows(self, idx: np.ndarray, t_new: float) -> None:
        """The zero-order-hold step of rows ``idx`` up to ``t_new``."""
        X, UC = self.X[idx], self.UC[idx]
        h = t_new - self.XT[idx]
        whole = np.abs(h - self.dt) < 1e-12
        new = np.empty_like(X)
        new[whole] = X[whole] @ self._AdT + UC[whole] @ self._BdT
        if not whole.all():
            part = ~whole
            new[part] = self._propagate(X[part], UC[part], np.maximum(h[part], 0.0))
        finite = np.isfinite(np.einsum("ij,ij->i", new, new))
        if not finite.all():
            for i in idx[~finite]:
                self.vehicles[int(i)].counters.nonfinite_state += 1
            new[~finite] = X[~finite]
            UC = np.where(finite[:, None], UC, self.U[idx])
        self.X[idx] = new
        self.U[idx] = UC
        self.XT[idx] = t_new

    def _propagate(self, X: np.ndarray, U: np.ndarray, h: np.ndarray) -> np.ndarray:
        """``Ad(h) x + Bd(h) u`` row by row, each over its own ``h``."""
        p = self._prop
        if p.ok:
            z = p.lam[None, :] * h[:, None]
            ez, p1, _ = _phis(z)
            Vix = X @ p.Vi.T
            VBu = U @ self._VB.T
            return ((ez * Vix + (h[:, None] * p1) * VBu) @ p.V.T).real
        out = np.empty_like(X)
        for r in range(len(h)):
            Ad, Bd = zoh(self._A, self._B, float(h[r]))
            out[r] = Ad @ X[r] + Bd @ U[r]
        return out
