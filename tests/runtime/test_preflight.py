"""The pre-flight check (gfmav.runtime.preflight): before the start the supervisor flies the
sampled twin from where the vehicles are, and refuses a start that the twin predicts leaves
the band, naming the pair, the time and the bound; agents exit 2 before the start, their
vehicles holding. Flown against stub vehicles placed elsewhere than the mission's starts (as
an earlier mission could leave them), the agents reading the shipped mission."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import numpy as np
import pytest

from gfmav.bus.payload import StateMsg
from gfmav.core.design import design
from gfmav.errors import GfmavError
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.runtime.preflight import Verdict, predict
from gfmav.runtime.supervisor import free_port, free_udp_base, run_mission
from tests.crossing import mission_with_starts

pytestmark = [pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[2]
QUAD = ROOT / "mission" / "sitl_quad.toml"


def _states(m, positions: dict[str, tuple[float, float]]) -> dict[str, StateMsg]:
    out = {}
    for a in m.agents:
        y = positions.get(a.id, tuple(np.asarray(a.vehicle.model.C @ a.x0, float))
                          if not a.is_leader else (0.0, 0.0))
        out[a.id] = StateMsg(agent=a.id, seq=1, stamp_s=0.0, wall_s=0.0, y=tuple(y),
                             yhat=(0.0, 0.0), leader=a.is_leader, vel=(0.0, 0.0),
                             eta=(0.0,) * 4)
    return out


@pytest.fixture(scope="module")
def quad():
    m = load_mission(QUAD)
    return m, design(m.problem())


def test_go_from_the_mission_starts(quad):
    m, d = quad
    v = predict(m, d, _states(m, {}))
    assert v.ok, v.line
    closest = float(re.search(r"closest ([0-9.]+) m", v.line).group(1))
    assert closest > m.safety.params.D_CA_min


def test_refused_when_two_followers_start_inside_d_ca_min(quad):
    m, d = quad
    a1 = m.agent("A1")
    y1 = np.asarray(a1.vehicle.model.C @ a1.x0, float)
    v = predict(m, d, _states(m, {"A2": tuple(y1 + [1.0, 0.0])}))
    assert not v.ok
    assert re.search(r"brings A1 and A2 to 1\.[0-9]{2} m at t = 0\.0 s \(D_CA,min 2 m", v.line), v.line


def test_refused_when_a_follower_starts_out_of_range(quad):
    m, d = quad
    v = predict(m, d, _states(m, {"B2": (80.0, 0.0)}))
    assert not v.ok and "D_CM,max 40 m" in v.line and "B2" in v.line, v.line


def test_a_verdict_survives_its_wire_form_and_garbage_is_refused():
    v = Verdict(False, "pre-flight: no")
    assert Verdict.decode(v.encode()) == v
    for junk in (b"{}", b"[1]", b'{"ok": 1, "line": "x"}'):
        with pytest.raises(ValueError):
            Verdict.decode(junk)


def _parked(m, tmp_path):
    """The vehicles of ``m`` booted at its starts but for A2, parked 1 m north of A1's."""
    x0 = [np.asarray(a.x0, float).copy() for a in m.followers]
    ia1, ia2 = [k for k, a in enumerate(m.followers) if a.id in ("A1", "A2")]
    C = m.followers[ia1].vehicle.model.C
    x0[ia2] = np.linalg.pinv(C) @ (C @ x0[ia1] + [1.0, 0.0])
    return load_mission(mission_with_starts(QUAD, m, x0, tmp_path / "parked.toml"))


def _stubs(m_agents, m_vehicles, lockstep: bool):
    """A stub server flying ``m_vehicles`` and the agents' links to it."""
    from sim_stub.cli import mission_server

    base = free_udp_base(10 * len(m_agents.agents), listen_offset=5)
    server = mission_server(m_vehicles, base_port=base, lockstep=lockstep, speedup=4.0)
    return server, {a.id: f"udpin:127.0.0.1:{base + 10 * a.instance}" for a in m_agents.agents}


def _fly(m_agents, m_vehicles, tmp_path, clock):
    from sim_stub.server import StubThread

    d = design(m_agents.problem())
    server, urls = _stubs(m_agents, m_vehicles, clock == "vehicle")
    lines: list[str] = []
    with StubThread(server):
        try:
            result = asyncio.run(run_mission(m_agents, d, tmp_path / "run", t_end=8.0,
                                             zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                             mavlink_urls=urls, log=lines.append, clock=clock))
        except GfmavError as e:
            return e, lines
    return result, lines


def test_a_start_from_elsewhere_is_refused_before_anything_flies(quad, tmp_path):
    m, _ = quad
    e, lines = _fly(m, _parked(m, tmp_path), tmp_path, "vehicle")
    assert isinstance(e, GfmavError), "the run started"
    assert str(e).startswith("pre-flight:") and "A1 and A2" in str(e), e
    refused = [s for s in lines if "exit 2" in s or str(e) in s]
    assert refused, lines[-20:]
    ticks = (tmp_path / "run" / "agents").glob("*.jsonl")
    assert all(p.stat().st_size == 0 for p in ticks), "an agent ticked"


def test_with_assemble_a_start_from_elsewhere_is_flown_to_the_starts_first(quad, tmp_path):
    """The same refused start with --assemble: every vehicle climbs to a transit altitude of
    its own, flies to its start, descends; the check then says go and the mission flies. No
    two vehicles come closer in 3-D than they started (A1 and A2 were parked 1 m apart) or
    than D_CA,min."""
    import threading

    from sim_stub.server import StubThread

    m, d = quad
    server, urls = _stubs(m, _parked(m, tmp_path), lockstep=True)
    lines: list[str] = []
    track: list[np.ndarray] = []
    stop = threading.Event()

    def where():
        return np.array([[*v.position_ne_m, v.alt_m] for v in server.vehicles])

    with StubThread(server) as stub:
        def sample():
            while not stop.wait(0.02):
                track.append(stub.call(where))
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            result = asyncio.run(run_mission(m, d, tmp_path / "run", t_end=8.0, assemble=True,
                                             zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                             mavlink_urls=urls, log=lines.append, clock="vehicle"))
        finally:
            stop.set()
            sampler.join()
    said = [s for s in lines if "pre-flight" in s]
    assert any("assembling instead" in s for s in said), said
    assert [f"phase {k}/3" in " ".join(said) for k in (1, 2, 3)] == [True] * 3, said
    assert any("go after assembly" in s for s in said), said
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-10:])
    assert metrics(result.run)["safety_violations"] == 0
    # in 3-D, from all holding at their altitudes (before the assembly) on: nobody closer than
    # it was then, or than D_CA,min
    P = np.array(track)
    alt = np.array([a.altitude_m for a in m.agents])
    ready = np.flatnonzero((np.abs(P[:, :, 2] - alt) < 0.6).all(axis=1))
    P = P[ready[0]:]
    n = P.shape[1]
    closest = min(float(np.linalg.norm(P[:, i] - P[:, j], axis=1).min())
                  for i in range(n) for j in range(i + 1, n)
                  if np.linalg.norm(P[0, i] - P[0, j]) >= m.safety.params.D_CA_min)
    print("\n".join(s for s in said if "phase" in s or "go after" in s))
    print(f"closest 3-D approach during the assembly of pairs that began >= D_CA,min apart: "
          f"{closest:.2f} m")
    for i in range(n):
        for j in range(i + 1, n):
            D = np.linalg.norm(P[:, i] - P[:, j], axis=1)
            assert D.min() >= min(D[0], m.safety.params.D_CA_min) - 0.1, (i, j, D[0], D.min())
    # every follower flew the mission at its altitude
    end = P[-1]
    for k, a in enumerate(m.agents):
        if not a.is_leader:
            assert abs(end[k, 2] - a.altitude_m) < 1.0, (a.id, end[k])
