"""``gfmav monitor --record FILE``: an MCAP recording of the traffic the monitor receives
(:class:`NetRecorder`; its channels and schemas, :data:`NET_SCHEMAS`, are described in the
docstring of :mod:`gfmav.monitor`, "the module docstring" below).

Imports the mcap package's writer (deferred), gfmav's version, :mod:`gfmav.errors` and
:mod:`gfmav.monitor_snapshot`; the bus's message classes only for annotations.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gfmav import __version__
from gfmav.errors import RecordingError
from gfmav.monitor_snapshot import MissionInfo

if TYPE_CHECKING:
    from gfmav.bus.payload import StateMsg, TelemetryMsg

FLUSH_PERIOD_S = 0.5
"""Wall time between two chunk flushes of a :class:`NetRecorder`: what a kill can lose, in s."""

_NUM = {"type": "number"}
_OPT = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _schema(title: str, description: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": props,
            "required": list(props)}


NET_SCHEMAS: dict[str, dict] = {
    "gfmav.NetMeta": _schema("gfmav.NetMeta", "What the monitor listened to.", {
        "format": {"const": "gfmav.net"}, "version": {"type": "integer"}, "mission": _STR,
        "mission_file": {"type": ["string", "null"]},
        "connect": {"type": "array", "items": _STR}, "started_wall_s": _NUM,
        "roster": {"type": "object", "description": "agent id -> {role, group}"},
        "D_CA_min_m": _OPT, "D_CM_max_m": _OPT}),
    "gfmav.NetTelemetry": _schema("gfmav.NetTelemetry", "One TelemetryMsg as received.", {
        "agent": _STR, "seq": {"type": "integer"}, "stamp_s": _NUM, "wall_s": _NUM,
        "role": _STR, "group": _STR, "mode": _STR, "armed": _BOOL, "degraded": _BOOL,
        "heartbeat_age_s": _OPT,
        "neighbour_ages_s": {"type": "object", "additionalProperties": _NUM},
        "loop_rate_hz": _NUM, "tracking_error_m": _OPT, "leader_observer_error": _OPT,
        "state_observer_error": _OPT, "nearest_distance_m": _OPT,
        "safety_events": {"type": "integer"}, "alt_m": _NUM, "y": _VEC,
        "warning": {"type": ["string", "null"]}}),
    "gfmav.NetState": _schema("gfmav.NetState", "One StateMsg as received.", {
        "agent": _STR, "seq": {"type": "integer"}, "stamp_s": _NUM, "wall_s": _NUM,
        "y": _VEC, "yhat": _VEC, "degraded": _BOOL, "leader": _BOOL,
        "vel": {"type": ["array", "null"], "items": _NUM},
        "eta": {"type": ["array", "null"], "items": _NUM}}),
    "gfmav.NetPresence": _schema("gfmav.NetPresence", "A liveliness token change.", {
        "agent": _STR, "alive": _BOOL}),
    "gfmav.NetMalformed": _schema("gfmav.NetMalformed", "A refused payload.", {
        "key": _STR, "reason": _STR, "size": {"type": "integer"}, "head_hex": _STR}),
}

TOPIC_NET_META = "/gfmav/net/meta"
TOPIC_NET_TELEMETRY = "/gfmav/net/telemetry/"
TOPIC_NET_STATE = "/gfmav/net/state/"
TOPIC_NET_PRESENCE = "/gfmav/net/presence"
TOPIC_NET_MALFORMED = "/gfmav/net/malformed"


def _ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _msg_dict(msg: Any) -> dict:
    out = {}
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, Mapping):
            v = dict(v)
        out[f.name] = v
    return out


class NetRecorder:
    """MCAP recording of the traffic the monitor receives (channels: module docstring).

    Parameters
    ----------
    path : str or Path
        The file to write (overwritten).
    info : MissionInfo
        Written into the meta message.
    connect : list of str
        The Zenoh endpoints the monitor connected to (meta).
    flush_period_s : float
        Wall time between two chunk flushes (:meth:`tick` flushes when it has passed).

    Raises
    ------
    RecordingError
        If the file cannot be created.

    Notes
    -----
    Use as a context manager, or call :meth:`close`, which writes the MCAP index.
    """

    def __init__(self, path: str | Path, info: MissionInfo, connect: list[str],
                 flush_period_s: float = FLUSH_PERIOD_S) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.messages = 0
        self._period = float(flush_period_s)
        self._closed = False
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{path}: cannot write the recording ({exc.strerror})") from None
        try:
            self._writer = Writer(self._file)
            self._writer.start(profile="", library=f"gfmav-monitor/{__version__}; mcap-python")
            self._schema = {name: self._writer.register_schema(name, "jsonschema", _dumps(s))
                            for name, s in NET_SCHEMAS.items()}
            self._channels: dict[str, int] = {}
            now = time.time()
            self._put(TOPIC_NET_META, "gfmav.NetMeta", {
                "format": "gfmav.net", "version": 1, "mission": info.name,
                "mission_file": info.path, "connect": list(connect), "started_wall_s": now,
                "roster": {a: {"role": r, "group": info.groups.get(a)}
                           for a, r in info.roles.items()},
                "D_CA_min_m": info.D_CA_min, "D_CM_max_m": info.D_CM_max}, now, now)
            self.flush()
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()

    def _put(self, topic: str, schema: str, obj: dict, log_s: float, publish_s: float) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(
                topic, "json", self._schema[schema])
        self._writer.add_message(ch, _ns(log_s), _dumps(obj), _ns(publish_s))
        self.messages += 1

    def telemetry(self, msg: TelemetryMsg, arrival_wall_s: float) -> None:
        """Record one telemetry message that arrived at `arrival_wall_s` (unix s)."""
        self._put(TOPIC_NET_TELEMETRY + msg.agent, "gfmav.NetTelemetry", _msg_dict(msg),
                  arrival_wall_s, msg.wall_s)

    def state(self, msg: StateMsg, arrival_wall_s: float) -> None:
        """Record one state message that arrived at `arrival_wall_s` (unix s)."""
        self._put(TOPIC_NET_STATE + msg.agent, "gfmav.NetState", _msg_dict(msg),
                  arrival_wall_s, msg.wall_s)

    def presence(self, agent: str, alive: bool, arrival_wall_s: float) -> None:
        """Record a liveliness token change."""
        self._put(TOPIC_NET_PRESENCE, "gfmav.NetPresence", {"agent": agent, "alive": alive},
                  arrival_wall_s, arrival_wall_s)

    def malformed(self, key: str, reason: str, data: bytes, arrival_wall_s: float) -> None:
        """Record a refused payload (its size and first 32 bytes)."""
        self._put(TOPIC_NET_MALFORMED, "gfmav.NetMalformed",
                  {"key": key, "reason": reason, "size": len(data), "head_hex": data[:32].hex()},
                  arrival_wall_s, arrival_wall_s)

    def tick(self) -> None:
        """Flush if the flush period has passed since the last flush."""
        if time.monotonic() - self._last_flush >= self._period:
            self.flush()

    def flush(self) -> None:
        """Close the current chunk and push it to the operating system."""
        if not self._closed:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the MCAP index and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> NetRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
