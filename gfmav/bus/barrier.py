"""A start barrier over Zenoh: the agents of a mission agree on one start epoch.

Each agent proposes ``clock() + lead_s`` once, when its barrier is created, and from
then on publishes a :class:`~gfmav.bus.payload.ReadyMsg` on
``gfmav/<mission>/<agent>/ready`` carrying its own proposal and the *largest* own proposal
it has heard, its own included: every ``period_s``, and at once when that largest value changes or a new
peer is heard. An agent is done when every expected agent's latest message carries the
same value as its own.

Why the value is the same everywhere: an agent is done only once it has heard every
expected agent's own proposal and every one of them publishes the same ``P``, its own
largest; so ``P`` is the maximum of all own proposals, which is what every other agent
arrives at too. Once done, an agent freezes ``P`` and keeps
publishing it until closed, so that slower agents finish too: keep the barrier open
until the start epoch. An agent that joins after the others are done, with a later
proposal, never sees agreement and times out, rather than starting at another time.

What a forger on the bus can and cannot do (every put on an agent's ``ready`` key is
refused on a TLS bus but this agent's own, :func:`gfmav.bus.security.access_control`; on a plain
bus anybody can put there):

- a proposal more than ``max_ahead_s`` beyond this agent's clock plus the lead is refused
  and counted (:attr:`StartBarrier.refused`): a genuine agent proposes its clock plus the
  lead when it arrives, never later, so only a forgery or an unsynchronised clock is that far
  ahead. A forged far-future epoch cannot hold the start;
- every message also carries its agent's own first proposal, and agreement needs every
  expected agent's own (the epoch is the largest of them). An agent whose messages carry
  two different own proposals — a forgery beside the genuine agent, messages forged on this
  agent's own key, or an agent restarted without withdrawing — is a conflict: before the
  agreement the wait fails naming it, after it :attr:`StartBarrier.conflict` says so, and the
  agent does not start (it holds its vehicle and says why). A forger that mirrors the largest
  proposal for agents that have not arrived yet is seen as soon as one of them arrives; one
  that arrives only after the start finds the others gone and times out, as before. So a
  forgery can stop a start on a plain bus, never split it unseen while the barrier listens.
"""

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

import zenoh

from gfmav.bus.keys import all_ready_key, check_name, parse_key, ready_key
from gfmav.bus.payload import PayloadError, ReadyMsg, decode, encode
from gfmav.errors import ConfigError, GfmavError

__all__ = ["DEFAULT_LEAD_S", "DEFAULT_MAX_AHEAD_S", "DEFAULT_PERIOD_S", "BarrierError",
           "StartBarrier"]

DEFAULT_LEAD_S = 2.0
"""Time from an agent's arrival at the barrier to the start it proposes, in s."""

DEFAULT_PERIOD_S = 0.1
"""Interval between two ready messages of one agent, in s."""

DEFAULT_MAX_AHEAD_S = 10.0
"""How far beyond this agent's clock plus the lead a proposal may be, in s: the agents'
clock offsets (NTP on separate machines; a lockstep clock read late by a busy agent)."""


class BarrierError(GfmavError, TimeoutError):
    """The agents did not agree on a start epoch in time (names the missing agents)."""


class StartBarrier:
    """One agent's side of the start barrier.

    A background thread publishes and listens from construction until :meth:`close`.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    mission, agent : str
        Mission and this agent's names (key chunks).
    expected_agents : iterable of str
        Every agent that must be ready; this agent is added if missing.
    clock : callable, optional
        Returns wall-clock (unix) time in s, ``time.time`` by default; read for this agent's
        proposal, and on the barrier's thread for the window of ``max_ahead_s``. Agents on
        different machines need synchronised clocks (NTP, PTP) for the agreed epoch to mean
        the same instant.
    lead_s : float
        This agent proposes ``clock() + lead_s``.
    period_s : float
        Interval between ready messages, in s.
    max_ahead_s : float
        A proposal beyond ``clock() + lead_s + max_ahead_s`` is refused and counted.
    hosted : iterable of str, optional
        Further agents this barrier stands for (a process hosting many agents): it
        publishes the same ready message on each one's key, and listens to the other
        processes only (one participant instead of one per agent: the agents of one
        process would otherwise exchange every message with each other).

    Raises
    ------
    ConfigError
        If a name cannot be a key chunk.
    ValueError
        If `lead_s` is negative or `period_s` not positive.

    Notes
    -----
    Use as a context manager, or call :meth:`close`. The Zenoh callback only queues
    the payload; decoding and the agreement logic run on the barrier's thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        mission: str,
        agent: str,
        expected_agents: Iterable[str],
        clock: Callable[[], float] = time.time,
        lead_s: float = DEFAULT_LEAD_S,
        period_s: float = DEFAULT_PERIOD_S,
        hosted: Iterable[str] = (),
        max_ahead_s: float = DEFAULT_MAX_AHEAD_S,
    ) -> None:
        if not (math.isfinite(lead_s) and lead_s >= 0):
            raise ValueError(f"lead_s must be finite and non-negative, got {lead_s}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.mission = check_name(mission, "mission")
        self.agent = check_name(agent)
        self.mine = frozenset([agent, *(check_name(a) for a in hosted)])
        """The agents this barrier stands for."""
        self.expected = frozenset(check_name(a) for a in expected_agents) | self.mine
        if not (math.isfinite(max_ahead_s) and max_ahead_s >= 0):
            raise ValueError(f"max_ahead_s must be finite and non-negative, got {max_ahead_s}")
        # This agent's initial proposal (unix time, s), fixed for the barrier's life.
        self.own_proposal_s = float(clock()) + lead_s
        # Ready payloads that could not be decoded or named the wrong agent.
        self.malformed = 0
        self.refused = 0
        """Ready messages refused for a proposal beyond the window (``max_ahead_s``)."""
        self.last_refusal: str | None = None
        self.conflict: str | None = None
        """Why the start cannot be trusted (two own proposals of one agent), None if none."""
        self._clock, self._lead_s, self._max_ahead_s = clock, lead_s, max_ahead_s
        self._period_s = period_s
        self._proposal_s = self.own_proposal_s
        self._votes: dict[str, float] = {}
        self._own: dict[str, float] = {}
        self._unexpected: set[str] = set()
        self._epoch_s: float | None = None
        self._failure: BaseException | None = None
        self._inbox: deque[tuple[str, bytes]] = deque()
        self._wake = threading.Condition()
        self._stopping = False
        self._done = threading.Event()
        self._state_lock = threading.Lock()
        self._publishers = {
            name: session.declare_publisher(
                ready_key(mission, name),
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            for name in sorted(self.mine)
        }
        self._subscriber = session.declare_subscriber(
            all_ready_key(mission), self._hand_over,
            **({"allowed_origin": zenoh.Locality.REMOTE} if len(self.mine) > 1 else {}))
        self._thread = threading.Thread(
            target=self._run, name=f"gfmav-barrier-{agent}", daemon=True
        )
        self._thread.start()

    def _hand_over(self, sample: zenoh.Sample) -> None:
        # Runs on Zenoh's thread: queue the payload and wake the barrier's thread.
        if sample.kind == zenoh.SampleKind.PUT:
            with self._wake:
                self._inbox.append((str(sample.key_expr), sample.payload.to_bytes()))
                self._wake.notify()

    def _run(self) -> None:
        next_publish = time.monotonic()
        try:
            while True:
                with self._wake:
                    while not (self._stopping or self._inbox):
                        remaining = next_publish - time.monotonic()
                        if remaining <= 0:
                            break
                        self._wake.wait(remaining)
                    if self._stopping:
                        return
                    items = list(self._inbox)
                    self._inbox.clear()
                if self._absorb(items) or time.monotonic() >= next_publish:
                    self._publish(ready=True)
                    next_publish = time.monotonic() + self._period_s
                self._check_agreement()
        except Exception as exc:  # reported by wait() rather than lost with the thread
            self._failure = exc
            self._done.set()

    def _absorb(self, items: list[tuple[str, bytes]]) -> bool:
        """Take in received payloads; True when this agent should publish at once."""
        urgent = False
        with self._state_lock:
            for key, data in items:
                try:
                    sender = parse_key(key)[1]
                    msg = decode(data)
                    if not isinstance(msg, ReadyMsg) or msg.agent != sender:
                        raise PayloadError("not this agent's ready message")
                except (ConfigError, PayloadError):
                    self.malformed += 1
                    continue
                if sender not in self.expected:
                    self._unexpected.add(sender)
                    continue
                if msg.ready and self._beyond_window(sender, msg):
                    continue
                if sender in self.mine:
                    if msg.own_s != self.own_proposal_s:
                        self._conflict(f"ready messages on {sender}'s own key that it did not "
                                       f"send (own proposal {msg.own_s:.3f}, its own "
                                       f"{self.own_proposal_s:.3f}): a forged ready")
                    continue
                if not msg.ready:
                    self._votes.pop(sender, None)
                    self._own.pop(sender, None)
                else:
                    own = self._own.setdefault(sender, msg.own_s)
                    if own != msg.own_s:
                        self._conflict(f"{sender}'s ready messages carry two own proposals "
                                       f"({own:.3f} and {msg.own_s:.3f}): a forged ready, or "
                                       f"{sender} restarted without withdrawing")
                        continue
                    urgent |= sender not in self._votes
                    self._votes[sender] = msg.start_epoch_s
                if self._epoch_s is None:
                    # the largest own proposal heard, each as its agent sends it: a vote
                    # (which a forger may set) never raises it
                    largest = max([self.own_proposal_s, *self._own.values()])
                    if largest != self._proposal_s:
                        self._proposal_s = largest
                        urgent = True
        return urgent

    def _beyond_window(self, sender: str, msg: ReadyMsg) -> bool:
        """Count and remember a proposal beyond this agent's clock plus the lead plus
        ``max_ahead_s`` (with the state lock held)."""
        proposed = max(msg.start_epoch_s, msg.own_s)
        ahead = proposed - (float(self._clock()) + self._lead_s)
        if ahead <= self._max_ahead_s:
            return False
        self.refused += 1
        self.last_refusal = (f"{sender}'s ready proposes {proposed:.3f}, {ahead:.1f} s beyond "
                             f"this agent's clock plus the lead (more than {self._max_ahead_s:g} "
                             f"s: a forgery or an unsynchronised clock)")
        return True

    def _conflict(self, why: str) -> None:
        """Called with the state lock held: the first conflict stands, and ends a wait."""
        if self.conflict is None:
            self.conflict = f"start barrier of mission {self.mission}: {why}"
            self._done.set()

    def _check_agreement(self) -> None:
        with self._state_lock:
            if self._epoch_s is not None or self.conflict is not None:
                return
            others = self.expected - self.mine
            if not all(a in self._own for a in others):
                return
            # the epoch is the largest own proposal (_absorb keeps it), agreed by everybody
            if all(self._votes.get(a) == self._proposal_s for a in others):
                self._epoch_s = self._proposal_s
                self._done.set()

    def _publish(self, ready: bool) -> None:
        with self._state_lock:
            value = self._proposal_s
        for name, publisher in self._publishers.items():
            publisher.put(encode(ReadyMsg(name, ready, value, own_s=self.own_proposal_s)))

    @property
    def epoch_s(self) -> float | None:
        """The agreed start epoch (unix time, s), None until agreed."""
        return self._epoch_s

    def wait(self, timeout_s: float) -> float:
        """Block until the agents agree, and return the start epoch.

        Parameters
        ----------
        timeout_s : float
            Longest wait, in s of real time.

        Returns
        -------
        float
            The agreed start epoch, unix time in s; identical on every agent. It may
            already be past if the agents took longer than `lead_s` to gather.

        Raises
        ------
        BarrierError
            On timeout, naming the agents not heard from and those not yet agreeing.
        GfmavError
            If the barrier's thread failed (for instance, its session was closed).
        """
        if not self._done.wait(timeout_s):
            raise BarrierError(self.describe_wait(timeout_s))
        if self._failure is not None:
            raise GfmavError(f"start barrier of {self.agent} failed: {self._failure}")
        if self._epoch_s is None and self.conflict is not None:
            raise BarrierError(self.conflict)
        return self._epoch_s

    def poll(self) -> float | None:
        """The agreed start epoch, or None while the agents have not agreed (for a caller
        that waits without blocking a thread); GfmavError if the barrier's thread failed."""
        if self._failure is not None:
            raise GfmavError(f"start barrier of {self.agent} failed: {self._failure}")
        if self._epoch_s is None and self.conflict is not None:
            raise BarrierError(self.conflict)
        return self._epoch_s if self._done.is_set() else None

    def describe_wait(self, timeout_s: float) -> str:
        """What a timed-out wait reports: the agents not heard from, those not agreeing."""
        with self._state_lock:
            others = sorted(self.expected - self.mine)
            missing = [a for a in others if a not in self._votes]
            differing = [
                f"{a} ({self._votes[a]:.3f})"
                for a in others
                if a in self._votes and self._votes[a] != self._proposal_s
            ]
            parts = [f"start barrier of mission {self.mission} timed out after {timeout_s:g} s"]
            if missing:
                parts.append(f"no ready message from {', '.join(missing)}")
            if differing:
                parts.append(f"not agreeing with {self._proposal_s:.3f}: {', '.join(differing)}")
            if self._unexpected:
                parts.append(f"ignored unexpected {', '.join(sorted(self._unexpected))}")
            if self.refused:
                parts.append(f"refused {self.refused} ready message(s), the latest: "
                             f"{self.last_refusal}")
        return "; ".join(parts)

    def close(self) -> None:
        """Stop the thread; withdraw this agent if it had not agreed yet."""
        with self._wake:
            if self._stopping:
                return
            self._stopping = True
            self._wake.notify()
        self._thread.join()
        if self._epoch_s is None and self._failure is None:
            try:
                self._publish(ready=False)
            except zenoh.ZError:
                pass  # the session is already closed: nobody to tell
        self._subscriber.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()

    def __enter__(self) -> "StartBarrier":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
