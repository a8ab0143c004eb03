"""The declared Zenoh publisher shared by the state and telemetry publishers."""

import zenoh

from gfmav.bus.payload import PayloadError, encode

__all__ = ["Publisher"]


class Publisher:
    """A declared Zenoh publisher for one agent's messages of one type."""

    _msg_type: type
    _priority: zenoh.Priority

    def __init__(self, session: zenoh.Session, key: str, agent: str) -> None:
        self.agent = agent
        self.key = key
        # DROP: a late sample is worth less than the next one, and a slow link must
        # never block the control loop.
        self._publisher = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=self._priority,
            express=True,
        )

    def publish(self, msg: object) -> bytes:
        """Encode `msg` and put it on this publisher's key; returns the payload.

        Raises
        ------
        PayloadError
            If `msg` is of the wrong type or names another agent.
        """
        if not isinstance(msg, self._msg_type):
            raise PayloadError(
                f"{type(self).__name__} publishes {self._msg_type.__name__}, "
                f"not {type(msg).__name__}"
            )
        if msg.agent != self.agent:
            raise PayloadError(f"message of {msg.agent!r} cannot go on the key of {self.agent!r}")
        payload = encode(msg)
        self._publisher.put(payload)
        return payload

    @property
    def matched(self) -> bool:
        """True when at least one subscriber matches the key (Zenoh's matching status)."""
        return self._publisher.matching_status.matching

    def close(self) -> None:
        """Undeclare the publisher; harmless if called twice or after the session closed."""
        self._publisher.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
