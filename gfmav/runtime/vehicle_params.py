"""The autopilot parameters an offboard swarm flight depends on, read from each vehicle once it
holds at its altitude, before the start, checked against its profile and printed in the
agent's pre-flight line (a refusal leaves the vehicle holding, as the pre-flight check's).

Three kinds of parameter:

- **bounds** the law's commands must fit under: a velocity setpoint beyond the autopilot's
  speed limit, or the tilt the profile's acceleration bound needs beyond its tilt limit, is
  flown as something else than the twin and the barrier predict. A bound below what the
  profile lets the law command is an error naming the parameter (ArduCopter 4.8 ``WP_SPD``,
  ``ATC_ANGLE_MAX``; older ``WPNAV_SPEED`` in cm/s, ``ANGLE_MAX`` in cdeg; PX4
  ``MPC_XY_VEL_MAX``, ``MPC_TILTMAX_AIR``);
- **the parameters the profile was identified at** (its ``[identified_at]`` table, e.g.
  ArduCopter's ``WP_ACC`` and ``PSC_JERK_NE``, which set the acceleration and jerk bounds
  the barrier counts on): a vehicle whose value differs by more than 1 % is refused, since
  the profile does not describe it;
- (a profile of ``autopilot = "stub"`` has no autopilot's caps: printed, not judged;)
- **failsafes**, printed, not judged (each is a choice of the user's): ArduCopter
  ``GUID_TIMEOUT``, ``FS_GCS_ENABLE``; PX4 ``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``,
  ``COM_RCL_EXCEPT``, ``NAV_DLL_ACT``, ``COM_LOW_BAT_ACT``.

The names and defaults are those the autopilots here answer (ArduCopter SITL 4.8.0-dev at
commit 64a9c78, PX4 v1.16.2 SITL, ``../shared/sitl``), read with PARAM_REQUEST_READ: 4.8
renamed ``WPNAV_SPEED`` (cm/s) to ``WP_SPD`` (m/s), ``WPNAV_ACCEL`` to ``WP_ACC``,
``PSC_JERK_XY`` to ``PSC_JERK_NE`` and ``ANGLE_MAX`` (cdeg) to ``ATC_ANGLE_MAX`` (deg); the
first name a vehicle answers is used. A parameter the vehicle does not answer is listed as
such and not judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gfmav.errors import GfmavError
from gfmav.vehicle import GRAVITY_M_S2, VehicleProfile

__all__ = ["ParamCheck", "Param", "PARAMS", "check_params", "read_and_check"]

IDENTIFIED_REL_TOL = 0.01
"""How far a vehicle's parameter may be from the value its profile was identified at."""


@dataclass(frozen=True)
class Param:
    """One parameter under its names (newest first) and the scale of each to SI units."""

    names: tuple[tuple[str, float], ...]
    unit: str
    role: str
    """``speed`` or ``tilt`` (a bound the law's command must fit under) or ``failsafe``."""


PARAMS: dict[str, tuple[Param, ...]] = {
    "ardupilot": (
        Param((("WP_SPD", 1.0), ("WPNAV_SPEED", 0.01)), "m/s", "speed"),
        Param((("ATC_ANGLE_MAX", 1.0), ("ANGLE_MAX", 0.01)), "deg", "tilt"),
        Param((("GUID_TIMEOUT", 1.0),), "s", "failsafe"),
        Param((("FS_GCS_ENABLE", 1.0),), "", "failsafe"),
    ),
    "px4": (
        Param((("MPC_XY_VEL_MAX", 1.0),), "m/s", "speed"),
        Param((("MPC_TILTMAX_AIR", 1.0),), "deg", "tilt"),
        Param((("COM_OF_LOSS_T", 1.0),), "s", "failsafe"),
        Param((("COM_OBL_RC_ACT", 1.0),), "", "failsafe"),
        Param((("COM_RCL_EXCEPT", 1.0),), "", "failsafe"),
        Param((("NAV_DLL_ACT", 1.0),), "", "failsafe"),
        Param((("COM_LOW_BAT_ACT", 1.0),), "", "failsafe"),
    ),
}
"""What is read from each autopilot (the stub speaks PX4)."""


def needed_tilt_deg(profile: VehicleProfile) -> float | None:
    """The tilt the law may ask of the vehicle: an attitude profile's tilt limit, else the
    tilt that holds its acceleration bound level (``atan(a / g)``), degrees."""
    lim = profile.limits
    if profile.input == "attitude":
        return math.degrees(lim.tilt_rad)
    accel = lim.shaping_accel_m_s2 if profile.input == "velocity" else lim.accel_m_s2
    return None if accel is None else math.degrees(math.atan(accel / GRAVITY_M_S2))


@dataclass(frozen=True)
class ParamCheck:
    """What one vehicle's parameters say: the summary line and the errors."""

    values: dict[str, float]
    """Parameter name (as the vehicle answered) → value in its own unit."""
    errors: list[str]
    missing: list[str]
    summary: str


def _fmt(v: float) -> str:
    return f"{v:g}"


def check_params(profile: VehicleProfile, autopilot: str, read: dict[str, float], who: str) -> ParamCheck:
    """Judge the parameters ``read`` from ``who``'s vehicle (see the module's text)."""
    errors: list[str] = []
    missing: list[str] = []
    parts: list[str] = []
    values: dict[str, float] = {}
    judge = profile.autopilot in ("px4", "ardupilot")   # a "stub" profile: no autopilot's caps
    for p in PARAMS.get(autopilot, PARAMS["px4"]):
        hit = next(((n, scale) for n, scale in p.names if n in read), None)
        if hit is None:
            missing.append(p.names[0][0])
            continue
        name, scale = hit
        raw = float(read[name])
        values[name] = raw
        si = raw * scale
        parts.append(f"{name} {_fmt(raw)}" + (f" {p.unit}" if p.unit and scale == 1.0 else ""))
        if judge and p.role == "speed" and profile.input == "velocity" and si < profile.limits.speed_m_s:
            errors.append(f"{who}: {name} = {_fmt(raw)} caps the vehicle at {si:g} m/s, below the "
                          f"{profile.limits.speed_m_s:g} m/s its profile {profile.name} lets the law "
                          f"command (limits.speed_m_s): raise {name} or lower the profile's limit")
        if judge and p.role == "tilt":
            need = needed_tilt_deg(profile)
            if need is not None and si < need:
                errors.append(f"{who}: {name} = {_fmt(raw)} caps the tilt at {si:g} deg, below the "
                              f"{need:.1f} deg profile {profile.name} needs: raise {name}")
    for name, expected in profile.identified_at.items():
        if name not in read:
            missing.append(name)
            continue
        got = float(read[name])
        values[name] = got
        parts.append(f"{name} {_fmt(got)}")
        if abs(got - expected) > IDENTIFIED_REL_TOL * max(abs(expected), 1e-9):
            errors.append(f"{who}: {name} = {_fmt(got)}, but profile {profile.name} was identified at "
                          f"{name} = {_fmt(expected)} ([identified_at]; its model and bounds, which "
                          f"the barrier counts on, describe that vehicle): set it back or identify "
                          f"the profile again (gfmav identify)")
    summary = ", ".join(parts) if parts else "none answered"
    if missing:
        summary += f"; not answered: {', '.join(missing)}"
    return ParamCheck(values=values, errors=errors, missing=missing, summary=summary)


async def read_and_check(v, profile: VehicleProfile, autopilot: str, who: str) -> ParamCheck:
    """Read the parameters :data:`PARAMS` and the profile's ``[identified_at]`` from the vehicle
    client ``v`` and judge them; raises GfmavError with the first error (and how many more)."""
    names = [n for p in PARAMS.get(autopilot, PARAMS["px4"]) for n, _ in p.names]
    names += list(profile.identified_at)
    read = await v.read_params(names, timeout_s=0.7, rounds=2)
    check = check_params(profile, autopilot, read, who)
    if check.errors:
        more = f" (and {len(check.errors) - 1} more)" if len(check.errors) > 1 else ""
        raise GfmavError(check.errors[0] + more)
    return check
