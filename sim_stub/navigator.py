"""What the autopilot flies by itself: mission items, return to launch, as a list of legs.

A :class:`Plan` is a list of :class:`Leg` s, each a target point (mission-frame north/east,
altitude above home) reached within an acceptance radius, then held for a while; a landing
leg ends on touchdown. The vehicle (:mod:`sim_stub.vehicle`) flies the current leg's target
with its position tracker and altitude lag, and calls :meth:`Plan.step` after each physics
step; the step answers with the events a MAVLink autopilot reports (an item reached, the
current item changed, a speed change, the end). Pure: numbers in, events out.

The builders follow the autopilots' navigators:

- :func:`px4_rtl_legs`: PX4 RTL (``src/modules/navigator/rtl.cpp``, ``rtl_direct.cpp``):
  climb to the return altitude, fly home, descend to RTL_DESCEND_ALT, loiter
  RTL_LAND_DELAY, land.
- :func:`copter_rtl_legs`: ArduCopter RTL (``ArduCopter/mode_rtl.cpp``): climb, return,
  loiter RTL_LOIT_TIME over home, final descent/land.
- :func:`mission_legs`: NAV_WAYPOINT/TAKEOFF/LAND/LOITER_TIME/DO_CHANGE_SPEED/RTL items
  (PX4 ``mission_block.cpp``, ArduCopter ``mode_auto.cpp``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gfmav.mavlink.codec import mavlink2 as ml
from sim_stub.mission import RELATIVE_FRAMES, MissionItem

__all__ = ["Leg", "Plan", "px4_return_alt", "copter_return_alt", "px4_rtl_legs",
           "copter_rtl_legs", "mission_legs"]


@dataclass(frozen=True)
class Leg:
    """One piece of an automatic flight."""

    pos_ne: np.ndarray | None = None
    """Mission-frame north/east target, m (``None``: where the leg began)."""
    alt_m: float | None = None
    """Altitude target above home, m (``None``: keep the altitude)."""
    acceptance_m: float = 1.0
    """Horizontal distance within which the target counts as reached, m."""
    hold_s: float = 0.0
    """Time to stay once reached (``inf``: for ever), s."""
    land: bool = False
    """Descend at the landing speed; reached on touchdown."""
    seq: int | None = None
    """The mission item this leg flies (reported reached)."""
    speed_m_s: float | None = None
    """A speed change taking effect when the leg begins (DO_CHANGE_SPEED), m/s."""
    rtl: bool = False
    """A return-to-launch item: the flavour takes over."""


class Plan:
    """Legs flown one after the other.

    Parameters
    ----------
    legs : list of Leg
    alt_acceptance_m : float
        Altitude error within which an altitude target counts as reached, m.
    """

    def __init__(self, legs: list[Leg], alt_acceptance_m: float = 0.8, name: str = ""):
        self.legs = list(legs)
        self.alt_acceptance_m = float(alt_acceptance_m)
        self.name = name
        self.index = 0
        self._start_ne: np.ndarray | None = None
        self._reached_t: float | None = None

    @property
    def leg(self) -> Leg | None:
        return self.legs[self.index] if self.index < len(self.legs) else None

    @property
    def done(self) -> bool:
        return self.index >= len(self.legs)

    def target_ne(self, here_ne: np.ndarray) -> np.ndarray:
        """Where to fly now (the end of the plan: where it ended)."""
        leg = self.leg
        if leg is not None and leg.pos_ne is not None:
            return leg.pos_ne
        if self._start_ne is None:
            self._start_ne = np.array(here_ne, dtype=float)
        return self._start_ne

    def step(self, t: float, here_ne: np.ndarray, alt_m: float, landed: bool) -> list[tuple]:
        """Advance after a physics step; the events ``("speed", v)``, ``("current", seq)``,
        ``("reached", seq)``, ``("rtl", seq)``, ``("done", None)``."""
        events: list[tuple] = []
        while (leg := self.leg) is not None:
            if self._start_ne is None:
                self._start_ne = np.array(here_ne, dtype=float)
                if leg.seq is not None:
                    events.append(("current", leg.seq))
                if leg.speed_m_s is not None:
                    events.append(("speed", leg.speed_m_s))
                if leg.rtl:
                    events.append(("rtl", leg.seq))
                    return events
            if not self._arrived(leg, here_ne, alt_m, landed):
                self._reached_t = None
                return events
            if self._reached_t is None:
                self._reached_t = t
                if leg.seq is not None and leg.speed_m_s is None:
                    events.append(("reached", leg.seq))
            if t - self._reached_t < leg.hold_s - 1e-9:
                return events
            self.index += 1
            self._start_ne = None
            self._reached_t = None
            if self.done:
                events.append(("done", None))
        return events

    def _arrived(self, leg: Leg, here_ne, alt_m: float, landed: bool) -> bool:
        if leg.speed_m_s is not None and leg.pos_ne is None and leg.alt_m is None:
            return True
        if leg.land:
            return landed
        target = self.target_ne(here_ne)
        if math.hypot(*(np.asarray(here_ne) - target)) > leg.acceptance_m:
            return False
        return leg.alt_m is None or abs(alt_m - leg.alt_m) <= self.alt_acceptance_m


# return to launch -------------------------------------------------------------------------
def px4_return_alt(dist_m: float, alt_m: float, return_alt_m: float, cone_deg: float,
                   min_dist_m: float, acc_rad_m: float) -> float:
    """PX4's return altitude above home, ``RTL::calculate_return_alt_from_cone_half_angle``
    (``src/modules/navigator/rtl.cpp``): RTL_RETURN_ALT, lowered inside the cone of half
    angle RTL_CONE_ANG within RTL_MIN_DIST of home (never below 2 NAV_ACC_RAD), and never
    below the current altitude."""
    if cone_deg <= 0:
        return max(alt_m, return_alt_m)
    alt = return_alt_m
    if dist_m <= acc_rad_m:
        alt = 2.0 * dist_m
    else:
        if dist_m <= min_dist_m:
            alt = min(dist_m / math.tan(math.radians(min(max(cone_deg, 1.0), 89.0))), alt)
        alt = max(alt, 2.0 * acc_rad_m)
    return alt_m if alt < alt_m else min(alt, return_alt_m)


def px4_rtl_legs(here_ne, alt_m: float, home_ne, *, return_alt_m: float, descend_alt_m: float,
                 cone_deg: float, min_dist_m: float, acc_rad_m: float,
                 land_delay_s: float) -> list[Leg]:
    """PX4 RTL to home (``RTL_TYPE`` 0): climb (if below the return altitude) where it is,
    fly home at that altitude, descend to RTL_DESCEND_ALT, wait RTL_LAND_DELAY (< 0: for
    ever, no landing), land."""
    here, home = np.asarray(here_ne, float), np.asarray(home_ne, float)
    dist = float(math.hypot(*(home - here)))
    ret = px4_return_alt(dist, alt_m, return_alt_m, cone_deg, min_dist_m, acc_rad_m)
    legs = []
    if alt_m < ret - 1e-6:
        legs.append(Leg(alt_m=ret, acceptance_m=math.inf))
    legs.append(Leg(pos_ne=home, alt_m=ret, acceptance_m=acc_rad_m))
    loiter_alt = min(ret, descend_alt_m)
    if land_delay_s < 0:
        return legs + [Leg(pos_ne=home, alt_m=loiter_alt, acceptance_m=acc_rad_m,
                           hold_s=math.inf)]
    if loiter_alt < ret or land_delay_s > 0:
        legs.append(Leg(pos_ne=home, alt_m=loiter_alt, acceptance_m=acc_rad_m,
                        hold_s=land_delay_s))
    legs.append(Leg(pos_ne=home, land=True))
    return legs


def copter_return_alt(dist_m: float, alt_m: float, rtl_alt_m: float, cone_slope: float,
                      climb_min_m: float = 0.0) -> float:
    """ArduCopter ``ModeRTL::compute_return_target`` (``ArduCopter/mode_rtl.cpp``): RTL_ALT
    (at least RTL_CLIMB_MIN above the current altitude), capped by the cone
    ``dist x RTL_CONE_SLOPE`` (slopes below 0.5 disable it; at least RTL_ABS_MIN_CLIMB,
    2.5 m, above the current altitude), and never below the current altitude."""
    target = max(rtl_alt_m, alt_m + climb_min_m)
    if cone_slope >= 0.5:
        target = min(target, max(dist_m * cone_slope, alt_m + 2.5))
    return max(target, alt_m)


def copter_rtl_legs(here_ne, alt_m: float, home_ne, *, rtl_alt_m: float, cone_slope: float,
                    loiter_s: float, alt_final_m: float, radius_m: float) -> list[Leg]:
    """ArduCopter RTL: InitialClimb, ReturnHome, LoiterAtHome (RTL_LOIT_TIME), then
    FinalDescent to RTL_ALT_FINAL (> 0, where it stays) or Land."""
    here, home = np.asarray(here_ne, float), np.asarray(home_ne, float)
    ret = copter_return_alt(float(math.hypot(*(home - here))), alt_m, rtl_alt_m, cone_slope)
    legs = []
    if alt_m < ret - 1e-6:
        legs.append(Leg(alt_m=ret, acceptance_m=math.inf))
    legs.append(Leg(pos_ne=home, alt_m=ret, acceptance_m=radius_m, hold_s=loiter_s))
    if alt_final_m > 0:
        return legs + [Leg(pos_ne=home, alt_m=alt_final_m, acceptance_m=radius_m,
                           hold_s=math.inf)]
    return legs + [Leg(pos_ne=home, land=True)]


# missions ------------------------------------------------------------------------------------
def mission_legs(items: list[MissionItem], start_seq: int, to_ne: Callable, home_amsl_m: float,
                 *, default_acceptance_m: float, takeoff_alt_m: float | None,
                 use_item_acceptance: bool = True) -> list[Leg]:
    """Legs of the mission items from ``start_seq`` on.

    ``to_ne(lat_deg, lon_deg)`` gives the mission-frame point; altitudes are above home
    (MAV_FRAME_GLOBAL*_RELATIVE_ALT) or AMSL. NAV_WAYPOINT: its point, acceptance radius
    ``param2`` when > 0 (PX4; ``use_item_acceptance`` False: always the default, ArduCopter's
    WPNAV_RADIUS), hold ``param1`` s. NAV_TAKEOFF: climb where the vehicle is. NAV_LAND: fly
    to its point (0/0: here), land. NAV_LOITER_TIME: hold ``param1`` s; LOITER_UNLIM: for
    ever. DO_CHANGE_SPEED: ``param2`` m/s when > 0. NAV_RETURN_TO_LAUNCH: hand over to RTL.
    Other commands are passed at once. ``takeoff_alt_m`` (PX4 on the ground): a climb
    inserted first.
    """
    legs: list[Leg] = []
    if takeoff_alt_m is not None:
        legs.append(Leg(alt_m=takeoff_alt_m, acceptance_m=math.inf))
    for it in items[start_seq:]:
        cmd = it.command
        pos = alt = None
        if it.is_global:
            if it.x or it.y:
                pos = np.asarray(to_ne(it.x * 1e-7, it.y * 1e-7), dtype=float)
            alt = it.z if it.frame in RELATIVE_FRAMES else it.z - home_amsl_m
        acc = (it.param2 if use_item_acceptance and it.param2 > 0 else default_acceptance_m)
        if cmd == ml.MAV_CMD_NAV_WAYPOINT:
            legs.append(Leg(pos, alt, acc, max(0.0, it.param1), seq=it.seq))
        elif cmd == ml.MAV_CMD_NAV_TAKEOFF:
            legs.append(Leg(None, alt, math.inf, seq=it.seq))
        elif cmd == ml.MAV_CMD_NAV_LAND:
            if pos is not None:
                legs.append(Leg(pos, None, default_acceptance_m))
            legs.append(Leg(pos, land=True, seq=it.seq))
        elif cmd in (ml.MAV_CMD_NAV_LOITER_TIME, ml.MAV_CMD_NAV_LOITER_UNLIM):
            hold = max(0.0, it.param1) if cmd == ml.MAV_CMD_NAV_LOITER_TIME else math.inf
            legs.append(Leg(pos, alt, default_acceptance_m, hold, seq=it.seq))
        elif cmd == ml.MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0:
            legs.append(Leg(speed_m_s=float(it.param2), seq=it.seq))
        elif cmd == ml.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            legs.append(Leg(rtl=True, seq=it.seq))
            break
    return legs
