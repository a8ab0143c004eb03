"""Many agents in one process (``gfmav run --in-process``): one start barrier for all of them
(:class:`HostedStart`) and their followers' core steps batched into one array step per tick
(:class:`TickBatcher`)."""

from __future__ import annotations

import asyncio

from gfmav.bus.barrier import BarrierError, StartBarrier
from gfmav.core.sampled import TickInput, tick_many


class HostedStart:
    """The start barrier of the agents one process hosts: one participant for all of them
    (:class:`gfmav.bus.barrier.StartBarrier` with ``hosted``).

    Each agent of its own proposes its clock plus the lead when it is ready. Here the
    process proposes once its last agent is ready, from that agent's clock: the same epoch
    the agents would have agreed on, without every agent's ready messages going to every
    other (agents × agents messages a round: with 112 agents the barrier alone took 9 s
    and held the process's event loop up long enough to miss the start).
    """

    def __init__(self, session, mission: str, hosted: list[str], expected: list[str],
                 lead_s: float) -> None:
        self.session, self.mission = session, mission
        self.hosted, self.expected, self.lead_s = list(hosted), list(expected), lead_s
        self._ready: set[str] = set()
        self._barrier: StartBarrier | None = None
        self._created = asyncio.Event()
        self._closing = None

    async def wait(self, agent: str, clock, timeout_s: float) -> float:
        """``agent`` is ready: the agreed start, once every hosted agent is and the other
        processes agree (BarrierError after ``timeout_s``, naming who is missing)."""
        self._ready.add(agent)
        if not self._created.is_set() and self._ready >= set(self.hosted):
            self._barrier = StartBarrier(self.session, self.mission, self.hosted[0],
                                         self.expected, clock=clock, lead_s=self.lead_s,
                                         hosted=self.hosted[1:])
            self._created.set()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            await asyncio.wait_for(self._created.wait(), timeout_s)
        except TimeoutError:
            missing = sorted(set(self.hosted) - self._ready)
            raise BarrierError(f"start barrier of mission {self.mission} timed out after "
                               f"{timeout_s:g} s; agents of this process not ready: "
                               f"{', '.join(missing)}") from None
        b = self._barrier
        while (epoch := b.poll()) is None:
            if loop.time() > deadline:
                raise BarrierError(b.describe_wait(timeout_s))
            await asyncio.sleep(0.02)
        if self._closing is None:
            # keep answering until the other processes have agreed too
            self._closing = loop.call_later(5.0, self.close)
        return epoch

    @property
    def conflict(self) -> str | None:
        """:attr:`gfmav.bus.barrier.StartBarrier.conflict` of the process's barrier."""
        return self._barrier.conflict if self._barrier is not None else None

    @property
    def refused(self) -> int:
        return self._barrier.refused if self._barrier is not None else 0

    @property
    def last_refusal(self) -> str | None:
        return self._barrier.last_refusal if self._barrier is not None else None

    def close(self) -> None:
        if self._barrier is not None:
            self._barrier.close()
            self._barrier = None



class TickBatcher:
    """The core steps of the followers one process hosts, computed together.

    An agent whose tick is due hands its inputs over and waits. The steps handed over are
    computed by one :func:`gfmav.core.sampled.tick_many` once every hosted follower has
    handed its step over, or ``window_s`` after the first one (a follower whose vehicle is
    lost ticks no step): on the vehicles' clock the followers tick at the same time, their
    samples arriving within a fraction of a millisecond. With ``window_s`` 0 the batch is
    what was handed over within one turn of the event loop. Each result is exactly the
    agent's own ``tick``: batching changes the cost, not the law.
    """

    def __init__(self, followers: int = 0, window_s: float = 0.0) -> None:
        self.followers = int(followers)
        self.window_s = float(window_s)
        self._pending: list[tuple[object, TickInput, asyncio.Future]] = []
        self._timer: asyncio.Handle | None = None
        self.batches = 0
        self.steps = 0

    def step(self, controller, x: TickInput) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._pending.append((controller, x, fut))
        if self.followers and len(self._pending) >= self.followers:
            if self._timer is not None:
                self._timer.cancel()
            self._flush()
        elif self._timer is None:
            self._timer = (loop.call_later(self.window_s, self._flush) if self.window_s > 0
                           else loop.call_soon(self._flush))
        return fut

    def _flush(self) -> None:
        self._timer = None
        pending, self._pending = self._pending, []
        live = [(c, x, f) for c, x, f in pending if not f.done()]
        if not live:
            return
        try:
            results = tick_many([(c, x) for c, x, _ in live])
        except Exception:
            # one agent's inputs broke the step: each one alone, so that only its tick fails
            for c, x, f in live:
                try:
                    f.set_result(tick_many([(c, x)])[0])
                except Exception as e:
                    f.set_exception(e)
            return
        self.batches += 1
        self.steps += len(live)
        for (_, _, f), r in zip(live, results, strict=True):
            f.set_result(r)
