"""Telemetry over Zenoh: each agent's health and errors, which ``gfmav monitor`` shows.

:class:`TelemetryPublisher` puts an agent's :class:`~gfmav.bus.payload.TelemetryMsg` on
``gfmav/<mission>/<agent>/telemetry``; :class:`TelemetryTable` subscribes to every
agent's telemetry of a mission and keeps the latest valid message of each. As for
neighbour state, the Zenoh callback only stores the payload and its arrival time.
"""

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from gfmav.bus._publisher import Publisher
from gfmav.bus.keys import all_telemetry_key, check_name, parse_key, telemetry_key
from gfmav.bus.payload import PayloadError, TelemetryMsg, decode
from gfmav.errors import ConfigError

__all__ = ["TelemetryPublisher", "TelemetryEntry", "TelemetryTable"]


class TelemetryPublisher(Publisher):
    """Publishes one agent's :class:`~gfmav.bus.payload.TelemetryMsg` on its telemetry key.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    mission, agent : str
        Mission and agent names (key chunks).

    Notes
    -----
    Congestion control DROP, express, priority DATA_LOW: telemetry yields to state.
    """

    _msg_type = TelemetryMsg
    _priority = zenoh.Priority.DATA_LOW

    def __init__(self, session: zenoh.Session, mission: str, agent: str) -> None:
        super().__init__(session, telemetry_key(mission, agent), agent)

    def publish(self, msg: TelemetryMsg) -> None:
        """Encode `msg` and put it on the telemetry key (PayloadError on a wrong agent)."""
        super().publish(msg)


@dataclass(frozen=True)
class TelemetryEntry:
    """An agent's latest valid telemetry, as seen at a snapshot."""

    msg: TelemetryMsg
    """The message."""
    received_s: float
    """When it arrived, on the table's clock, in s."""
    age_s: float
    """Snapshot time minus `received_s`, in s."""


class TelemetryTable:
    """Latest telemetry of every agent of a mission (``gfmav/<mission>/*/telemetry``).

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    mission : str
        Mission name.
    clock : callable, optional
        Returns the current time in s; ``time.monotonic`` by default.

    Notes
    -----
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        mission: str,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.mission = check_name(mission, "mission")
        self._clock = clock
        self._lock = threading.Lock()  # guards _arrivals, shared with Zenoh's thread
        self._read_lock = threading.Lock()  # guards _latest and _malformed
        self._arrivals: dict[str, tuple[bytes, float]] = {}
        self._latest: dict[str, tuple[TelemetryMsg, float]] = {}
        self._malformed: dict[str, int] = {}
        self._subscriber = session.declare_subscriber(all_telemetry_key(mission), self._hand_over)

    def _hand_over(self, sample: zenoh.Sample) -> None:
        # Runs on Zenoh's thread: a latest-value table, one item per key.
        if sample.kind == zenoh.SampleKind.PUT:
            item = (sample.payload.to_bytes(), self._clock())
            with self._lock:
                self._arrivals[str(sample.key_expr)] = item

    def _drain(self) -> None:
        with self._lock:
            arrivals, self._arrivals = self._arrivals, {}
        for key, (data, received_s) in arrivals.items():
            try:
                agent = parse_key(key)[1]
            except ConfigError:
                continue  # the wildcard only matches valid keys, but a name may still be bad
            try:
                msg = decode(data)
                if not isinstance(msg, TelemetryMsg) or msg.agent != agent:
                    raise PayloadError("not this agent's telemetry")
            except PayloadError:
                self._malformed[agent] = self._malformed.get(agent, 0) + 1
                continue
            self._latest[agent] = (msg, received_s)

    def snapshot(self, now: float | None = None) -> dict[str, TelemetryEntry]:
        """Every agent's latest valid telemetry, however old.

        Parameters
        ----------
        now : float, optional
            Current time on the table's clock; the clock is read when omitted.

        Returns
        -------
        dict of str to TelemetryEntry
            Agents never heard from are absent.
        """
        now = self._clock() if now is None else now
        with self._read_lock:
            self._drain()
            return {
                agent: TelemetryEntry(msg, received_s, now - received_s)
                for agent, (msg, received_s) in self._latest.items()
            }

    def malformed(self) -> dict[str, int]:
        """Count of refused telemetry payloads per agent (a latest-value table may hide some)."""
        with self._read_lock:
            self._drain()
            return dict(self._malformed)

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._subscriber.undeclare()

    def __enter__(self) -> "TelemetryTable":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
