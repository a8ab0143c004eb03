"""The fits of a ``gfmav identify`` flight (:func:`identify`: the closed-loop model;
:func:`identify_shaping`: the autopilot's shaping bounds from ``reversals``) and what they are
written as: the vehicle profile's text (:func:`profile_toml`, :func:`shaping_profile_toml`),
the printed summary (:func:`fit_text`, :func:`shaping_text`) and ``--json``
(:func:`fit_json`).

Imports numpy, :mod:`gfmav.identify_excitation`, :mod:`gfmav.vehicle` (for annotations) and
(deferred) :mod:`gfmav.core.identify`; the flight's :class:`~gfmav.identify_flight.Flight`
only for annotations: nothing that flies.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gfmav.errors import GfmavError
from gfmav.identify_excitation import UNIT, IdentifyPlan, default_max_delay
from gfmav.vehicle import VehicleProfile

if TYPE_CHECKING:
    from gfmav.identify_flight import Flight


def identify(profile: VehicleProfile, flight: Flight, order: int, estimate_delay: bool,
             max_delay_s: float | None = None):
    """The fit of a flight (:func:`gfmav.core.identify.fit_closed_loop`); the delay searched
    in ``[0, max_delay_s]`` (default :func:`default_max_delay`)."""
    from gfmav.core.identify import fit_closed_loop

    t = flight.t
    if t.shape[0] > 1:
        ok = np.concatenate([[True], np.diff(t) > 0])  # a repeated vehicle time stamp
        t, pos, vel = t[ok], flight.pos_ne[ok], flight.vel_ne[ok]
    else:
        pos, vel = flight.pos_ne, flight.vel_ne
    try:
        return fit_closed_loop(t, flight.u, pos, vel, t_u=flight.t_u, input_kind=profile.input,
                               order=order, estimate_delay=estimate_delay,
                               max_delay_s=default_max_delay(profile) if max_delay_s is None else max_delay_s)
    except ValueError as e:
        raise GfmavError(f"the flight's recording cannot be fitted: {e}") from None


def identify_shaping(profile: VehicleProfile, flight: Flight, fit_delay: bool,
                     max_delay_s: float | None = None):
    """The shaping bounds of a ``reversals`` flight (:func:`gfmav.core.identify.fit_shaping`),
    the profile's lag kept."""
    from gfmav.core.identify import fit_shaping

    t = flight.t
    ok = np.concatenate([[True], np.diff(t) > 0]) if t.shape[0] > 1 else np.ones(t.shape[0], bool)
    lim = profile.limits
    try:
        return fit_shaping(profile.model, flight.t_u, flight.u, t[ok], flight.pos_ne[ok], flight.vel_ne[ok],
                           delay_s=profile.delay_s, accel_m_s2=lim.shaping_accel_m_s2,
                           jerk_m_s3=lim.shaping_jerk_m_s3, fit_delay=fit_delay,
                           max_delay_s=default_max_delay(profile) if max_delay_s is None else max_delay_s)
    except ValueError as e:
        raise GfmavError(f"the flight's recording cannot be fitted: {e}") from None


# --------------------------------------------------------------------------- output


def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise GfmavError(f"the fit gave a non-finite model entry ({x!r}); not written")
    if x == 0.0:
        return "0"
    return f"{x:.9g}"


def _matrix(a: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(_num(e) for e in row) + "]" for row in np.atleast_2d(a)) + "]"


def _params_text(fit) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in fit.params.items())


def _model_blocks(fit, pade: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-axis blocks written: the delay-free lag, or with ``pade`` the delay folded in."""
    return fit.pade_blocks() if pade else (fit.A_block, fit.B_block, fit.C_block)


def _state_names(fit, pade: bool = False) -> list[str]:
    names = ["p", "v"] + (["a"] if fit.order == 2 else [])
    if _model_blocks(fit, pade)[0].shape[0] > len(names):
        names.append("w")
    return names


def _when(flight: Flight | None, date: str | None) -> tuple[str, str]:
    """The date a profile is written (today by default) and ``"N s of "`` of its flight."""
    duration = f"{flight.t_end - flight.t_start:.1f} s of " if flight is not None else ""
    return date or time.strftime("%Y-%m-%d"), duration


def profile_toml(fit, profile: VehicleProfile, name: str, flight: Flight | None,
                 excitation: str, date: str | None = None, pade: bool = False) -> str:
    """The text of a vehicle profile holding ``fit``, with the limits of ``profile``.

    The model is the delay-free lag and the fitted delay the top-level ``delay_s``; with
    ``pade`` the delay (from :data:`gfmav.core.identify.DELAY_MIN_S` on) is a Padé state of
    the model instead, and no ``delay_s`` is written.
    """
    date, duration = _when(flight, date)
    description = (f"Identified by gfmav identify on {date} from {duration}{excitation} excitation "
                   f"of {profile.name} ({profile.input} input): order {fit.order}, {_params_text(fit)}; "
                   f"residual {fit.residual_vel_rms_m_s:.3g} m/s, {fit.residual_pos_rms_m:.3g} m; "
                   f"R2 {fit.r2_vel:.5f} (velocity), {fit.r2_pos:.5f} (position)")
    names = _state_names(fit, pade)
    A_block, B_block, C_block = _model_blocks(fit, pade)
    delay_key = not pade and fit.delay_s > 0
    state = ", ".join(f"{s}_{ax}" for ax in ("n", "e") for s in names)
    lines = [
        f"# Identified by gfmav identify on {date}: closed-loop model of the horizontal motion",
        f"# under {profile.input} setpoints, fitted to a {excitation} excitation flight of {profile.name}.",
        f"# Per axis: {_structure(fit)}.",
    ]
    if "w" in names:
        lines.append(f"# The input delay d = {fit.delay_s:.4g} s is a first-order Pade state w: "
                     f"w' = -(2/d) w + u, delayed input (4/d) w - u.")
    elif delay_key:
        lines.append("# The model is the delay-free lag; delay_s is the inner loop's input delay d "
                     "(applied by the offline twin).")
    lines += [
        f"name = {json.dumps(name)}",
        f"description = {json.dumps(description)}",
        f"autopilot = {json.dumps(profile.autopilot)}",
        f"frame = {json.dumps(profile.frame)}",
        f"input = {json.dumps(profile.input)}",
    ]
    if delay_key:
        lines.append(f"delay_s = {_num(fit.delay_s)}")
    lines += [
        "",
        "[model]",
        f"# state [{state}]",
        f"A = {{ kron_eye = 2, block = {_matrix(A_block)} }}",
        f"B = {{ kron_eye = 2, block = {_matrix(B_block)} }}",
        f"C = {{ kron_eye = 2, block = {_matrix(C_block)} }}",
        "",
        "[limits]",
    ]
    lim = profile.limits
    lines += [f"{k} = {_num(getattr(lim, k))}" for k in ("speed_m_s", "accel_m_s2", "tilt_rad", "climb_m_s")]
    lines += [f"{k} = {_num(getattr(lim, k))}" for k in ("shaping_accel_m_s2", "shaping_jerk_m_s3")
              if getattr(lim, k) is not None]
    lines += ["", "[stub]"]
    st = profile.stub
    lines += [f"{k} = {_num(getattr(st, k))}" for k in ("alt_tau_s", "tracker_kp", "tracker_kv", "boot_delay_s")]
    if flight is not None and flight.params:
        lines += ["", "[identified_at]"] + [f"{k} = {_num(val)}" for k, val in sorted(flight.params.items())]
    return "\n".join(lines) + "\n"


def _set_key(text: str, key: str, value: str, table: str | None, after: str | None = None) -> str:
    """``key = value`` in ``table`` (None: the top level) of a profile's text: replaced where
    it is, else inserted after the line starting with ``after`` or at the table's start."""
    lines = text.splitlines()
    current, first, anchor = None, None, None
    for k, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("[") and not stripped.startswith("[["):
            current = stripped.strip("[]").strip()
            if current == table:
                first = k
            continue
        if current == table and re.match(rf"{re.escape(key)}\s*=", stripped):
            lines[k] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
        if current == table and after is not None and stripped.startswith(after):
            anchor = k
    if anchor is None:
        if table is None:
            raise GfmavError(f"profile text has no line starting {after!r} to put {key} after")
        if first is None:
            lines += ["", f"[{table}]"]
            first = len(lines) - 1
        anchor = first
    lines.insert(anchor + 1, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def shaping_profile_toml(fit, profile: VehicleProfile, name: str, flight: Flight | None,
                         fit_delay: bool, date: str | None = None) -> str:
    """The starting profile's text with the fitted shaping bounds (and delay), its name and
    description replaced, its model, limits and comments kept."""
    date, duration = _when(flight, date)
    description = (f"{profile.name} with the shaping bounds gfmav identify fitted on {date} to {duration}"
                   f"reversals: accel {fit.accel_m_s2:.4g} m/s^2, jerk {fit.jerk_m_s3:.4g} m/s^3, delay "
                   f"{fit.delay_s:.4g} s{'' if fit_delay else ' (kept)'}; velocity residual "
                   f"{fit.residual_vel_rms_m_s:.3g} m/s ({fit.start_residual_vel_rms_m_s:.3g} before)")
    text = Path(profile.path).read_text()
    header = (f"# Shaping bounds fitted by gfmav identify --excitation reversals on {date} "
              f"(the lag below kept from {profile.name}).\n")
    text = header + text
    text = _set_key(text, "name", json.dumps(name), None, after="name")
    text = _set_key(text, "description", json.dumps(description), None, after="name")
    if fit_delay:
        text = _set_key(text, "delay_s", _num(fit.delay_s), None, after="input")
    text = _set_key(text, "shaping_accel_m_s2", _num(fit.accel_m_s2), "limits")
    text = _set_key(text, "shaping_jerk_m_s3", _num(fit.jerk_m_s3), "limits")
    for key, value in sorted((flight.params if flight is not None else {}).items()):
        text = _set_key(text, key, _num(value), "identified_at")
    return text


def shaping_text(fit, profile: VehicleProfile, flight: Flight | None, plan: IdentifyPlan) -> str:
    from gfmav.core.identify import SHAPING_WINDOW_S

    out = [f"shaping bounds of {profile.name} from {plan.excitation} ({fit.windows} windows of "
           f"{SHAPING_WINDOW_S:g} s, each from the measured state)",
           f"  accel    : {fit.accel_m_s2:.4g} m/s^2 (was {_or_none(profile.limits.shaping_accel_m_s2)})",
           f"  jerk     : {fit.jerk_m_s3:.4g} m/s^3 (was {_or_none(profile.limits.shaping_jerk_m_s3)})",
           f"  delay    : {fit.delay_s:.4g} s (was {profile.delay_s:.4g})",
           f"  residual : velocity {fit.residual_vel_rms_m_s:.4g} m/s (the profile as it was: "
           f"{fit.start_residual_vel_rms_m_s:.4g}), R2 {fit.r2_vel:.5f}"]
    if fit.at_bound:
        out.append("  warning  : the search ended at a bound of a parameter: the flight does not "
                   "pin it down (a larger --amplitude, a longer --duration)")
    if flight is not None:
        out.append(f"  flight   : max distance {flight.max_distance_m:.2f} m (limit {plan.max_distance_m:g}), "
                   f"max speed {flight.max_speed_m_s:.2f} m/s (limit {plan.max_speed_m_s:g})")
    return "\n".join(out)


def _or_none(x) -> str:
    return "none" if x is None else f"{x:.4g}"


def _structure(fit) -> str:
    if fit.order == 1:
        return ("v' = (k u - v)/tau" if fit.input_kind == "velocity" else "v' = k u - c v") + \
            (", u delayed by d" if fit.delay_s > 0 else "")
    return ("v'' + 2 zeta omega v' + omega^2 v = k omega^2 u" if fit.input_kind == "velocity"
            else "tau a' = k u - c v - a") + (", u delayed by d" if fit.delay_s > 0 else "")


def _fit_dict(fit) -> dict:
    return {
        "params": fit.params, "den": fit.den.tolist(), "num": fit.num, "delay_s": fit.delay_s,
        "input_offset": fit.input_offset.tolist(),
        "poles": [[float(p.real), float(p.imag)] for p in fit.poles],
        "residual_vel_rms_m_s": fit.residual_vel_rms_m_s, "residual_pos_rms_m": fit.residual_pos_rms_m,
        "r2_vel": fit.r2_vel, "r2_pos": fit.r2_pos, "at_bound": fit.at_bound, "max_delay_s": fit.max_delay_s,
    }


def fit_json(fit, flight: Flight | None = None, profile_path: str | None = None) -> dict:
    """The JSON object of ``gfmav identify --json``."""
    out = {"input": fit.input_kind, "order": fit.order, **_fit_dict(fit),
           "per_axis": {a.axes: _fit_dict(a) for a in fit.per_axis},
           "A": fit.A.tolist(), "B": fit.B.tolist(), "C": fit.C.tolist(),
           "n_samples": fit.n_samples, "duration_s": fit.duration_s, "profile": profile_path}
    if flight is not None:
        out["flight"] = {"max_distance_m": flight.max_distance_m, "max_speed_m_s": flight.max_speed_m_s,
                         "setpoints": int(flight.t_u.shape[0]), "samples": int(flight.t.shape[0]),
                         "link_delay_s": flight.link_delay_s}
    return out


def _poles_text(poles) -> str:
    return ", ".join(f"{p.real:.4g}" if abs(p.imag) < 1e-12 else f"{p.real:.4g}{p.imag:+.4g}j" for p in poles)


def fit_text(fit, profile: VehicleProfile, flight: Flight | None, plan: IdentifyPlan) -> str:
    unit = UNIT[fit.input_kind]
    out = [f"identified {profile.name} ({fit.input_kind} input, order {fit.order}) from "
           f"{fit.duration_s:.1f} s of {plan.excitation} excitation, {fit.n_samples} samples",
           f"  both axes: {_params_text(fit)}"]
    out += [f"  {a.axes:9s}: {_params_text(a)}" for a in fit.per_axis]
    out += [f"  residual : velocity {fit.residual_vel_rms_m_s:.4g} m/s, position {fit.residual_pos_rms_m:.4g} m",
            f"  R2       : velocity {fit.r2_vel:.6f}, position {fit.r2_pos:.6f}",
            f"  poles    : {_poles_text(fit.poles)} 1/s" + (f", delay {fit.delay_s:.4g} s" if fit.delay_s else ""),
            "  offset   : " + ", ".join(f"{ax} {o:+.4g} {unit}" for ax, o in zip(("north", "east"), fit.input_offset,
                                                                               strict=True))]
    if fit.at_bound and fit.max_delay_s > 0 and fit.delay_s >= fit.max_delay_s * (1 - 1e-6):
        out.append(f"  warning  : the delay ended at the bound of its search, {fit.max_delay_s:g} s: "
                   f"widen it (--max-delay)")
    elif fit.at_bound:
        out.append(f"  warning  : the search ended at a bound (poles {_poles_text(fit.poles)}, delay "
                   f"{fit.delay_s:.3g} s): the flight does not support order {fit.order}"
                   + (" with a delay" if fit.delay_s else "") + "; try a lower order")
    if flight is not None:
        out.append(f"  flight   : max distance {flight.max_distance_m:.2f} m (limit {plan.max_distance_m:g}), "
                   f"max speed {flight.max_speed_m_s:.2f} m/s (limit {plan.max_speed_m_s:g}), "
                   f"link delay {flight.link_delay_s * 1e3:.2f} ms")
    return "\n".join(out)
