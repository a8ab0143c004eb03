"""MAVSDK (the native binding, ``mavsdk>=4``) flies the stub as a user would fly PX4."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim_stub.cli import add_vehicle
from sim_stub.faults import LossyLink
from sim_stub.server import StubServer

from .conftest import free_ports, until

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    AccelerationNed,
    OffboardAsync,
    OffboardError,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.timeout(90)

SPEEDUP = 2.0




async def fly(port, vehicle, stub, link, kind, u):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None and await system.get_system_id() == 1
        action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
        await tel.set_rate_position_velocity_ned(50.0)
        await until(tel.health_all_ok, bool, 10, "health")
        await action.arm()
        await until(tel.armed, bool, 5, "armed")
        await action.takeoff()
        await until(tel.flight_mode, lambda f: f == FlightMode.HOLD, 15, "hold after takeoff")
        assert await tel.in_air()

        setpoint = (VelocityNedYaw(u[0], u[1], 0.0, 0.0) if kind == "velocity"
                    else AccelerationNed(u[0], u[1], 0.0))
        send = off.set_velocity_ned if kind == "velocity" else off.set_acceleration_ned
        await send(setpoint)
        deadline = time.monotonic() + 5
        while True:   # PX4 wants the stream established first: retry as a user would
            try:
                await off.start()
                break
            except OffboardError:
                assert time.monotonic() < deadline, "offboard never accepted"
                await asyncio.sleep(0.1)
        await until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD, 5, "offboard")
        t1, x1 = stub.call(lambda: (vehicle.t, vehicle.x.copy()))

        samples = []
        async for pv in tel.subscribe_position_velocity_ned():
            t = vehicle.t
            if t > t1 + 0.1:
                samples.append((t, pv.position.north_m, pv.position.east_m))
            if t > t1 + 4.0:
                break

        # Offboard loss: the link drops everything MAVSDK sends from now on.
        link.loss_in = 1.0
        await until(tel.flight_mode, lambda f: f == FlightMode.HOLD, 5, "failsafe hold")
        assert vehicle.counters.failsafes == 1
        # COM_OF_LOSS_T = 1 s after the last setpoint, to the physics step
        assert 1.0 <= vehicle.failsafe_t - vehicle.last_setpoint_t <= 1.02
        link.loss_in = 0.0
        await off.stop()
        await action.land()
        await until(tel.in_air, lambda a: not a, 20, "landed")
        await until(tel.armed, lambda a: not a, 10, "auto-disarm after landing")
        return t1, x1, samples


@pytest.mark.parametrize("name,kind,u", [("multirotor_velocity", "velocity", (1.0, -0.5)),
                                         ("paper_follower_a", "acceleration", (3.0, -1.5))])
def test_mavsdk_arms_takes_off_flies_offboard_trips_failsafe_and_lands(profile, stub_thread,
                                                                       name, kind, u):
    prof = profile(name)
    base = free_ports(1, span=41)
    server = StubServer(speedup=SPEEDUP)
    link = LossyLink(seed=3)
    vehicle = add_vehicle(server, prof, 0, base_port=base, link=link.wrap)
    stub = stub_thread(server)
    t1, x1, samples = asyncio.run(fly(base, vehicle, stub, link, kind, u))

    A, B, C = prof.model.A, prof.model.B, prof.model.C
    times = np.array([s[0] for s in samples])
    sol = solve_ivp(lambda t, x: A @ x + B @ np.array(u), (t1, times[-1] + 0.1), x1,
                    dense_output=True, rtol=1e-10, atol=1e-10)
    observed = np.array([[s[1], s[2]] for s in samples])
    assert np.linalg.norm(observed[-1] - observed[0]) > 0.3
    # A sample is stamped with the stub's time when MAVSDK hands it over, which is later
    # than when it was measured (telemetry period, MAVSDK's queue, a loaded machine). So
    # each sample must lie on the predicted trajectory at most 0.5 s (simulated) earlier.
    lags = np.linspace(0.0, 0.5, 101)
    err = []
    for t, obs in zip(times, observed, strict=True):
        taus = np.clip(t - lags, t1, None)
        predicted = (C @ sol.sol(taus)).T - vehicle.home_ne
        err.append(np.linalg.norm(predicted - obs, axis=1).min())
    assert max(err) < 0.03, max(err)
    assert vehicle.counters.rx_bad_frames == 0 and vehicle.counters.internal_errors == 0


def test_mavsdk_drives_the_ardupilot_copter_flavour_through_guided(profile, stub_thread):
    import dataclasses

    prof = dataclasses.replace(profile("multirotor_velocity"), autopilot="ardupilot")
    base = free_ports(1, span=6)
    server = StubServer(speedup=SPEEDUP)
    vehicle = add_vehicle(server, prof, 0, base_port=base)
    stub_thread(server)

    async def run():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{base}")
            system = await m.first_autopilot(timeout_s=10.0)
            tel, action, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await tel.set_rate_position_velocity_ned(10.0)     # ArduPilot streams on request
            await until(tel.position_velocity_ned,
                        lambda pv: pv.position.north_m == pv.position.north_m, 10, "position")
            await action.arm()
            await action.takeoff()
            await until(tel.in_air, bool, 10, "in air")
            assert vehicle.mode == "GUIDED"
            await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            await off.start()
            await until(tel.position_velocity_ned, lambda pv: pv.velocity.north_m_s > 0.9, 10,
                        "moving north")

    asyncio.run(run())
    assert vehicle.counters.commands_denied == 0
