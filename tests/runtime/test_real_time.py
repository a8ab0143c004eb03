"""A vehicle whose clock falls behind real time is said to: an agent on the wall clock
compares the vehicle's ``time_boot_ms`` with its own clock (:class:`ClockRate`), logs the
rate when it drops below ``REAL_TIME_MIN`` and counts the seconds in its summary, which the
run sums. Flown against stub vehicles slowed on purpose (``speedup`` 0.6: what a SITL
process starved by its host does) and, as the control, at real time."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest

from gfmav.core.design import design
from gfmav.mission import load_mission
from gfmav.runtime.cli import counters
from gfmav.runtime.supervisor import free_port, free_udp_base, run_mission
from gfmav.runtime.vehicle import ClockRate

pytestmark = [pytest.mark.timeout(120)]

PAIR = Path(__file__).resolve().parents[1] / "sitl" / "sitl_pair.toml"


def test_clock_rate_is_the_slope_of_vehicle_time_against_ours():
    r = ClockRate(window_s=5.0, every_s=0.1, min_span_s=4.0)
    for k in range(30):                       # 3 s: not enough yet
        r.add(100.0 + 0.7 * 0.1 * k, 0.1 * k)
    assert r.rate() is None
    for k in range(30, 120):                  # then 9 s more at 0.7x; the window is the last 5 s
        r.add(100.0 + 0.7 * 0.1 * k, 0.1 * k)
    assert r.rate() == pytest.approx(0.7, abs=1e-9)
    r.add(1.0, 12.0)                          # the clock went back: restarted, start again
    assert r.rate() is None


def test_a_vehicle_behind_real_time_is_reported_and_one_keeping_it_is_not(tmp_path):
    """The leader's stub keeps real time, the follower's runs at 0.6x (two stub servers,
    one run): only the follower's agent says so."""
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    m = load_mission(PAIR)
    d = design(m.problem())
    slow = 0.6
    servers, urls = {}, {}
    for agent, speedup in (("L", 1.0), ("F", slow)):
        base = free_udp_base(10 * len(m.agents), listen_offset=5)
        servers[agent] = mission_server(m, base_port=base, speedup=speedup)
        urls[agent] = f"udpin:127.0.0.1:{base + 10 * m.agent(agent).instance}"
    lines: list[str] = []
    with StubThread(servers["L"]), StubThread(servers["F"]):
        result = asyncio.run(run_mission(m, d, tmp_path / "run", t_end=8.0,
                                         zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                         mavlink_urls=urls, log=lines.append, clock="wall"))
    c = counters(result)
    per = result.loop["agents"]
    said = [s for s in lines if "x real time over the last" in s]
    print(c["vehicle_rate_min"], c["vehicles_behind_real_time_s"], said)
    assert list(c["vehicles_behind_real_time_s"]) == ["F"], (c, lines[-20:])
    assert c["vehicles_behind_real_time_s"]["F"] >= 2.0, c
    assert per["F"]["vehicle_rate_min"] == pytest.approx(slow, abs=0.08), per["F"]
    assert per["L"]["vehicle_rate_min"] == pytest.approx(1.0, abs=0.05), per["L"]
    assert len(said) == 1 and said[0].startswith("[F] vehicle 2's clock"), said  # once, at the drop
    rate = float(re.search(r"runs at ([0-9.]+)x", said[0]).group(1))
    assert rate == pytest.approx(slow, abs=0.08), said
