"""A :class:`sim_stub.server.StubServer` on its own event loop in a daemon thread, for
synchronous callers (:class:`StubThread`; imported from :mod:`sim_stub.server` too).

May import :mod:`sim_stub.clock`; :mod:`sim_stub.server` and :mod:`sim_stub.endpoints` only
under ``TYPE_CHECKING`` (the server module imports this one).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from sim_stub.clock import ManualClock

if TYPE_CHECKING:
    from sim_stub.endpoints import EndpointInfo
    from sim_stub.server import StubServer

__all__ = ["StubThread"]


class StubThread:
    """A :class:`StubServer` on its own event loop in a daemon thread.

    For synchronous callers (tests, benchmarks, notebooks)::

        server = StubServer(clock=ManualClock())
        server.add(vehicle, remote=("127.0.0.1", port))
        with StubThread(server) as stub:   # binds; runs the clock unless it is manual
            stub.step(100)                 # one simulated second at 100 Hz
            stub.call(lambda: server.vehicles[0].mode)
    """

    def __init__(self, server: StubServer, run: bool | None = None):
        self.server = server
        if run is None:
            # A ManualClock without lockstep is stepped by the caller only.
            run = server.lockstep or not isinstance(server.clock, ManualClock)
        self._run = run
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True,
                                        name="sim_stub")
        self._task = None
        self.infos: list[EndpointInfo] = []

    def __enter__(self) -> StubThread:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> list[EndpointInfo]:
        self._thread.start()
        try:
            self.infos = self.submit(self.server.start()).result(timeout=10)
        except BaseException:
            self._stop_loop()
            raise
        if self._run:
            self._task = asyncio.run_coroutine_threadsafe(self.server.run(), self.loop)
        return self.infos

    def submit(self, coro) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def call(self, fn: Callable, *args, timeout: float = 10.0):
        """Run ``fn(*args)`` on the server's loop and return its result."""
        async def _call():
            return fn(*args)
        return self.submit(_call()).result(timeout=timeout)

    def step(self, n: int = 1) -> float:
        return self.call(self.server.step, n)

    def close(self) -> None:
        if not self._thread.is_alive():
            return
        self.loop.call_soon_threadsafe(self.server.stop)
        if self._task is not None:
            try:
                self._task.result(timeout=5)
            except Exception:
                pass
        try:
            self.submit(self.server.close()).result(timeout=5)
        finally:
            self._stop_loop()

    def _stop_loop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5)
        if not self.loop.is_running():
            self.loop.close()
