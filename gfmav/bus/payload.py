"""Binary payloads of the gfmav bus: a versioned, little-endian codec.

Every payload starts with the same four bytes, so a receiver can reject foreign or
future data before reading further:

======  ====  ============================================================
offset  size  field
======  ====  ============================================================
0       2     magic ``b"GF"`` (``0x47 0x46``)
2       1     version, :data:`VERSION` (a change of layout bumps it)
3       1     kind: 1 state, 2 telemetry, 3 ready
======  ====  ============================================================

The layout of each kind after the header is given in the docstring of
:class:`StateMsg`, :class:`TelemetryMsg` and :class:`ReadyMsg`. Messages are frozen
dataclasses that validate their fields when built, so a message that exists can be
encoded, and :func:`decode` either returns a valid message or raises
:class:`PayloadError` with a one-line reason: nothing else escapes it.
"""

import json
import math
import numbers
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

import numpy as np

from gfmav.bus.keys import MAX_NAME_LEN, check_name
from gfmav.errors import ConfigError, GfmavError

__all__ = [
    "MAGIC",
    "VERSION",
    "MAX_DIM",
    "MAX_TELEMETRY_BYTES",
    "PayloadError",
    "StateMsg",
    "TelemetryMsg",
    "ReadyMsg",
    "Message",
    "encode",
    "decode",
]

MAGIC = b"GF"
"""First two bytes of every gfmav payload."""

VERSION = 1
"""Payload layout version written by :func:`encode` and the only one :func:`decode` reads."""

MAX_DIM = 16
"""Largest output dimension ``p`` a state or telemetry payload may carry."""

MAX_TELEMETRY_BYTES = 8192
"""Largest JSON body of a telemetry payload, in bytes."""

_MAX_TEXT = 64
_MAX_NEIGHBOURS = 64
_U32_MAX = 2**32 - 1

_KIND_STATE = 1
_KIND_TELEMETRY = 2
_KIND_READY = 3

_HEADER = struct.Struct("<2sBB")
_STATE_FIXED = struct.Struct("<IddBBB")  # seq, stamp_s, wall_s, flags, p, name length
_READY_FIXED = struct.Struct("<ddBB")  # start_epoch_s, own_s, ready, name length
_TELEMETRY_LEN = struct.Struct("<H")

_FLAG_DEGRADED = 0x01
_FLAG_LEADER = 0x02
_FLAG_EXTENDED = 0x04
_FLAG_PLAN = 0x08
_FLAG_ALT = 0x10


class PayloadError(GfmavError, ValueError):
    """A payload cannot be decoded, or a message field cannot be encoded."""


def _agent(value: Any, what: str = "agent") -> str:
    try:
        return check_name(value, what)
    except ConfigError as exc:
        raise PayloadError(str(exc)) from None


def _float(name: str, value: Any) -> float:
    if type(value) is float:  # the common case, without the ABC check below
        if not math.isfinite(value):
            raise PayloadError(f"field {name} is not finite ({value})")
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise PayloadError(f"field {name} must be a number, not {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise PayloadError(f"field {name} is not finite ({out})")
    return out


def _optional_float(name: str, value: Any) -> float | None:
    return None if value is None else _float(name, value)


def _floats(name: str, value: Any) -> tuple[float, ...]:
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise PayloadError(f"field {name} must be 1-D, not of shape {value.shape}")
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise PayloadError(f"field {name} must be a sequence of numbers")
    out = tuple(value)
    if not all(type(v) is float and math.isfinite(v) for v in out):
        out = tuple(_float(f"{name}[{k}]", v) for k, v in enumerate(out))
    if not 1 <= len(out) <= MAX_DIM:
        raise PayloadError(f"field {name} has {len(out)} values, expected 1 to {MAX_DIM}")
    return out


def _int(name: str, value: Any, hi: int) -> int:
    if type(value) is not int and (
        isinstance(value, bool) or not isinstance(value, numbers.Integral)
    ):
        raise PayloadError(f"field {name} must be an integer, not {type(value).__name__}")
    out = int(value)
    if not 0 <= out <= hi:
        raise PayloadError(f"field {name} = {out} is outside 0..{hi}")
    return out


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise PayloadError(f"field {name} must be a bool, not {type(value).__name__}")
    return bool(value)


def _text(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise PayloadError(f"field {name} must be a string, not {type(value).__name__}")
    if len(value) > _MAX_TEXT or not value.isprintable():
        raise PayloadError(f"field {name} must be at most {_MAX_TEXT} printable characters")
    return value


def _set(msg: object, name: str, value: Any) -> None:
    object.__setattr__(msg, name, value)


@dataclass(frozen=True)
class StateMsg:
    """What an agent's neighbours need each step (SPEC §4), on ``.../<agent>/state``.

    Layout after the 4-byte header (little endian), ``n`` the name length and ``p``
    the output dimension; ``27 + n + 16 p`` bytes in all:

    =========  =====  ====================================================
    offset     size   field
    =========  =====  ====================================================
    4          4      ``seq``, u32
    8          8      ``stamp_s``, f64
    16         8      ``wall_s``, f64
    24         1      flags: bit 0 ``degraded``, bit 1 ``leader``, others 0
    25         1      ``p``, u8, 1 to :data:`MAX_DIM`
    26         1      ``n``, u8, 1 to 64
    27         n      ``agent``, ASCII
    27+n       8p     ``y``, p × f64
    27+n+8p    8p     ``yhat``, p × f64
    =========  =====  ====================================================

    With flag bit 2 (``extended``) set, the output rate and the full leader-observer
    state follow, so a receiver can predict both to its own tick time:

    ==========  =====  ===================================================
    27+n+16p    8p     ``vel``, p × f64 (``y'``, m/s)
    27+n+24p    1      ``n0``, u8, 1 to :data:`MAX_DIM`
    28+n+24p    8 n0   ``eta``, n0 × f64 (``η̂_i``; a leader sends ``x_0``)
    ==========  =====  ===================================================

    With flag bit 3 (``plan``, only beside ``extended``) a follower's barrier prediction
    follows (:mod:`gfmav.core.barrier`): when its latest command acts, and its output and
    output rate then:

    ===============  =====  ==============================================
    29+n+24p+8n0     8      ``plan_t``, f64 (mission time, s)
    37+n+24p+8n0     8p     ``plan_y``, p × f64
    37+n+32p+8n0     8p     ``plan_vel``, p × f64
    ===============  =====  ==============================================

    With flag bit 4 (``alt``) the measured altitude (m above the mission origin) ends the
    message, 8 bytes (f64): what a follower flying altitude slots (:mod:`gfmav.core.vertical`)
    needs to judge its distances in three dimensions.

    Sequences (lists, tuples, 1-D arrays) given for `y` and `yhat` are stored as
    tuples of float.
    """

    agent: str
    """Id of the publishing agent (a key chunk, see :func:`~gfmav.bus.keys.check_name`)."""
    seq: int
    """Sequence number, u32, incremented by one per published message."""
    stamp_s: float
    """Mission-clock time the values refer to, in s."""
    wall_s: float
    """Wall-clock (unix) time of publication, in s; for latency figures only."""
    y: tuple[float, ...]
    """The agent's measured output ``y_i`` in the mission frame (m for positions)."""
    yhat: tuple[float, ...]
    """``ŷ_i = C_0 η̂_i`` for a follower; a leader sends ``y`` again."""
    degraded: bool = False
    """True while the agent runs on stale or missing inputs."""
    leader: bool = False
    """True for a leader agent."""
    vel: tuple[float, ...] | None = None
    """Optional ``y'_i`` at ``stamp_s`` (m/s); sent together with ``eta``."""
    eta: tuple[float, ...] | None = None
    """Optional ``η̂_i`` (a leader: its state ``x_0``) at ``stamp_s``."""
    plan: tuple[float, tuple[float, ...], tuple[float, ...]] | None = None
    """Optional barrier prediction ``(t, y, y')``: the output when the latest command acts."""
    alt_m: float | None = None
    """Optional measured altitude, m above the mission origin."""

    def __post_init__(self) -> None:
        _set(self, "agent", _agent(self.agent))
        if self.alt_m is not None:
            _set(self, "alt_m", _float("alt_m", self.alt_m))
        if self.plan is not None:
            if self.vel is None:
                raise PayloadError("plan is sent only with vel and eta")
            try:
                t_plan, y_plan, v_plan = self.plan
            except (TypeError, ValueError):
                raise PayloadError("plan must be (t, y, vel)") from None
            plan = (_float("plan_t", t_plan), _floats("plan_y", y_plan), _floats("plan_vel", v_plan))
            if not len(plan[1]) == len(plan[2]) == len(self.y):
                raise PayloadError(f"plan has {len(plan[1])} and {len(plan[2])} values but y has "
                                   f"{len(self.y)}")
            _set(self, "plan", plan)
        if (self.vel is None) != (self.eta is None):
            raise PayloadError("vel and eta are sent together or not at all")
        if self.vel is not None:
            _set(self, "vel", _floats("vel", self.vel))
            _set(self, "eta", _floats("eta", self.eta))
            if len(self.vel) != len(self.y):
                raise PayloadError(f"vel has {len(self.vel)} values but y has {len(self.y)}")
        _set(self, "seq", _int("seq", self.seq, _U32_MAX))
        _set(self, "stamp_s", _float("stamp_s", self.stamp_s))
        _set(self, "wall_s", _float("wall_s", self.wall_s))
        _set(self, "y", _floats("y", self.y))
        _set(self, "yhat", _floats("yhat", self.yhat))
        if len(self.y) != len(self.yhat):
            raise PayloadError(f"y has {len(self.y)} values but yhat has {len(self.yhat)}")
        _set(self, "degraded", _bool("degraded", self.degraded))
        _set(self, "leader", _bool("leader", self.leader))


@dataclass(frozen=True)
class ReadyMsg:
    """One agent's vote in the start barrier, on ``.../<agent>/ready``.

    Layout after the 4-byte header (little endian), ``22 + n`` bytes in all:

    ======  ====  ===================================================
    offset  size  field
    ======  ====  ===================================================
    4       8     ``start_epoch_s``, f64
    12      8     ``own_s``, f64
    20      1     ``ready``, 0 or 1
    21      1     ``n``, u8, 1 to 64
    22      n     ``agent``, ASCII
    ======  ====  ===================================================
    """

    agent: str
    """Id of the publishing agent."""
    ready: bool
    """True while the agent takes part in the barrier; False when it withdraws."""
    start_epoch_s: float
    """The start time this agent proposes, unix time in s (see :mod:`gfmav.bus.barrier`)."""
    own_s: float | None = None
    """The agent's own first proposal, fixed for its barrier's life (None: ``start_epoch_s``).
    The epoch must be one of the agents' own proposals, each as its agent sends it."""

    def __post_init__(self) -> None:
        _set(self, "agent", _agent(self.agent))
        _set(self, "ready", _bool("ready", self.ready))
        _set(self, "start_epoch_s", _float("start_epoch_s", self.start_epoch_s))
        _set(self, "own_s", self.start_epoch_s if self.own_s is None
             else _float("own_s", self.own_s))


@dataclass(frozen=True)
class TelemetryMsg:
    """An agent's health and errors for ``gfmav monitor``, on ``.../<agent>/telemetry``.

    Layout after the 4-byte header: a u16 length ``L`` (at most
    :data:`MAX_TELEMETRY_BYTES`), then ``L`` bytes of UTF-8 JSON holding one object
    whose keys are exactly this class's field names. Telemetry is not on the control
    path, so readability of the body is worth its size. ``None`` stands for a value
    that does not apply or is not known yet; NaN and infinities are refused.
    """

    agent: str
    """Id of the publishing agent."""
    seq: int
    """Sequence number, u32."""
    stamp_s: float
    """Mission-clock time of the figures, in s."""
    wall_s: float
    """Wall-clock (unix) time of publication, in s."""
    role: str
    """``"leader"`` or ``"follower"`` (free text, at most 64 characters)."""
    group: str
    """Name of the agent's group."""
    mode: str
    """Autopilot flight mode as the autopilot names it."""
    armed: bool
    """True while the vehicle is armed."""
    degraded: bool
    """True while the agent runs on stale or missing inputs."""
    heartbeat_age_s: float | None
    """Time since the autopilot's last heartbeat, in s; None before the first."""
    neighbour_ages_s: Mapping[str, float] = field(hash=False)
    """Age of the latest state from each neighbour heard from, agent → s (read-only)."""
    loop_rate_hz: float
    """Measured rate of the agent's control loop, in Hz."""
    tracking_error_m: float | None
    """Norm of the formation tracking error of this agent, in m."""
    leader_observer_error: float | None
    """Norm of ``ŷ_i − y_0`` (the leader observer's output error), in m; None for a leader."""
    state_observer_error: float | None
    """Norm of the state observer's output error ``C x̂_i − y_i``, in m."""
    nearest_distance_m: float | None
    """Distance to the nearest neighbour, in m; None when none is known."""
    safety_events: int
    """Count of safety interventions (limits, avoidance overrides) since start."""
    alt_m: float
    """Altitude above the home point (``−down``), in m."""
    y: tuple[float, ...]
    """Position output ``y_i`` in the mission frame, in m."""
    warning: str | None = None
    """What is wrong with the vehicle right now, e.g. that it does not follow its setpoints
    (free text, at most 64 characters); None when nothing is."""

    def __post_init__(self) -> None:
        _set(self, "agent", _agent(self.agent))
        _set(self, "seq", _int("seq", self.seq, _U32_MAX))
        if self.warning is not None:
            _set(self, "warning", _text("warning", self.warning))
        for name in ("stamp_s", "wall_s", "loop_rate_hz", "alt_m"):
            _set(self, name, _float(name, getattr(self, name)))
        for name in ("role", "group", "mode"):
            _set(self, name, _text(name, getattr(self, name)))
        for name in ("armed", "degraded"):
            _set(self, name, _bool(name, getattr(self, name)))
        for name in (
            "heartbeat_age_s",
            "tracking_error_m",
            "leader_observer_error",
            "state_observer_error",
            "nearest_distance_m",
        ):
            _set(self, name, _optional_float(name, getattr(self, name)))
        _set(self, "safety_events", _int("safety_events", self.safety_events, _U32_MAX))
        _set(self, "y", _floats("y", self.y))
        ages = self.neighbour_ages_s
        if not hasattr(ages, "items"):
            raise PayloadError("field neighbour_ages_s must be a mapping agent -> age in s")
        if len(ages) > _MAX_NEIGHBOURS:
            raise PayloadError(f"field neighbour_ages_s has more than {_MAX_NEIGHBOURS} entries")
        checked = {
            _agent(k, "neighbour"): _float(f"neighbour_ages_s[{k!r}]", v) for k, v in ages.items()
        }
        _set(self, "neighbour_ages_s", MappingProxyType(checked))


Message = StateMsg | TelemetryMsg | ReadyMsg
"""Any message of the bus."""

_TELEMETRY_FIELDS = tuple(f.name for f in fields(TelemetryMsg))


def _header(kind: int) -> bytes:
    return _HEADER.pack(MAGIC, VERSION, kind)


def _encode_state(msg: StateMsg) -> bytes:
    name = msg.agent.encode("ascii")
    flags = (_FLAG_DEGRADED if msg.degraded else 0) | (_FLAG_LEADER if msg.leader else 0)
    p = len(msg.y)
    ext = b""
    if msg.vel is not None:
        flags |= _FLAG_EXTENDED
        n0 = len(msg.eta)
        ext = struct.pack(f"<{p}dB{n0}d", *msg.vel, n0, *msg.eta)
        if msg.plan is not None:
            flags |= _FLAG_PLAN
            ext += struct.pack(f"<d{2 * p}d", msg.plan[0], *msg.plan[1], *msg.plan[2])
    if msg.alt_m is not None:
        flags |= _FLAG_ALT
        ext += struct.pack("<d", msg.alt_m)
    return b"".join(
        (
            _header(_KIND_STATE),
            _STATE_FIXED.pack(msg.seq, msg.stamp_s, msg.wall_s, flags, p, len(name)),
            name,
            struct.pack(f"<{2 * p}d", *msg.y, *msg.yhat),
            ext,
        )
    )


def _encode_ready(msg: ReadyMsg) -> bytes:
    name = msg.agent.encode("ascii")
    fixed = _READY_FIXED.pack(msg.start_epoch_s, msg.own_s, int(msg.ready), len(name))
    return _header(_KIND_READY) + fixed + name


def _encode_telemetry(msg: TelemetryMsg) -> bytes:
    obj = {name: getattr(msg, name) for name in _TELEMETRY_FIELDS}
    obj["neighbour_ages_s"] = dict(msg.neighbour_ages_s)
    obj["y"] = list(msg.y)
    body = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if len(body) > MAX_TELEMETRY_BYTES:
        raise PayloadError(f"telemetry body is {len(body)} bytes, more than {MAX_TELEMETRY_BYTES}")
    return _header(_KIND_TELEMETRY) + _TELEMETRY_LEN.pack(len(body)) + body


def encode(msg: Message) -> bytes:
    """Encode a message into its payload.

    Parameters
    ----------
    msg : StateMsg, TelemetryMsg or ReadyMsg
        The message; its fields were validated when it was built.

    Returns
    -------
    bytes
        The payload, header first.

    Raises
    ------
    PayloadError
        If `msg` is not a bus message, or a telemetry body exceeds
        :data:`MAX_TELEMETRY_BYTES`.
    """
    if isinstance(msg, StateMsg):
        return _encode_state(msg)
    if isinstance(msg, ReadyMsg):
        return _encode_ready(msg)
    if isinstance(msg, TelemetryMsg):
        return _encode_telemetry(msg)
    raise PayloadError(f"cannot encode a {type(msg).__name__}: not a bus message")


def _need(data: bytes, size: int, what: str) -> None:
    if len(data) < size:
        raise PayloadError(f"{what} payload truncated: {len(data)} bytes, need at least {size}")


def _exact(data: bytes, size: int, what: str) -> None:
    if len(data) != size:
        word = "truncated" if len(data) < size else "has trailing bytes"
        raise PayloadError(f"{what} payload {word}: {len(data)} bytes, expected {size}")


def _name(raw: bytes) -> str:
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise PayloadError("agent name is not ASCII") from None
    return _agent(text)


def _decode_state(data: bytes) -> StateMsg:
    start = _HEADER.size + _STATE_FIXED.size
    _need(data, start, "state")
    seq, stamp_s, wall_s, flags, p, n = _STATE_FIXED.unpack_from(data, _HEADER.size)
    if flags & ~(_FLAG_DEGRADED | _FLAG_LEADER | _FLAG_EXTENDED | _FLAG_PLAN | _FLAG_ALT):
        raise PayloadError(f"state payload has unknown flag bits 0x{flags:02x}")
    if not 1 <= p <= MAX_DIM:
        raise PayloadError(f"state payload dimension {p} is outside 1..{MAX_DIM}")
    if not 1 <= n <= MAX_NAME_LEN:
        raise PayloadError(f"state payload name length {n} is outside 1..{MAX_NAME_LEN}")
    vel = eta = plan = alt = None
    tail = 8 if flags & _FLAG_ALT else 0
    if flags & _FLAG_PLAN and not flags & _FLAG_EXTENDED:
        raise PayloadError("state payload has a plan without the extended fields")
    if flags & _FLAG_EXTENDED:
        base = start + n + 24 * p
        _need(data, base + 1, "state")
        n0 = data[base]
        if not 1 <= n0 <= MAX_DIM:
            raise PayloadError(f"state payload eta dimension {n0} is outside 1..{MAX_DIM}")
        end = base + 1 + 8 * n0
        _exact(data, end + (8 + 16 * p if flags & _FLAG_PLAN else 0) + tail, "state")
        vel = struct.unpack_from(f"<{p}d", data, start + n + 16 * p)
        eta = struct.unpack_from(f"<{n0}d", data, base + 1)
        if flags & _FLAG_PLAN:
            raw = struct.unpack_from(f"<d{2 * p}d", data, end)
            plan = (raw[0], raw[1:1 + p], raw[1 + p:])
    else:
        _exact(data, start + n + 16 * p + tail, "state")
    if tail:
        (alt,) = struct.unpack_from("<d", data, len(data) - 8)
    values = struct.unpack_from(f"<{2 * p}d", data, start + n)
    return StateMsg(
        vel=vel,
        eta=eta,
        plan=plan,
        alt_m=alt,
        agent=_name(data[start : start + n]),
        seq=seq,
        stamp_s=stamp_s,
        wall_s=wall_s,
        y=values[:p],
        yhat=values[p:],
        degraded=bool(flags & _FLAG_DEGRADED),
        leader=bool(flags & _FLAG_LEADER),
    )


def _decode_ready(data: bytes) -> ReadyMsg:
    start = _HEADER.size + _READY_FIXED.size
    _need(data, start, "ready")
    start_epoch_s, own_s, ready, n = _READY_FIXED.unpack_from(data, _HEADER.size)
    if ready not in (0, 1):
        raise PayloadError(f"ready payload has ready byte {ready}, expected 0 or 1")
    if not 1 <= n <= MAX_NAME_LEN:
        raise PayloadError(f"ready payload name length {n} is outside 1..{MAX_NAME_LEN}")
    _exact(data, start + n, "ready")
    return ReadyMsg(
        agent=_name(data[start : start + n]), ready=bool(ready), start_epoch_s=start_epoch_s,
        own_s=own_s,
    )


def _refuse_constant(name: str) -> float:
    raise PayloadError(f"telemetry body holds {name}, which is not a finite number")


def _decode_telemetry(data: bytes) -> TelemetryMsg:
    start = _HEADER.size + _TELEMETRY_LEN.size
    _need(data, start, "telemetry")
    (size,) = _TELEMETRY_LEN.unpack_from(data, _HEADER.size)
    if size > MAX_TELEMETRY_BYTES:
        raise PayloadError(f"telemetry body of {size} bytes exceeds {MAX_TELEMETRY_BYTES}")
    _exact(data, start + size, "telemetry")
    try:
        obj = json.loads(data[start:].decode("utf-8"), parse_constant=_refuse_constant)
    except PayloadError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise PayloadError("telemetry body is not UTF-8 JSON") from None
    except (ValueError, RecursionError) as exc:
        # Integers past the digit limit, or nesting past the recursion limit.
        raise PayloadError(f"telemetry body cannot be read: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise PayloadError("telemetry body is not a JSON object")
    if set(obj) != set(_TELEMETRY_FIELDS):
        missing = sorted(set(_TELEMETRY_FIELDS) - set(obj))
        extra = sorted(set(obj) - set(_TELEMETRY_FIELDS))
        raise PayloadError(f"telemetry body fields differ: missing {missing}, unknown {extra}")
    return TelemetryMsg(**obj)


_DECODERS = {
    _KIND_STATE: _decode_state,
    _KIND_TELEMETRY: _decode_telemetry,
    _KIND_READY: _decode_ready,
}


def decode(data: bytes | bytearray | memoryview) -> Message:
    """Decode a payload into its message.

    Parameters
    ----------
    data : bytes-like
        A whole payload, as received.

    Returns
    -------
    StateMsg, TelemetryMsg or ReadyMsg
        The message, with every field validated.

    Raises
    ------
    PayloadError
        On wrong magic, unknown version or kind, truncated or trailing data, non-finite
        floats, out-of-range or oversized fields. No other exception escapes.
    """
    try:
        data = bytes(data)
    except TypeError:
        raise PayloadError(f"payload must be bytes, not {type(data).__name__}") from None
    _need(data, _HEADER.size, "gfmav")
    magic, version, kind = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PayloadError(f"payload magic {magic!r} is not {MAGIC!r}: not a gfmav payload")
    if version != VERSION:
        raise PayloadError(
            f"payload version {version} is not supported (this build reads {VERSION})"
        )
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise PayloadError(f"payload kind {kind} is unknown")
    return decoder(data)
