"""Neighbour state over Zenoh: the publisher of an agent's own state and the table of
its neighbours' latest state (SPEC §4).

The Zenoh callback of :class:`NeighbourTable` only appends ``(payload bytes, receive
time)`` to a bounded per-agent deque; decoding, checks and counting happen in
:meth:`NeighbourTable.snapshot` on the caller's thread. Every received payload is
decoded once, so each malformed one is counted, and the decoded latest state is kept
until a newer one arrives.

Ages are measured on the *receiver's* clock, from when the payload arrived: agents on
different machines need not share a clock for staleness to be judged. The message's
``stamp_s`` travels for the control law's use.
"""

import math
import random
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial

import zenoh

from gfmav.bus._publisher import Publisher
from gfmav.bus.keys import all_state_key, check_name, parse_key, state_key
from gfmav.bus.payload import PayloadError, StateMsg, decode
from gfmav.bus.plausibility import Plausibility
from gfmav.errors import ConfigError

__all__ = [
    "DEFAULT_MAX_AGE_S",
    "INBOX_LEN",
    "Neighbour",
    "NeighbourStats",
    "NeighbourTable",
    "StateFeed",
    "StatePublisher",
]

DEFAULT_MAX_AGE_S = 0.5
"""Age past which a neighbour's state is stale and left out of a snapshot, in s.

Ten steps of a 20 Hz loop, or 25 of a 50 Hz loop: long enough to ride out a few lost
messages, short enough that an agent does not steer on a neighbour's old position.
"""

INBOX_LEN = 64
"""Payloads held per agent between two snapshots; older ones are dropped (and show up
as lost sequence numbers)."""

_SEQ_MOD = 2**32


@dataclass(frozen=True)
class Neighbour:
    """A neighbour's latest valid state, as seen at a snapshot."""

    agent: str
    """The neighbour's id."""
    msg: StateMsg
    """Its latest valid state message."""
    received_s: float
    """When that message arrived, on the table's clock, in s."""
    age_s: float
    """Snapshot time minus `received_s`, in s."""

    @property
    def y(self) -> tuple[float, ...]:
        """The neighbour's measured output ``y_j``."""
        return self.msg.y

    @property
    def yhat(self) -> tuple[float, ...]:
        """The neighbour's ``ŷ_j`` (its ``y_j`` for a leader)."""
        return self.msg.yhat


@dataclass(frozen=True)
class NeighbourStats:
    """What a :class:`NeighbourTable` has counted for one neighbour since it was opened."""

    received: int
    """Payloads decoded so far, valid or not."""
    malformed: int
    """Payloads refused: undecodable, another kind, another agent's name, wrong dimension."""
    lost: int
    """Sequence numbers skipped between consecutive valid messages."""
    duplicates: int
    """Valid messages repeating the previous sequence number (ignored)."""
    restarts: int
    """Times the sequence number went back, read as the publisher restarting."""
    last_seq: int | None
    """Sequence number of the latest valid message, None before the first."""
    last_error: str | None
    """Reason the latest malformed payload was refused, None if none was."""
    refused: int = 0
    """Well-formed states refused as physically impossible (:mod:`gfmav.bus.plausibility`)."""
    last_refusal: str | None = None
    """Why the latest of those was refused."""
    dropped: int = 0
    """Arrivals dropped on purpose by the table's fault injection (``loss``)."""


def _stamp_of(payload: bytes) -> float:
    """A state payload's ``stamp_s`` (:class:`~gfmav.bus.payload.StateMsg`'s layout), or
    -inf when it is too short to hold one."""
    try:
        return struct.unpack_from("<d", payload, 8)[0]
    except struct.error:
        return -math.inf


class _Track:
    """Mutable per-agent bookkeeping, guarded by the table's lock."""

    __slots__ = (
        "latest",
        "received_s",
        "previous",
        "previous_received_s",
        "received",
        "malformed",
        "lost",
        "duplicates",
        "restarts",
        "last_error",
        "refused",
        "last_refusal",
        "reference",
        "dropped",
        "dropped_stamp_s",
    )

    def __init__(self) -> None:
        self.latest: StateMsg | None = None
        self.received_s = 0.0
        self.previous: StateMsg | None = None
        self.previous_received_s = 0.0
        self.received = 0
        self.malformed = 0
        self.lost = 0
        self.duplicates = 0
        self.restarts = 0
        self.last_error: str | None = None
        self.dropped_stamp_s = -math.inf
        self.refused = 0
        self.last_refusal: str | None = None
        self.reference: StateMsg | None = None
        self.dropped = 0


class NeighbourTable:
    """Latest state of a set of neighbours, subscribed on their state keys.

    Parameters
    ----------
    session : zenoh.Session
        An open session (see :func:`~gfmav.bus.session.open_session`).
    mission : str
        Mission name, the second key chunk.
    agents : iterable of str
        Ids of the neighbours to follow; each one's ``state`` key is subscribed.
    max_age_s : float
        Age past which a state is stale, in s (default :data:`DEFAULT_MAX_AGE_S`).
    clock : callable, optional
        Returns the current time in s; ``time.monotonic`` by default. It is called on
        Zenoh's thread to stamp each arrival, and by :meth:`snapshot` when no time is given.
    dim : int, optional
        Expected output dimension ``p``; states of another dimension count as malformed.
    plausibility : mapping of str to Plausibility, optional
        Per neighbour, what its states may be; an impossible one is refused and counted
        (see :mod:`gfmav.bus.plausibility`).
    loss : float, optional
        Fault injection: each arrival is dropped with this probability (seeded by
        ``loss_seed``), as a lossy network would, and counted as ``dropped``.
    feed : StateFeed, optional
        The states of a process hosting many agents: the table follows its neighbours
        through it instead of subscribing on ``session`` itself.

    Raises
    ------
    ConfigError
        If a name cannot be a key chunk.
    ValueError
        If `max_age_s` is not positive.

    Notes
    -----
    Use as a context manager, or call :meth:`close`, to undeclare the subscribers.
    """

    def __init__(
        self,
        session: zenoh.Session,
        mission: str,
        agents: Iterable[str],
        max_age_s: float = DEFAULT_MAX_AGE_S,
        clock: Callable[[], float] = time.monotonic,
        dim: int | None = None,
        plausibility: dict[str, Plausibility] | None = None,
        loss: float = 0.0,
        loss_seed: int | str = 0,
        feed: "StateFeed | None" = None,
    ) -> None:
        agents = tuple(dict.fromkeys(check_name(a) for a in agents))
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be positive, got {max_age_s}")
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {loss}")
        self.loss = float(loss)
        self._loss_rng = random.Random(str(loss_seed))  # used on Zenoh's thread only
        self.mission = check_name(mission, "mission")
        self.agents = agents
        self.max_age_s = float(max_age_s)
        self.dim = dim
        self.plausibility = dict(plausibility or {})
        self._mission_ref: tuple[float, float] | None = None
        """(table clock, mission time) at the latest snapshot that gave one: the mission time
        at each arrival follows from it (a drain by stats() or ages() is not a snapshot)."""
        self._clock = clock
        self._lock = threading.Lock()
        self._inbox = {a: deque(maxlen=INBOX_LEN) for a in agents}
        self._tracks = {a: _Track() for a in agents}
        if feed is not None:
            self._subscribers = [feed.subscribe(a, partial(self._arrive, a)) for a in agents]
        else:
            self._subscribers = [
                session.declare_subscriber(state_key(mission, a), partial(self._hand_over, a))
                for a in agents
            ]

    def _hand_over(self, agent: str, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._arrive(agent, sample.payload.to_bytes())

    def _arrive(self, agent: str, payload: bytes, msg: StateMsg | None = None) -> None:
        # Runs on Zenoh's thread (or a feed's publisher): store and return. deque.append is
        # thread-safe; the loss generator and `dropped` have one writer per table. `msg`:
        # the payload already decoded (a feed's own agent's message, which decodes to it)
        if self.loss and self._loss_rng.random() < self.loss:
            track = self._tracks[agent]
            track.dropped += 1
            # what the injected loss took (no state of that time is on its way): the stamp
            # only, read without decoding the rest
            stamp = msg.stamp_s if msg is not None else _stamp_of(payload)
            if stamp > track.dropped_stamp_s:
                track.dropped_stamp_s = stamp
            return
        self._inbox[agent].append((payload, self._clock(), msg))

    def _drain(self) -> None:
        for agent, inbox in self._inbox.items():
            # one reader (under the lock), writers that only append: a deque that is not
            # empty stays so until it is read
            if not inbox:
                continue
            track = self._tracks[agent]
            while inbox:
                data, received_s, msg = inbox.popleft()
                track.received += 1
                try:
                    msg = self._check(agent, decode(data) if msg is None else msg)
                except PayloadError as exc:
                    track.malformed += 1
                    track.last_error = str(exc)
                    continue
                bounds = self.plausibility.get(agent)
                if bounds is not None:
                    ref = self._mission_ref
                    # the latest mission time the arrival can have had: a state that waited
                    # in the inbox arrived at the latest snapshot's mission time or before
                    # (a lockstep clock may have stood still meanwhile), a later one at most
                    # as much later as the real time since (mission time never runs faster)
                    now = None if ref is None else ref[1] + max(0.0, received_s - ref[0])
                    # a degraded sender's position is its last measurement: no reference for
                    # how far it may move next
                    why = bounds.refusal(msg, track.reference, now)
                    if why is not None:
                        track.refused += 1
                        track.last_refusal = why
                        continue
                    if not msg.degraded:
                        track.reference = msg
                self._accept(track, msg, received_s)

    def _check(self, agent: str, msg: object) -> StateMsg:
        if not isinstance(msg, StateMsg):
            raise PayloadError(f"a {type(msg).__name__} arrived on the state key of {agent}")
        if msg.agent != agent:
            raise PayloadError(f"state of {msg.agent!r} arrived on the key of {agent!r}")
        if self.dim is not None and len(msg.y) != self.dim:
            raise PayloadError(f"state of dimension {len(msg.y)}, expected {self.dim}")
        return msg

    @staticmethod
    def _accept(track: _Track, msg: StateMsg, received_s: float) -> None:
        if track.latest is not None:
            step = (msg.seq - track.latest.seq) % _SEQ_MOD
            if step == 0:
                track.duplicates += 1
                return
            if step < _SEQ_MOD // 2:
                track.lost += step - 1
            else:
                track.restarts += 1
        track.previous, track.previous_received_s = track.latest, track.received_s
        track.latest = msg
        track.received_s = received_s

    def snapshot(self, now: float | None = None, before_stamp_s: float | None = None,
                 mission_now_s: float | None = None,
                 fresh_by_stamp: bool = False) -> dict[str, Neighbour]:
        """The neighbours whose latest valid state is fresh.

        Parameters
        ----------
        now : float, optional
            Current time on the table's clock, in s; the clock is read when omitted.
        before_stamp_s : float, optional
            Take, per neighbour, the latest state stamped before this mission time when it
            is the latest or the one before it (else the latest), so that every tick of a
            lockstep run sees its neighbours' previous tick whichever of them ticked first.
        mission_now_s : float, optional
            The receiver's mission time: states stamped ahead of it are refused.
        fresh_by_stamp : bool, optional
            On a lockstep clock (with ``mission_now_s``): a state is also fresh while its
            stamp is within ``max_age_s`` of ``mission_now_s``. That clock waits for the
            slowest tick, so real time between two ticks says nothing about a neighbour
            (a host of 100 agents on a slow machine took 0.77 s from its first tick to its
            second, and every follower left its leader's state out as stale); a neighbour
            that fell silent still goes stale once the mission's time moves on.

        Returns
        -------
        dict of str to Neighbour
            One entry per neighbour whose latest valid state has ``age_s <= max_age_s``
            (or, ``fresh_by_stamp``, a stamp that recent); stale and never-heard neighbours
            are absent.
        """
        by_stamp = fresh_by_stamp and mission_now_s is not None
        now = self._clock() if now is None else now
        with self._lock:
            if mission_now_s is not None:
                self._mission_ref = (now, mission_now_s)
            self._drain()
            out = {}
            for agent, track in self._tracks.items():
                msg, received_s = track.latest, track.received_s
                if msg is None:
                    continue
                prev = track.previous
                if before_stamp_s is not None and msg.stamp_s >= before_stamp_s \
                        and prev is not None and prev.stamp_s < before_stamp_s:
                    msg, received_s = prev, track.previous_received_s
                age_s = now - received_s
                if age_s <= self.max_age_s or (
                        by_stamp and mission_now_s - msg.stamp_s <= self.max_age_s):
                    out[agent] = Neighbour(agent, msg, received_s, age_s)
            return out

    def ticking_before(self, since_s: float, due_s: float) -> dict[str, float]:
        """The neighbours whose latest valid state, not degraded, is stamped in
        ``[since_s, due_s)``, with that stamp: those still ticking whose state for ``due_s``
        has not come (and was not taken by the table's own loss injection)."""
        out = {}
        with self._lock:
            self._drain()
            for agent, t in self._tracks.items():
                m = t.latest
                if m is not None and not m.degraded and since_s <= m.stamp_s < due_s \
                        and t.dropped_stamp_s < due_s:
                    out[agent] = m.stamp_s
        return out

    def latest_stamp(self) -> float | None:
        """The latest mission time any neighbour's valid state carries, fresh or not (None:
        none heard): how far the mission has got, as far as this agent can tell."""
        with self._lock:
            self._drain()
            stamps = [t.latest.stamp_s for t in self._tracks.values() if t.latest is not None]
        return max(stamps, default=None)

    def ages(self, now: float | None = None) -> dict[str, float]:
        """Age of every neighbour's latest valid state, stale or not, in s.

        Parameters
        ----------
        now : float, optional
            Current time on the table's clock; the clock is read when omitted.

        Returns
        -------
        dict of str to float
            Neighbours never heard from are absent (telemetry carries this dict).
        """
        now = self._clock() if now is None else now
        with self._lock:
            self._drain()
            return {
                agent: now - track.received_s
                for agent, track in self._tracks.items()
                if track.latest is not None
            }

    def stats(self) -> dict[str, NeighbourStats]:
        """Counters per neighbour (every followed agent has an entry)."""
        with self._lock:
            self._drain()
            return {
                agent: NeighbourStats(
                    received=t.received,
                    malformed=t.malformed,
                    lost=t.lost,
                    duplicates=t.duplicates,
                    restarts=t.restarts,
                    last_seq=None if t.latest is None else t.latest.seq,
                    last_error=t.last_error,
                    refused=t.refused,
                    last_refusal=t.last_refusal,
                    dropped=t.dropped,
                )
                for agent, t in self._tracks.items()
            }

    def close(self) -> None:
        """Undeclare the subscribers; harmless if called twice or after the session closed."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []

    def __enter__(self) -> "NeighbourTable":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class StatePublisher(Publisher):
    """Publishes one agent's :class:`~gfmav.bus.payload.StateMsg` on its state key.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    mission, agent : str
        Mission and agent names (key chunks).

    Notes
    -----
    Congestion control DROP, express (no batching), priority DATA_HIGH. Use as a context
    manager or call :meth:`close`.
    """

    _msg_type = StateMsg
    _priority = zenoh.Priority.DATA_HIGH

    def __init__(self, session: zenoh.Session, mission: str, agent: str,
                 feed: "StateFeed | None" = None) -> None:
        super().__init__(session, state_key(mission, agent), agent)
        self._feed = feed
        if feed is not None:
            feed.host(agent)

    def publish(self, msg: StateMsg) -> None:
        """Encode `msg` and put it on the state key (raises PayloadError on a wrong agent);
        with a feed, also hand it to the tables of the process that follow this agent."""
        payload = super().publish(msg)
        if self._feed is not None:
            self._feed.deliver(self.agent, payload, msg)


class StateFeed:
    """The neighbour states of a process that hosts many agents, through one session.

    Separate processes would each subscribe to every neighbour's key: one Zenoh callback,
    on one of Zenoh's threads, per state and per subscriber. Here the process's own
    agents hand their states to the tables that follow them directly, on the publishing
    thread, as Zenoh itself delivers a session's puts to its own subscribers without the
    network; the states of agents hosted elsewhere come through one subscriber on every
    agent's state key that takes remote puts only (``allowed_origin=REMOTE``). Every state
    is still put on Zenoh (the monitor, the recorder and other hosts see each agent on its
    own key), and a table's fault injection and checks apply to both paths alike.

    Parameters
    ----------
    session : zenoh.Session
        The process's open session.
    mission : str
        Mission name (a key chunk).
    """

    def __init__(self, session: zenoh.Session, mission: str) -> None:
        self.mission = check_name(mission, "mission")
        self._hosted: set[str] = set()
        self._callbacks: dict[str, list[Callable[..., None]]] = {}
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(
            all_state_key(self.mission), self._remote, allowed_origin=zenoh.Locality.REMOTE)

    def host(self, agent: str) -> None:
        """``agent`` publishes in this process: its states are delivered here directly."""
        self._hosted.add(check_name(agent))

    def hosts(self, agents) -> bool:
        """Whether every one of ``agents`` publishes in this process: a state of theirs is in
        the tables that follow them as soon as its ``publish`` returns."""
        return all(a in self._hosted for a in agents)

    def subscribe(self, agent: str, callback: Callable[..., None]) -> "_FeedSubscription":
        """Call ``callback(payload, msg)`` for each state of ``agent`` (``msg``: the payload
        decoded, or None); ``undeclare()`` the result to stop."""
        with self._lock:
            self._callbacks[agent] = [*self._callbacks.get(agent, ()), callback]
        return _FeedSubscription(self, agent, callback)

    def _remove(self, agent: str, callback: Callable[..., None]) -> None:
        with self._lock:
            self._callbacks[agent] = [c for c in self._callbacks.get(agent, ()) if c is not callback]

    def deliver(self, agent: str, payload: bytes, msg: StateMsg | None = None) -> None:
        """A hosted agent's state, to the tables that follow it (``msg``: the payload
        decoded, shared by them instead of decoded by each)."""
        for callback in self._callbacks.get(agent, ()):
            callback(payload, msg)

    def _remote(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            agent = parse_key(str(sample.key_expr))[1]
        except ConfigError:
            return  # not a gfmav key: nobody follows it
        if agent in self._hosted:
            return  # a twin of this process's own agent, elsewhere: left to the tables' checks
        callbacks = self._callbacks.get(agent)
        if callbacks:
            payload = sample.payload.to_bytes()
            for callback in callbacks:
                callback(payload)

    def close(self) -> None:
        """Undeclare the subscriber; harmless if called twice or after the session closed."""
        self._subscriber.undeclare()


class _FeedSubscription:
    def __init__(self, feed: StateFeed, agent: str, callback) -> None:
        self._feed, self._agent, self._callback = feed, agent, callback

    def undeclare(self) -> None:
        self._feed._remove(self._agent, self._callback)
