"""Vehicle profiles (``vehicles/*.toml``): the linear model of a vehicle with its autopilot's
inner loop closed, the meaning of its input, its limits and its autopilot flavour (SPEC §4)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from gfmav.core.dynamics import LinearModel
from gfmav.core.plant import AccelShaper
from gfmav.errors import ConfigError
from gfmav.strict_toml import Table, read_toml

__all__ = [
    "AUTOPILOTS", "FRAMES", "INPUT_KINDS", "Limits", "StubParams", "VehicleProfile",
    "load_vehicle", "vehicle_dirs", "GRAVITY_M_S2",
]

AUTOPILOTS = ("px4", "ardupilot", "stub")
FRAMES = ("multirotor", "rover")
INPUT_KINDS = ("velocity", "acceleration", "attitude")
PARAM_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,15}")
"""A MAVLink parameter id as ArduPilot and PX4 name them."""
GRAVITY_M_S2 = 9.80665
MAX_DELAY_S = 2.0
"""Longest inner-loop input delay a profile may declare, s."""
DISTURBANCES = ("none", "input")
"""``[gains] disturbance``: what the own-state observer estimates besides the state."""
MAX_STATES = 16
"""Most states of a profile's model (the regulator equations (4) have ``n n0`` unknowns per
matrix and are solved densely: 16 states take milliseconds, 64 take a minute)."""
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}")  # what `gfmav identify --name` writes


@dataclass(frozen=True)
class Limits:
    """Bounds the runtime applies to the law's output before it is streamed."""

    speed_m_s: float = 10.0
    """Largest horizontal speed setpoint (velocity input), m/s."""
    accel_m_s2: float = 5.0
    """Largest horizontal acceleration setpoint (acceleration input), m/s²."""
    tilt_rad: float = 0.5
    """Largest tilt per axis (attitude input), rad."""
    climb_m_s: float = 3.0
    """Largest climb or sink rate, m/s."""
    shaping_accel_m_s2: float | None = None
    """The autopilot's own bound on the horizontal acceleration it flies, m/s² (ArduCopter
    ``WPNAV_ACCEL`` in GUIDED velocity control, PX4 ``MPC_ACC_HOR``); None: the linear model
    alone. The twin and the stub fly it (:mod:`gfmav.core.plant`), the barrier brakes within it."""
    shaping_jerk_m_s3: float | None = None
    """The autopilot's bound on the rate of change of that acceleration, m/s³ (ArduCopter
    ``PSC_JERK_XY``); only with ``shaping_accel_m_s2``."""


@dataclass(frozen=True)
class StubParams:
    """How the built-in stub vehicle flies this profile outside the linear model."""

    alt_tau_s: float = 1.0
    """Time constant of the first-order altitude response, s."""
    tracker_kp: float = 1.0
    """Position tracker gain (position setpoints on a non-position profile), 1/s."""
    tracker_kv: float = 2.0
    """Position tracker velocity gain, 1/s."""
    boot_delay_s: float = 0.0
    """Time after start before the vehicle is armable (estimator warm-up), s."""


@dataclass(frozen=True, eq=False)
class VehicleProfile:
    """One vehicle type: model, input meaning, limits, autopilot.

    The state order is free; the output ``y = C x`` is the horizontal position
    ``[north, east]`` in metres, and ``C A x + C B u`` its velocity.
    """

    name: str
    """Profile name (the file stem)."""
    path: str
    """File the profile was read from."""
    autopilot: str
    """Autopilot flavour: ``px4``, ``ardupilot`` or ``stub``."""
    frame: str
    """``multirotor`` (flies at an altitude) or ``rover`` (ground)."""
    input: str
    """What ``u`` is on the wire: ``velocity`` (m/s north, east), ``acceleration`` (m/s² north, east)
    or ``attitude`` (``[tilt_n, tilt_e]`` rad, ``tilt_n = -pitch``, ``tilt_e = roll``, yaw 0)."""
    model: LinearModel
    """``(A, B, C)`` with the autopilot's inner loop closed."""
    limits: Limits = field(default_factory=Limits)
    K1: np.ndarray | None = None
    """Optional state-feedback gain (``A + B K1`` Hurwitz)."""
    L0: np.ndarray | None = None
    """Optional observer gain (``A + L0 C`` Hurwitz)."""
    lqr_Q: np.ndarray | None = None
    """LQR state weight used when ``K1`` is not given (default identity)."""
    lqr_R: np.ndarray | None = None
    """LQR input weight used when ``K1`` is not given (default identity)."""
    description: str = ""
    stub: StubParams = field(default_factory=StubParams)
    delay_s: float = 0.0
    """Input delay of the autopilot's inner loop, s (``gfmav identify --delay`` fits it): the
    model's ``u`` acts this much after it is sent. The offline twin applies it; the law
    and the stub do not."""
    identified_at: dict[str, float] = field(default_factory=dict)
    """``[identified_at]``: autopilot parameters the profile's model and bounds were
    identified at (``WP_ACC = 2.5``); before the start an agent reads them from its vehicle
    and refuses to fly one where they differ (:mod:`gfmav.runtime.vehicle_params`)."""
    disturbance: str = "none"
    """``[gains] disturbance``: ``"input"`` makes the own-state observer estimate a constant
    input disturbance and the law cancel it (a gain error, drag, wind, battery sag: what the
    vehicle does that the model does not say); ``"none"`` flies law (21) as the paper has it.
    With ``"input"`` a given ``L0`` is the gain of that observer: ``n + m`` rows, and a
    column per measurement (position, and velocity where ``C B = 0``); the design checks
    its shape."""

    @property
    def estimates_disturbance(self) -> bool:
        """``[gains] disturbance = "input"``."""
        return self.disturbance == "input"

    def available_accel(self) -> float:
        """The horizontal acceleration a vehicle of this profile can fly in any direction,
        m/s²: its input bound through ``C A B`` (the least singular value: a disk of inputs
        for velocity and acceleration, the disk inside the tilt box for attitude), and the
        autopilot's own bound (``shaping_accel_m_s2``) when it has one; 0 for relative degree
        one (no bound to brake with). Drag only helps braking."""
        m, lim = self.model, self.limits
        sigma = float(np.linalg.svd(m.C @ m.A @ m.B, compute_uv=False).min())
        if np.abs(m.C @ m.B).max() > 1e-12:
            sigma = 0.0
        bound = {"velocity": lim.speed_m_s, "acceleration": lim.accel_m_s2,
                 "attitude": lim.tilt_rad}[self.input]
        a = sigma * bound
        if lim.shaping_accel_m_s2 is not None:
            a = min(a, lim.shaping_accel_m_s2)
        return a


def vehicle_dirs() -> list[Path]:
    """Where profile names are looked up: ``./vehicles`` first, then the shipped profiles."""
    dirs = [Path.cwd() / "vehicles"]
    shipped = resources.files("gfmav").joinpath("data", "vehicles")
    dirs.append(Path(str(shipped)))
    source = Path(__file__).resolve().parent.parent / "vehicles"
    dirs.append(source)
    return dirs


def resolve_vehicle(name_or_path: str, relative_to: Path | None = None) -> Path:
    """A profile path from a file path or a bare profile name.

    Raises
    ------
    ConfigError
        Not found, or a path that does not name a ``.toml`` file (a profile is never read
        from an arbitrary file such as ``/etc/passwd``).
    """
    shown = repr(name_or_path) if len(name_or_path) <= 200 else f"{name_or_path[:160]!r}..."
    if len(name_or_path) > 4096 or "\0" in name_or_path:
        raise ConfigError(f"vehicle profile {shown} is not a profile name or a path")
    p = Path(name_or_path)
    candidates = []
    explicit = p.suffix == ".toml" or "/" in name_or_path
    if explicit:
        if p.suffix != ".toml":
            raise ConfigError(f"vehicle profile {shown} is not a .toml file (a profile is a name "
                              "from vehicles/ or a path to a .toml profile)")
        candidates.append(p if p.is_absolute() or relative_to is None else relative_to / p)
        candidates.append(p)
    else:
        if relative_to is not None:
            candidates.append(relative_to / "vehicles" / f"{name_or_path}.toml")
            candidates.append(relative_to.parent / "vehicles" / f"{name_or_path}.toml")
        candidates += [d / f"{name_or_path}.toml" for d in vehicle_dirs()]
    for c in candidates:
        try:
            # a path is returned if it exists at all, so that read_toml says what it is instead
            if c.is_file() or (explicit and c.exists()):
                return c
        except OSError:  # a name too long for the file system is not found, not a traceback
            continue
    raise ConfigError(f"vehicle profile {shown} not found (looked in "
                      f"{', '.join(str(c.parent) for c in candidates[:3])})")


def load_vehicle(name_or_path: str | Path, relative_to: Path | None = None) -> VehicleProfile:
    """Read and validate a vehicle profile.

    Raises
    ------
    ConfigError
        One line naming the file and key: not a regular ``.toml`` file of at most 32 MiB,
        malformed TOML, unknown keys, wrong shapes, numbers out of their stated range,
        LQR weights that are not symmetric positive (semi)definite, ``rank B < m``.
    """
    path = resolve_vehicle(str(name_or_path), relative_to)
    t = Table(read_toml(path), str(path))
    name = t.str("name", path.stem)
    if t.has("name") and not _NAME.fullmatch(name):
        raise t.error("name", f"{name!r}: 1 to 64 letters, digits, '_', '-' or '.', not starting with '-' or '.'")
    autopilot = t.str("autopilot", "stub", AUTOPILOTS)
    frame = t.str("frame", "multirotor", FRAMES)
    kind = t.str("input", choices=INPUT_KINDS)
    description = t.str("description", "", max_len=4096)
    delay_s = t.float("delay_s", 0.0, ge=0, le=MAX_DELAY_S)

    mt = t.table("model")
    A = mt.matrix("A")
    if A.shape[0] != A.shape[1]:
        raise mt.error("A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
    n = A.shape[0]
    if n > MAX_STATES:
        raise mt.error("A", f"at most {MAX_STATES} states, got {n}")
    B = mt.matrix("B")
    if B.shape[0] != n:
        raise mt.error("B", f"must have {n} rows (the size of A), got {B.shape[0]}")
    C = mt.matrix("C")
    if C.shape != (2, n):
        raise mt.error("C", f"must be 2x{n} (horizontal position [north, east]), "
                            f"got {C.shape[0]}x{C.shape[1]}")
    mt.done()
    m = B.shape[1]
    if np.linalg.matrix_rank(B) < m:
        raise t.error("model.B", f"rank B = {np.linalg.matrix_rank(B)} < m = {m} (Eq. 1 needs full column rank)")
    if m != 2:
        raise t.error("model.B", f"the input must be 2-D (north, east) for a {kind} setpoint, got m = {m}")

    lt = t.table("limits", None)
    limits = Limits()
    if lt is not None:
        limits = Limits(
            speed_m_s=lt.float("speed_m_s", Limits.speed_m_s, gt=0, le=1000),
            accel_m_s2=lt.float("accel_m_s2", Limits.accel_m_s2, gt=0, le=1e4),
            tilt_rad=lt.float("tilt_rad", Limits.tilt_rad, gt=0, lt=np.pi / 2),
            climb_m_s=lt.float("climb_m_s", Limits.climb_m_s, gt=0, le=100),
            shaping_accel_m_s2=lt.float("shaping_accel_m_s2", None, gt=0, le=1e4),
            shaping_jerk_m_s3=lt.float("shaping_jerk_m_s3", None, gt=0, le=1e5),
        )
        if limits.shaping_jerk_m_s3 is not None and limits.shaping_accel_m_s2 is None:
            raise lt.error("shaping_jerk_m_s3", "needs shaping_accel_m_s2 (the jerk bound shapes "
                           "the bounded acceleration)")
        if limits.shaping_accel_m_s2 is not None:
            try:
                AccelShaper(LinearModel(A, B, C), limits.shaping_accel_m_s2)
            except ValueError as e:
                raise lt.error("shaping_accel_m_s2", str(e)) from None
        lt.done()

    gt = t.table("gains", None)
    K1 = L0 = None
    lqr_Q = lqr_R = None
    disturbance = "none"
    if gt is not None:
        disturbance = gt.str("disturbance", "none", choices=DISTURBANCES)
        K1 = gt.matrix("K1", None, shape=(m, n))
        L0 = gt.matrix("L0", None, shape=None if disturbance == "input" else (n, 2))
        lqr_Q = gt.matrix("lqr_Q", None, shape=(n, n), definite="semidefinite")
        lqr_R = gt.matrix("lqr_R", None, shape=(m, m), definite="positive")
        gt.done()

    st = t.table("stub", None)
    stub = StubParams()
    if st is not None:
        stub = StubParams(
            alt_tau_s=st.float("alt_tau_s", StubParams.alt_tau_s, gt=0, le=100),
            tracker_kp=st.float("tracker_kp", StubParams.tracker_kp, gt=0, le=100),
            tracker_kv=st.float("tracker_kv", StubParams.tracker_kv, gt=0, le=100),
            boot_delay_s=st.float("boot_delay_s", StubParams.boot_delay_s, ge=0, le=600),
        )
        st.done()
    it = t.table("identified_at", None)
    identified_at: dict[str, float] = {}
    if it is not None:
        for key in sorted(it.data):
            if not PARAM_NAME.fullmatch(key):
                raise it.error(key, "not a MAVLink parameter name (1 to 16 of A-Z, 0-9, '_')")
            identified_at[key] = it.float(key, ge=-1e9, le=1e9)
        it.done()
    t.done()
    return VehicleProfile(
        name=name, path=str(path), autopilot=autopilot, frame=frame, input=kind,
        model=LinearModel(A, B, C), limits=limits, K1=K1, L0=L0, lqr_Q=lqr_Q, lqr_R=lqr_R,
        description=description, stub=stub, delay_s=delay_s, identified_at=identified_at,
        disturbance=disturbance,
    )
