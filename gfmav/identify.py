"""``gfmav identify``: fly a short, bounded excitation and fit a vehicle profile to it.

Starting from an existing profile (autopilot, frame, input kind, limits), the command
connects to the vehicle, prepares it as the agent does (heartbeat, telemetry streams, arm,
take off to ``--altitude``), streams hold setpoints, engages the external mode
(OFFBOARD/GUIDED) and then streams an excitation of the profile's input kind at
``--rate-hz``, recording every setpoint it sends and every LOCAL_POSITION_NED sample. At
the end it lets the vehicle hold (HOLD/LOITER), fits the closed-loop model with
:func:`gfmav.core.identify.fit_closed_loop`, prints the fit and writes a profile that
:func:`gfmav.vehicle.load_vehicle` reads (the limits and stub parameters of the starting
profile, no gains: those of the old model would not fit the new one).

Times: a sample's time is the vehicle's ``time_boot_ms`` carried to the wall clock by the
line under the ``t_received − t_vehicle`` of the flight (the least-squares line through the
smallest of each :data:`CLOCK_BIN_S`, lowered to pass under them all: an offset and a rate,
so the samples stay in order; PX4 SIH's lockstep clock drifted 0.38 s against the wall clock
over a 40 s flight, which one offset took for a delay that changed sign); a setpoint's time is
when it was sent plus the link's one-way delay, the median over the flight of TIMESYNC
round trips on the same clock, i.e. when the vehicle acted on it. A millisecond of error
here is a millisecond of apparent delay: against the stub it moves a fitted ``tau`` of
0.5 s by 0.2 % and a drag of 0.3 1/s by 1 %.

The excitation, per axis, is ``u = amplitude · s(t) + feedback``:

- ``steps``: ``s = ±1``, alternating, each level held for 0.6-1.8 s drawn at random (north
  and east independently, ``--seed``); a level due while the vehicle is more than 40 % of
  ``--max-distance`` from the start along that axis points back towards it;
- ``chirp``: a logarithmic sweep from 0.1 to 2 Hz, north sweeping up and east down, with
  1 s ramps at either end;
- ``reversals`` (velocity inputs): large reversals and stops at the full amplitude
  (:data:`REVERSAL_BLOCK`, default amplitude ``--max-speed``), the regime in which an
  autopilot's acceleration and jerk bounds decide how fast a vehicle brakes; the fit keeps the
  starting profile's lag and delay and fits ``shaping_accel_m_s2`` and ``shaping_jerk_m_s3``
  (:func:`gfmav.core.identify.fit_shaping`), with the delay refitted when ``--delay`` is given;
- the feedback pulls towards the start point: ``−0.3 e`` (m/s per m) for a velocity input,
  ``−1.0 e − 1.4 v`` (m/s², divided by g for a tilt) for an acceleration or attitude input.

An ArduPilot velocity input is excited differently. ArduCopter's GUIDED mode passes each
velocity setpoint through jerk- and acceleration-limited shaping (one acceleration limit for
the horizontal vector) and tracks a position target built from the shaped velocity: a
reversal starts after ~0.3 s and takes well over a second to complete. So its steps are
smaller (0.8 m/s by default), held 2.5-4 s, and move one axis at a time: blocks of the levels
``s, −s, 0`` on north, then on east, and so on (``s`` pointing back to the start when the
vehicle is off it along that axis); the return-to-start pull is a dead zone, nothing within
half of ``--max-distance`` of the start along an axis and ``−0.3`` (m/s per m) beyond; the
delay search goes up to 1 s (:data:`ARDUPILOT_MAX_DELAY_S`, ``--max-delay``).

The written profile holds the delay-free lag as its ``(A, B, C)`` and the fitted input delay
as its top-level ``delay_s`` (applied by the offline twin); with ``--pade`` the delay is
instead folded into the model as a first-order Padé state per axis.

The command is bounded to the profile's limits and, for a velocity input, to
``--max-speed``. The flight is aborted (back to hold, no profile written) when the vehicle
gets farther than ``--max-distance`` from the start, faster than ``--max-speed`` (1.5 times
that for a velocity input, which may overshoot its setpoint), or when its telemetry stops
for 0.5 s.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import re
import sys
from pathlib import Path

from gfmav.errors import ConfigError, GfmavError
from gfmav.identify_excitation import (
    ARDUPILOT_MAX_DELAY_S,
    ARDUPILOT_STEP_DWELL_S,
    ARDUPILOT_VELOCITY_AMPLITUDE,
    CHIRP_HZ,
    CHIRP_RAMP_S,
    DEFAULT_AMPLITUDE,
    EXCITATIONS,
    RETURN_FRACTION,
    REVERSAL_BLOCK,
    REVERSAL_LEG_S,
    STEP_BLOCK,
    STEP_DWELL_S,
    UNIT,
    Excitation,
    IdentifyPlan,
    default_amplitude,
    default_max_delay,
    reversal_level,
    shaped_velocity,
)
from gfmav.identify_fit import (
    fit_json,
    fit_text,
    identify,
    identify_shaping,
    profile_toml,
    shaping_profile_toml,
    shaping_text,
)
from gfmav.identify_flight import (
    ARDUPILOT_DEAD_ZONE_FRACTION,
    CLOCK_BIN_S,
    HOLD_BEFORE_ENGAGE_S,
    KD_ACCEL,
    KP_ACCEL,
    KP_VELOCITY,
    SAMPLE_STALE_S,
    SHAPING_PARAMS,
    TELEMETRY_HZ,
    VELOCITY_OVERSHOOT,
    Flight,
    clock_map,
    fly_excitation,
)
from gfmav.identify_flight import _Abort as _Abort
from gfmav.identify_flight import _feedback as _feedback
from gfmav.identify_flight import _Streamer as _Streamer
from gfmav.runtime.priority import raised_priority
from gfmav.vehicle import MAX_DELAY_S as PROFILE_MAX_DELAY_S
from gfmav.vehicle import VehicleProfile, load_vehicle

__all__ = ["IdentifyPlan", "Flight", "Excitation", "fly_excitation", "identify", "shaped_velocity",
           "default_max_delay", "profile_toml", "fit_json", "fit_text", "add_subcommands", "EXCITATIONS",
           "identify_shaping", "shaping_profile_toml", "shaping_text", "default_amplitude", "reversal_level",
           "clock_map", "cmd_identify", "TELEMETRY_HZ", "HOLD_BEFORE_ENGAGE_S", "SAMPLE_STALE_S",
           "DEFAULT_AMPLITUDE", "UNIT", "KP_VELOCITY", "ARDUPILOT_VELOCITY_AMPLITUDE",
           "ARDUPILOT_DEAD_ZONE_FRACTION", "ARDUPILOT_MAX_DELAY_S", "KP_ACCEL", "KD_ACCEL", "STEP_DWELL_S",
           "ARDUPILOT_STEP_DWELL_S", "STEP_BLOCK", "REVERSAL_BLOCK", "REVERSAL_LEG_S", "CHIRP_HZ",
           "CHIRP_RAMP_S", "RETURN_FRACTION", "VELOCITY_OVERSHOOT", "SHAPING_PARAMS", "CLOCK_BIN_S"]

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


# --------------------------------------------------------------------------- command line


def _plan(args, profile: VehicleProfile) -> IdentifyPlan:
    checks = [("--duration", args.duration, 3.0, None), ("--max-speed", args.max_speed, 0.0, None),
              ("--max-distance", args.max_distance, 0.0, None), ("--altitude", args.altitude, 0.0, None),
              ("--rate-hz", args.rate_hz, 10.0, 100.0), ("--timeout", args.timeout, 0.0, None)]
    for flag, value, lo, hi in checks:
        if not (math.isfinite(value) and value > lo and (hi is None or value <= hi)):
            bound = f"in ({lo:g}, {hi:g}]" if hi is not None else f"> {lo:g}"
            raise ConfigError(f"{flag} must be {bound}, got {value:g}")
    if args.order not in (1, 2):
        raise ConfigError(f"--order must be 1 or 2, got {args.order}")
    if args.excitation == "reversals" and profile.input != "velocity":
        raise ConfigError(f"--excitation reversals flies velocity setpoints; {profile.name} takes "
                          f"{profile.input} input")
    if args.max_delay is not None and not (math.isfinite(args.max_delay) and 0 < args.max_delay <= PROFILE_MAX_DELAY_S):
        raise ConfigError(f"--max-delay must be in (0, {PROFILE_MAX_DELAY_S:g}] s, got {args.max_delay:g}")
    if args.amplitude is not None:
        limit = {"velocity": min(profile.limits.speed_m_s, args.max_speed),
                 "acceleration": profile.limits.accel_m_s2, "attitude": profile.limits.tilt_rad}[profile.input]
        if not (math.isfinite(args.amplitude) and 0 < args.amplitude <= limit):
            raise ConfigError(f"--amplitude must be in (0, {limit:g}] {UNIT[profile.input]} for {profile.name} "
                              f"({profile.input} input), got {args.amplitude:g}")
    return IdentifyPlan(excitation=args.excitation, amplitude=args.amplitude, duration_s=args.duration,
                        max_speed_m_s=args.max_speed, max_distance_m=args.max_distance,
                        altitude_m=args.altitude, rate_hz=args.rate_hz, seed=args.seed,
                        heartbeat_timeout_s=args.timeout, max_delay_s=args.max_delay)


def _out_path(args, name: str) -> Path:
    out = Path(args.out) if args.out else Path("vehicles") / f"{name}.toml"
    if out.suffix != ".toml":
        raise ConfigError(f"--out must be a .toml file, got {out}")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (--force replaces it)")
    return out


def cmd_identify(args) -> int:
    profile = load_vehicle(args.profile)
    plan = _plan(args, profile)
    name = args.name or (Path(args.out).stem if args.out else f"{profile.name}_identified")
    if not _NAME.match(name):
        raise ConfigError(f"--name must be letters, digits, '_', '-' or '.', got {name!r}")
    out = _out_path(args, name)
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    # a control loop while it flies, at the agents' priority (a CI run's at nice 10 beside a
    # flying mission went 0.9-1.0 s without running, and its fresh flight was predicted
    # 0.21-0.22 m/s RMS off instead of 0.12-0.155); the fits afterwards at the caller's
    with raised_priority():
        flight = asyncio.run(fly_excitation(profile, args.mavlink, plan, args.sysid, log))
    if args.save_data:
        flight.save(Path(args.save_data))
    reversals = plan.excitation == "reversals"
    if reversals:
        fit = identify_shaping(profile, flight, args.delay, plan.max_delay_s)
        text = shaping_profile_toml(fit, profile, name, flight, args.delay)
    else:
        fit = identify(profile, flight, args.order, args.delay, plan.max_delay_s)
        text = profile_toml(fit, profile, name, flight, plan.excitation, pade=args.pade)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial.toml")  # a profile file the loader reads
    tmp.write_text(text)
    try:
        load_vehicle(tmp)
    except GfmavError as e:
        tmp.unlink()
        raise GfmavError(f"the identified profile does not load: {e}") from None
    tmp.replace(out)
    if args.json:
        print(json.dumps({"profile": str(out), **dataclasses.asdict(fit)} if reversals
                         else fit_json(fit, flight, str(out))))
    else:
        print(shaping_text(fit, profile, flight, plan) if reversals else fit_text(fit, profile, flight, plan))
        print(f"profile written to {out}")
    return 0


def add_subcommands(sub) -> None:
    """Register ``gfmav identify`` on the CLI's subparsers."""
    p = sub.add_parser("identify", help="fly an excitation and fit a vehicle profile's closed-loop model",
                       description="Fly a short, bounded excitation and fit the vehicle's closed-loop "
                                   "model; write it as a vehicle profile (details: the gfmav.identify "
                                   "module's documentation).")
    p.add_argument("profile", metavar="PROFILE",
                   help="an existing vehicle profile (name or .toml): autopilot, frame, input kind, limits")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="MAVLink connection string, e.g. udpin:127.0.0.1:14540")
    p.add_argument("--sysid", type=int, default=None, metavar="N", help="expected system id (default: the first heard)")
    p.add_argument("--order", type=int, default=1, metavar="1|2", help="order of the velocity response (default 1)")
    p.add_argument("--delay", action="store_true",
                   help="also estimate a pure input delay (0 to --max-delay), written as the profile's delay_s")
    p.add_argument("--max-delay", type=float, default=None, metavar="S",
                   help="upper end of the delay search, s (default 1 for an ArduPilot velocity input, else 0.5)")
    p.add_argument("--pade", action="store_true",
                   help="write the delay into the model as a first-order Pade state instead of delay_s")
    p.add_argument("--excitation", choices=EXCITATIONS, default="steps", help="excitation signal (default steps)")
    p.add_argument("--amplitude", type=float, default=None, metavar="A",
                   help="excitation amplitude in the input's unit (default 1 m/s, 0.8 m/s for ArduPilot, "
                        "1 m/s^2 or 0.08 rad)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="excitation length, s (default 20)")
    p.add_argument("--max-speed", type=float, default=3.0, metavar="M",
                   help="largest commanded speed and abort threshold, m/s (default 3)")
    p.add_argument("--max-distance", type=float, default=10.0, metavar="M",
                   help="abort beyond this distance from the start, m (default 10)")
    p.add_argument("--altitude", type=float, default=5.0, metavar="M", help="altitude above home, m (default 5)")
    p.add_argument("--rate-hz", type=float, default=50.0, metavar="HZ", help="setpoint rate (default 50)")
    p.add_argument("--seed", type=int, default=1, help="seed of the step sequence (default 1)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S",
                   help="longest wait for the vehicle's heartbeat, s (default 30)")
    p.add_argument("--out", metavar="FILE", help="profile to write (default vehicles/NAME.toml)")
    p.add_argument("--name", help="profile name (default: the --out file's stem, or PROFILE_identified)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.add_argument("--save-data", metavar="FILE.npz", help="also save the flight's recording")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object (progress on stderr)")
    p.set_defaults(func=cmd_identify)
