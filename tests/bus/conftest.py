"""Real Zenoh sessions on loopback, explicit endpoints, multicast scouting off."""

import time

import pytest

from gfmav.bus.session import open_session
from gfmav.runtime.supervisor import free_port  # one choice of port for every test


def loopback() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(predicate, timeout_s: float = 5.0, what="condition") -> None:
    """Poll `predicate` until it holds; fail the test at the deadline (`what` may be a
    function: what it says then)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            said = what() if callable(what) else what
            pytest.fail(f"{said} did not hold within {timeout_s} s")
        time.sleep(0.002)


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def mesh():
    """Open `n` peer sessions: each listens on its own port, all connect to the first.

    Zenoh's gossip turns the star into a full mesh, which the tests rely on.
    """
    opened = []

    def open_mesh(n: int):
        first = loopback()
        sessions = [open_session(listen=[first])]
        sessions += [open_session(listen=[loopback()], connect=[first]) for _ in range(n - 1)]
        opened.extend(sessions)
        for session in sessions:
            wait_until(
                lambda s=session: len(list(s.info.peers_zid())) == n - 1,
                what=f"a mesh of {n} peers",
            )
        return sessions

    yield open_mesh
    for session in opened:
        session.close()
