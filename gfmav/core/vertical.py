"""Vertical separation: the last line of collision avoidance, in the third dimension.

Law (21) and the braking barrier (:mod:`gfmav.core.barrier`) act in the plane. The barrier
keeps a pair apart as long as braking at ``a`` can stop it before ``D_s``: its value
``h = S(D) + e·v`` is non-negative (``docs/barrier.md``). When it is negative at the state
predicted for the moment the coming command acts, braking in the plane can no longer keep
``D_s``: the barrier was off (law (21) alone), the vehicle cannot fly the braking it was
asked for (a profile that is wrong about it, wind), or a neighbour came in faster than the
barrier allows. Multirotors are not confined to the plane, so each follower of such a pair
leaves its group's altitude for a *slot* of its own, and comes back once every pair is
separating again.

Slots. The ``k``-th follower of a group (mission order) takes ``+Δ, −Δ, +2Δ, −2Δ, …``
(:func:`slot_offset`): any two slots, and any slot and the group altitude, are at least
``Δ`` apart. With ``Δ > D_CA,min`` two followers of a group are more than ``D_CA,min`` apart
as soon as one of them has reached its slot, whatever their horizontal distance: the
partner need not escape at all (each follower decides from its own view of the pair, with
no agreement to wait for). ``gfmav design`` checks that no slot comes within ``D_CA,min``
of another group's altitude or below :data:`MIN_SLOT_ALTITUDE_M`.

What it buys. A slot is ``Δ`` away; the altitude loop climbs at most
:data:`ESCAPE_CLIMB_M_S`, after the inner loop's delay. The escape is decided at the
predicted state of the acting time, with ``h < 0``: the pair is then still ``D − D_CA,min``
from a collision, which it closes in roughly ``(D − D_CA,min) / v_closing``. Vertical
separation completes the barrier where the barrier's margin ``D_s − D_CA,min`` and its
braking still leave that time; it is no substitute for a barrier that holds (the shipped
missions' crossings never need it: ``tests/test_crossing_twin.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VerticalSlots", "VerticalGuard", "slot_offset", "climb_rate", "ALT_GAIN_1_S",
           "ALT_MAX_CLIMB_M_S", "ESCAPE_CLIMB_M_S", "MIN_SLOT_ALTITUDE_M", "ENTER_H_M_S", "RELEASE_H_M_S"]

ALT_GAIN_1_S = 1.0
"""Altitude loop of velocity setpoints: climb rate = gain x altitude error."""
ALT_MAX_CLIMB_M_S = 1.0
"""Largest climb or sink rate the altitude loop asks for while the formation flies."""
ESCAPE_CLIMB_M_S = 1.5
"""Largest climb or sink rate on the way to or back from a slot: within what both
autopilots fly by default (ArduCopter ``WPNAV_SPEED_UP`` 2.5 m/s and ``WPNAV_SPEED_DN``
1.5 m/s; PX4 ``MPC_Z_VEL_MAX_UP`` 3 m/s and ``MPC_Z_VEL_MAX_DN`` 1.5 m/s)."""
MIN_SLOT_ALTITUDE_M = 3.0
"""Lowest altitude a slot may take (above the mission origin), m."""
ENTER_H_M_S = 1.0
"""With law (21) alone, a follower takes its slot once a pair's barrier value falls below
this, m/s: ``h`` is
the closing speed braking at ``a`` still has in hand, and a slot takes seconds to reach
(ArduCopter climbs at ``WPNAV_ACCEL_Z`` 1 m/s² to ``WPNAV_SPEED_DN`` 1.5 m/s in GUIDED:
``ModeGuided::pva_control_start``), so the slot is taken a little before braking has run
out; at ``h < 0`` a head-on pair on ArduCopter SITL came to 2.04 m."""
RELEASE_H_M_S = 1.5
"""A follower leaves its slot once every pair's barrier value exceeds this, m/s (a pair
just at the entry would otherwise go up and down with every tick's noise)."""


def slot_offset(k: int, step_m: float) -> float:
    """The ``k``-th follower's slot (0-based, in its group): ``+Δ, −Δ, +2Δ, −2Δ, …``."""
    level = k // 2 + 1
    return float(step_m * level if k % 2 == 0 else -step_m * level)


def climb_rate(alt_target_m: float, alt_m: float, max_m_s: float = ALT_MAX_CLIMB_M_S) -> float:
    """Climb rate (m/s, up) of the altitude loop that holds ``alt_target_m``."""
    return float(np.clip(ALT_GAIN_1_S * (alt_target_m - alt_m), -max_m_s, max_m_s))


@dataclass(frozen=True)
class VerticalSlots:
    """A mission's vertical separation: the slot step and each follower's slot."""

    step_m: float
    """``Δ``, m (> ``D_CA,min``)."""
    offsets_m: tuple[float, ...]
    """Each follower's slot relative to its group altitude, in the mission's follower order."""


class VerticalGuard:
    """One follower's decision, tick by tick: at its slot or at its group altitude.

    :meth:`update` takes the barrier values ``h`` of this follower's pairs at the predicted
    acting state (:func:`gfmav.core.barrier.pair_constraints`) and returns the altitude
    offset to fly: the slot from the first tick a pair has ``h < enter_h``, until every pair
    it had then is heard from again and has ``h >`` :data:`RELEASE_H_M_S` (separating, or far
    enough to brake). A partner that falls silent keeps the slot taken: its vehicle flies on
    (its last setpoint, then the autopilot's hold) where nobody can see it.

    ``enter_h`` is :data:`ENTER_H_M_S` for law (21) alone and 0 when the braking barrier
    filters the law (which brings ``h`` toward 0 itself in every encounter it handles: the
    slot is then taken only once braking has run out)."""

    def __init__(self, offset_m: float, enter_h: float = ENTER_H_M_S) -> None:
        self.offset_m = float(offset_m)
        self.enter_h = float(enter_h)
        self.escaping = False
        self.escapes = 0
        """How many times this follower took its slot."""
        self._pairs = 0
        """How many pairs it had when it took the slot."""

    def update(self, h: np.ndarray | None) -> float:
        h = np.zeros(0) if h is None else np.asarray(h, float)
        if not self.escaping and h.size and np.any(h < self.enter_h):
            self.escaping = True
            self.escapes += 1
            self._pairs = h.size
        elif self.escaping and h.size >= self._pairs and np.all(h > RELEASE_H_M_S):
            self.escaping = False
        return self.offset_m if self.escaping else 0.0

    def reset(self) -> None:
        """Back at the group altitude (a vehicle prepared again from the ground)."""
        self.escaping = False
