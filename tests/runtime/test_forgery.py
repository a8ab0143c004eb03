"""Forged neighbour states on an open Zenoh network (no credentials needed): copies of
leader L1's state with y and eta_hat = 1e300, then shifted 20 m north with the sequence
number + 1, at L1's rate; and, from before the start, a ready message for every agent at
a far-future epoch (measured before the barrier refused them: every agent waited for that
epoch and exited 2). With plausibility at the receivers (on by default) the followers
refuse them, count them, and group 1 stays in its band with no safety violation. The whole
live chain in lockstep on the stubs' clock, one process per agent."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import threading
import time

import numpy as np
import pytest

from gfmav.bus.keys import ready_key, state_key
from gfmav.bus.neighbours import StatePublisher
from gfmav.bus.payload import PayloadError, ReadyMsg, decode, encode
from gfmav.bus.session import open_session
from gfmav.metrics import metrics
from gfmav.runtime.cli import initial_states
from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, run_mission
from gfmav.sampled_sim import simulate_sampled

pytestmark = [pytest.mark.timeout(240)]

T_END = 14.0
HUGE = (2.0, 5.0)
SHIFTED = (5.0, 9.0)
PLAUSIBLE = (9.0, T_END)
"""+2 m (a jump L1's speed allows) at 500 messages/s with the sequence number ahead: before
receivers checked a leader's reference against the mission's, this forger won every time
(7.06 m final tracking error against 0.058 m clean, the issue's measurement)."""
EXTRA: list[str] = []
"""Extra agent options (``["--no-plausibility"]`` shows what the forgeries do unrefused)."""
FORGED_WALL_S = 1.0
"""Marks the forger's own messages when it hears them back."""


class Forger:
    """Publishes a forged copy of every state L1 publishes, as the attacks of the table."""

    def __init__(self, endpoint: str, mission: str, agents: list[str]):
        self.session = open_session(connect=(endpoint,))
        self.pub = StatePublisher(self.session, mission, "L1")
        self.ready = {a: self.session.declare_publisher(ready_key(mission, a)) for a in agents}
        self.sent = {"huge": 0, "shifted": 0, "plausible": 0, "ready": 0}
        self._lock = threading.Lock()
        self._latest = None
        self.session.declare_subscriber(state_key(mission, "L1"), self._on_state)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _on_state(self, sample):
        try:
            msg = decode(sample.payload.to_bytes())
        except PayloadError:
            return
        if msg.wall_s == FORGED_WALL_S:
            return  # our own forgery, heard back
        with self._lock:
            if self._latest is None or msg.seq > self._latest.seq:
                self._latest = msg

    def _loop(self):
        next_ready = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_ready:
                next_ready = time.monotonic() + 0.05
                for a, pub in self.ready.items():
                    pub.put(encode(ReadyMsg(a, True, 1e12)))
                    self.sent["ready"] += 1
            with self._lock:
                msg = self._latest
            forged = None
            if msg is not None:
                t = msg.stamp_s
                if HUGE[0] <= t < HUGE[1]:
                    forged = dataclasses.replace(msg, seq=msg.seq + 1, y=(1e300, 1e300), yhat=(1e300, 1e300),
                                                 eta=(1e300, 0.0, 1e300, 0.0), wall_s=FORGED_WALL_S)
                    kind = "huge"
                elif SHIFTED[0] <= t < SHIFTED[1]:
                    shifted = (msg.eta[0] + 20.0, *msg.eta[1:])
                    forged = dataclasses.replace(msg, seq=msg.seq + 1, y=(msg.y[0] + 20.0, msg.y[1]),
                                                 yhat=(msg.yhat[0] + 20.0, msg.yhat[1]), eta=shifted,
                                                 wall_s=FORGED_WALL_S)
                    kind = "shifted"
                elif PLAUSIBLE[0] <= t:
                    forged = dataclasses.replace(msg, seq=msg.seq + 5, y=(msg.y[0] + 2.0, msg.y[1]),
                                                 yhat=(msg.yhat[0] + 2.0, msg.yhat[1]),
                                                 eta=(msg.eta[0] + 2.0, *msg.eta[1:]),
                                                 wall_s=FORGED_WALL_S)
                    kind = "plausible"
                if forged is not None:
                    self.pub.publish(forged)
                    self.sent[kind] += 1
            time.sleep(0.002 if forged is not None and kind == "plausible" else 0.02)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.pub.close()
        for pub in self.ready.values():
            pub.undeclare()
        self.session.close()


def test_forged_leader_states_are_refused_and_group_1_keeps_its_band(mission, paper_design, tmp_path):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    base = free_udp_base(len(mission.agents))
    # lockstep: twice real time at most (the clock waits for agents that do not keep up)
    server = mission_server(mission, base_port=base, lockstep=True, speedup=2.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    urls = {a.id: f"udpin:127.0.0.1:{base + a.instance}" for a in mission.agents}
    lines: list[str] = []
    forger: list[Forger] = []

    async def main():
        async def start_forger():
            port = int(endpoint.rsplit(":", 1)[1])
            while True:  # once the run's endpoint listens (the agents then start)
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                    break
                except OSError:
                    await asyncio.sleep(0.05)
            forger.append(await asyncio.to_thread(Forger, endpoint, mission.name,
                                                  [a.id for a in mission.agents]))

        task = asyncio.create_task(start_forger())
        result = await run_mission(mission, paper_design, tmp_path, t_end=T_END, zenoh_listen=endpoint,
                                   mavlink_urls=urls, log=lines.append, clock="vehicle",
                                   agent_extra=EXTRA)
        await task
        return result

    with StubThread(server):
        try:
            result = asyncio.run(main())
        finally:
            for f in forger:
                f.close()
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, [ln for ln in lines if "error" in ln])
    sent = forger[0].sent
    assert sent["huge"] > 40 and sent["shifted"] > 60 and sent["plausible"] > 500, sent
    summary = metrics(result.run)
    print(f"forged {sent}: group 1 {summary['groups']['1']}, violations {summary['safety_violations']}, "
          f"tracking {summary['final_tracking_error_max']}")
    s = mission.safety.params
    assert summary["safety_violations"] == 0, summary
    assert summary["groups"]["1"]["max_distance"] < s.D_CM_max
    assert summary["groups"]["1"]["min_distance"] > s.D_CA_min
    # agent 1 (pinned to L1) refused the forgeries, both kinds, and said so
    _, end = read_tick_log(tmp_path / "agents" / "1.jsonl")
    l1 = end["neighbours"]["L1"]
    # (at 500 messages/s part of the forger's stream never arrives: Zenoh drops under congestion)
    assert l1["refused"] >= 0.8 * (sent["huge"] + sent["shifted"]) + 0.5 * sent["plausible"], \
        (l1, sent)
    # and the formation is the twin's, which no forger reaches (the clean run)
    twin = simulate_sampled(mission, paper_design, t_end=T_END,
                            initial_states=initial_states(mission, result.run))
    k = int(np.flatnonzero(np.isfinite(result.run.y).all(axis=(1, 2)))[-1])
    te = float(np.nanmax(result.run.tracking_error()[k]))
    te_twin = float(np.nanmax(twin.tracking_error()[k]))
    print(f"tracking error at t = {result.run.t[k]:.2f} s: {te:.3f} m, twin {te_twin:.3f} m")
    assert abs(te - te_twin) < 0.2, (te, te_twin)
    assert any("[1] warning: refusing states of L1" in ln for ln in lines)
    # the far-future ready messages were refused, counted and said, and the mission flew
    refusals = [ln for ln in lines if "start barrier: refused" in ln]
    assert refusals and "1000000000000.000" in refusals[0] and "forgery" in refusals[0], \
        [ln for ln in lines if "barrier" in ln][:5]
