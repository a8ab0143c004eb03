"""What ``gfmav identify`` flies: the plan (:class:`IdentifyPlan`), the excitation signal
``amplitude · s(t)`` per axis (:class:`Excitation`: steps, one axis at a time for an ArduPilot
velocity input, a chirp, or the ``reversals`` blocks of :func:`reversal_level`), and the
defaults that depend on the profile (:func:`default_amplitude`, :func:`default_max_delay`).
The excitation is described in the docstring of :mod:`gfmav.identify`, which "the module"
means below.

Imports numpy, :mod:`gfmav.errors`, :mod:`gfmav.vehicle` (for annotations) and (deferred)
:mod:`gfmav.core.identify`: nothing that flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gfmav.errors import ConfigError
from gfmav.vehicle import VehicleProfile

EXCITATIONS = ("steps", "chirp", "reversals")
DEFAULT_AMPLITUDE = {"velocity": 1.0, "acceleration": 1.0, "attitude": 0.08}
"""Default excitation amplitude per input kind (m/s, m/s², rad)."""
UNIT = {"velocity": "m/s", "acceleration": "m/s^2", "attitude": "rad"}
ARDUPILOT_VELOCITY_AMPLITUDE = 0.8
"""Default step of an ArduPilot velocity input, m/s: small enough that ArduCopter's jerk- and
acceleration-limited shaping stays close to a linear lag."""
ARDUPILOT_MAX_DELAY_S = 1.0
"""Default upper end of the delay search for an ArduPilot velocity input, s (GUIDED's shaping
and position tracker act like ~0.5 s of delay ahead of a ~0.45 s lag)."""
STEP_DWELL_S = (0.6, 1.8)
ARDUPILOT_STEP_DWELL_S = (2.5, 4.0)
"""Step dwell for an ArduPilot velocity input: its GUIDED setpoints go through jerk- and acceleration-limited
shaping and a position-stabilised tracker (a 3 m/s reversal takes ~1.4 s to complete, with
~0.3 s before it starts), so levels held 0.6-1.8 s never settle and the stabiliser's
accumulated position error drives the vehicle against the current level; a first-order fit
of such a flight is meaningless."""
STEP_BLOCK = (1.0, -1.0, 0.0)
"""Levels, times ``s``, of one block of a one-axis-at-a-time step excitation."""
REVERSAL_BLOCK = ((1.0, 1.0), (-1.0, 2.0), (1.0, 1.0), (0.0, 1.0))
"""Levels and holds, in units of the amplitude and :data:`REVERSAL_LEG_S`, of one block of the
``reversals`` excitation: out at full speed, back through the start at full speed the other
way (a reversal of twice the amplitude, as two followers meeting head-on brake), out again to
the start, and stop (a brake from full speed to rest). Blocks go north, east, then along the
diagonal."""
REVERSAL_LEG_S = 3.0
"""Hold of one leg of the ``reversals`` excitation, s: long enough to reach the full speed
under ArduCopter's acceleration bound (3 m/s at 2.5 m/s² takes 1.2 s, plus the jerk ramp)."""
CHIRP_HZ = (0.1, 2.0)
CHIRP_RAMP_S = 1.0
RETURN_FRACTION = 0.4
"""A step level due beyond this fraction of ``--max-distance`` points back to the start."""


@dataclass(frozen=True)
class IdentifyPlan:
    """What to fly."""

    excitation: str = "steps"
    """``steps`` or ``chirp``."""
    amplitude: float | None = None
    """Excitation amplitude in the input's unit (default :data:`DEFAULT_AMPLITUDE`)."""
    duration_s: float = 20.0
    """Length of the excitation, s."""
    max_speed_m_s: float = 3.0
    """Largest commanded speed (velocity input) and abort threshold, m/s."""
    max_distance_m: float = 10.0
    """Abort beyond this horizontal distance from the start, m."""
    altitude_m: float = 5.0
    """Altitude above home to fly at (multirotors), m."""
    rate_hz: float = 50.0
    """Setpoint rate, Hz."""
    seed: int = 1
    """Seed of the step sequence."""
    heartbeat_timeout_s: float = 30.0
    """How long to wait for the vehicle's first heartbeat, s."""
    max_delay_s: float | None = None
    """Upper end of the delay search, s (default :func:`default_max_delay`)."""


class Excitation:
    """The excitation signal ``amplitude · s(t)`` per axis (see the module docstring).

    Parameters
    ----------
    kind : str
        ``steps`` or ``chirp``.
    amplitude : float
        In the input's unit.
    duration_s : float
    max_distance_m : float
        Steps due beyond :data:`RETURN_FRACTION` of it point back to the start.
    seed : int
    dwell_s : (float, float)
        Range of a step level's hold, s.
    one_axis : bool
        Steps on one axis at a time: blocks of :data:`STEP_BLOCK` times ``±1`` on north, then
        on east, alternating (the other axis at 0); ``s`` of a block points back to the start
        when the vehicle is more than 10 % of ``max_distance_m`` off it along that axis.
    """

    def __init__(self, kind: str, amplitude: float, duration_s: float, max_distance_m: float,
                 seed: int = 1, dwell_s: tuple[float, float] = STEP_DWELL_S, one_axis: bool = False):
        if kind not in EXCITATIONS:
            raise ConfigError(f"--excitation must be one of {', '.join(EXCITATIONS)}, got {kind!r}")
        self.kind = kind
        self.amplitude = float(amplitude)
        self.duration_s = float(duration_s)
        self.max_distance_m = float(max_distance_m)
        self.dwell_s = (float(dwell_s[0]), float(dwell_s[1]))
        self.one_axis = bool(one_axis)
        self._rng = np.random.default_rng(seed)
        self._sign = self._rng.choice([-1.0, 1.0], size=2)
        self._next = self._rng.uniform(*self.dwell_s, size=2) / 2
        # one axis at a time: the level index (within blocks), its end, the level now
        self._k, self._k_end, self._level, self._s = 0, 0.0, np.zeros(2), 1.0

    def __call__(self, t: float, offset_ne: np.ndarray) -> np.ndarray:
        """The excitation at ``t`` s after its start, with the vehicle ``offset_ne`` m from
        the start."""
        if not 0.0 <= t <= self.duration_s:
            return np.zeros(2)
        if self.kind == "chirp":
            return self.amplitude * self._chirp(t)
        if self.kind == "reversals":
            return self.amplitude * reversal_level(t)
        if self.one_axis:
            while t >= self._k_end:
                self._advance(offset_ne)
            return self.amplitude * self._level.copy()
        for j in range(2):
            while t >= self._next[j]:
                self._sign[j] = -self._sign[j]
                off = float(offset_ne[j])
                if abs(off) > RETURN_FRACTION * self.max_distance_m:
                    self._sign[j] = -math.copysign(1.0, off)
                self._next[j] += self._rng.uniform(*self.dwell_s)
        return self.amplitude * self._sign.copy()

    def _advance(self, offset_ne: np.ndarray) -> None:
        """The next level of a one-axis-at-a-time excitation."""
        block, i = divmod(self._k, len(STEP_BLOCK))
        j = block % 2
        off = float(offset_ne[j])
        if i == 0:
            far = abs(off) > 0.1 * self.max_distance_m
            self._s = -math.copysign(1.0, off) if far else float(self._rng.choice([-1.0, 1.0]))
        value = STEP_BLOCK[i] * self._s
        if value != 0 and abs(off) > RETURN_FRACTION * self.max_distance_m:
            value = -math.copysign(1.0, off)
        self._level = np.zeros(2)
        self._level[j] = value
        self._k_end += self._rng.uniform(*self.dwell_s)
        self._k += 1

    def _chirp(self, t: float) -> np.ndarray:
        f0, f1 = CHIRP_HZ
        T = self.duration_s
        r = math.log(f1 / f0) / T
        up = 2 * math.pi * f0 * math.expm1(r * t) / r
        # the down sweep: instantaneous frequency f1 e^{-r t}
        down = 2 * math.pi * f1 * -math.expm1(-r * t) / r
        ramp = min(1.0, t / CHIRP_RAMP_S, (T - t) / CHIRP_RAMP_S)
        return ramp * np.array([math.sin(up), math.sin(down)])


def reversal_level(t: float) -> np.ndarray:
    """``s(t)`` of the ``reversals`` excitation (north, east), ``t`` s after its start."""
    legs = [(level, hold * REVERSAL_LEG_S) for level, hold in REVERSAL_BLOCK]
    block_s = sum(h for _, h in legs)
    block, r = divmod(t, block_s)
    level = 0.0
    for value, hold in legs:
        level = value
        if r < hold:
            break
        r -= hold
    direction = (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 1.0]) / math.sqrt(2.0))
    return level * direction[int(block) % 3]


def shaped_velocity(profile: VehicleProfile) -> bool:
    """An ArduPilot velocity input: GUIDED's jerk- and acceleration-limited setpoint shaping
    (see the module's documentation)."""
    return profile.autopilot == "ardupilot" and profile.input == "velocity"


def default_max_delay(profile: VehicleProfile) -> float:
    """Upper end of the delay search: :data:`ARDUPILOT_MAX_DELAY_S` for an ArduPilot velocity
    input, else :data:`gfmav.core.identify.MAX_DELAY_S`."""
    from gfmav.core.identify import MAX_DELAY_S

    return ARDUPILOT_MAX_DELAY_S if shaped_velocity(profile) else MAX_DELAY_S


def default_amplitude(profile: VehicleProfile, plan: IdentifyPlan | None = None) -> float:
    """The excitation amplitude without ``--amplitude``, in the input's unit (``reversals``:
    ``--max-speed``)."""
    if plan is not None and plan.excitation == "reversals":
        return min(plan.max_speed_m_s, profile.limits.speed_m_s)
    return ARDUPILOT_VELOCITY_AMPLITUDE if shaped_velocity(profile) else DEFAULT_AMPLITUDE[profile.input]
