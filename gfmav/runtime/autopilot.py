"""Autopilot strategies: how a pilot brings each kind of vehicle under external control,
what its setpoints look like, and how it is let go. One class per autopilot; the agent's
loop never asks which autopilot it talks to.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from gfmav.core.vertical import ALT_MAX_CLIMB_M_S, climb_rate
from gfmav.errors import LinkError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import position_target_type_mask, quaternion_from_tilt
from gfmav.mavlink.modes import ModeTable, mode_table
from gfmav.runtime.vehicle import VehicleClient

__all__ = ["Autopilot", "Px4", "ArduCopter", "ArduRover", "strategy_for", "READY_TIMEOUT_S"]

ARMED_WAIT_S = 10.0
"""How long an accepted arming may take to show in the heartbeat."""
DISARMED_WAIT_S = 3.0
"""After a refused takeoff, how long a heartbeat may take to say the vehicle disarmed."""
TAKEOFF_ATTEMPTS = 3
"""Takeoffs asked for, arming again before each after the first (see :meth:`prepare`)."""
READY_TIMEOUT_S = 120.0
"""How long a vehicle may take to become armable (a real SITL needs 40-60 s after boot)."""

# Every setpoint gives whole groups of three axes: ArduCopter ignores a group as soon as one
# of its bits is set and holds position on a mix such as velocity x/y with position z
# (ArduCopter/GCS_MAVLink_Copter.cpp; gfmav.mavlink.codec.copter_guided_target). PX4 reads
# each axis on its own (src/modules/mavlink/mavlink_receiver.cpp) and takes them as well.
# Yaw is held at 0 (north): the attitude profiles' tilt convention assumes it.
_VEL_MASK = position_target_type_mask(vel_ne=True, vel_d=True, yaw=True)
_ACC_MASK = position_target_type_mask(acc_ne=True, acc_d=True, yaw=True)
_POS_MASK = position_target_type_mask(pos_ne=True, pos_d=True, yaw=True)

ALT_ACC_KP, ALT_ACC_KD, ALT_MAX_ACC_M_S2 = 1.0, 2.0, 2.0
"""Altitude loop of acceleration setpoints (critically damped, 1 rad/s) and its bound."""


def climb_for(alt_target_m: float, alt_m: float, max_m_s: float = ALT_MAX_CLIMB_M_S) -> float:
    """Climb rate (m/s, up) of the altitude loop that holds ``alt_target_m``
    (:func:`gfmav.core.vertical.climb_rate`: the twin flies the same loop)."""
    return climb_rate(alt_target_m, alt_m, max_m_s)


MODE_CONFIRM_S = 8.0
"""How long an accepted mode change may take to show in a heartbeat: heartbeats come at
1 Hz of the vehicle's time, several may be lost, and a lockstep clock may run slow."""


class Autopilot:
    """Common sequence: wait for a position estimate, arm (retrying while the autopilot
    refuses, showing its pre-arm messages), take off to the altitude, stream setpoints, then
    switch to the external-control mode and confirm it from the heartbeat."""

    name = "generic"
    takes_off = True

    def __init__(self, table: ModeTable, log=print):
        self.table = table
        self.log = log

    # ---------------------------------------------------------------- modes
    def mode_name(self, v: VehicleClient) -> str:
        if v.heartbeat is None:
            return "?"
        return self.table.name_of(v.heartbeat.custom_mode) or f"custom {v.heartbeat.custom_mode}"

    def in_mode(self, v: VehicleClient, name: str) -> bool:
        return v.heartbeat is not None and v.heartbeat.custom_mode == self.table.custom_mode(name)

    async def set_mode(self, v: VehicleClient, name: str, timeout_s: float = MODE_CONFIRM_S,
                       stop_waiting=None) -> bool:
        """Ask for mode ``name``; True once a heartbeat shows it. An accepted change that no
        heartbeat has shown after ``timeout_s`` (or once ``stop_waiting()`` is true: a
        lockstep clock parked at the start sends no heartbeat until the first tick) stands,
        and gives False; a heartbeat since the change in another mode is an error."""
        p1, p2, p3 = self.table.command_params(name)
        res = await v.command(ml.MAV_CMD_DO_SET_MODE, p1, p2, p3,
                              done=lambda: self.in_mode(v, name))
        if res != ml.MAV_RESULT_ACCEPTED:
            raise LinkError(f"vehicle {v.sysid}: mode {name} refused (result {res}): "
                            + "; ".join(v.texts_since(time.time() - 2)[-2:]))
        asked = time.time()
        try:
            await v.wait_for(lambda: self.in_mode(v, name) or
                             (stop_waiting is not None and stop_waiting()), timeout_s,
                             f"mode {name} in the heartbeat")
            if self.in_mode(v, name):
                return True
        except LinkError:
            hb = v.heartbeat
            if hb is not None and hb.t_rx > asked:
                raise  # a heartbeat since the change shows another mode
        # accepted, and no heartbeat since to say otherwise (a lockstep clock parked at the
        # start barrier sends none): the ACK stands; a later heartbeat in another mode makes
        # the agent re-engage
        self.log(f"vehicle {v.sysid}: mode {name} accepted, not yet confirmed by a heartbeat")
        return False

    @property
    def external(self) -> str:
        return self.table.external

    # ---------------------------------------------------------------- sequence
    async def wait_ready(self, v: VehicleClient, timeout_s: float = READY_TIMEOUT_S) -> None:
        await v.wait_for(lambda: v.sample is not None, timeout_s, "a position estimate")

    async def arm(self, v: VehicleClient, timeout_s: float = READY_TIMEOUT_S) -> None:
        deadline = time.time() + timeout_s
        shown = 0.0
        while True:
            t0 = time.time()
            try:
                res = await v.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1.0,
                                      done=lambda: v.armed)
            except LinkError:
                if time.time() > deadline:
                    raise
                res = None  # unanswered on a lossy link: ask again
            if res == ml.MAV_RESULT_ACCEPTED:
                # heartbeats come at 1 Hz, later when the machine is busy
                await v.wait_for(lambda: v.armed, ARMED_WAIT_S, "armed state in the heartbeat")
                return
            texts = v.texts_since(t0 - 0.5)
            if time.time() - shown > 5.0:
                shown = time.time()
                self.log(f"vehicle {v.sysid}: arming refused"
                         + (f" ({texts[-1]})" if texts else f" (result {res})") + ", retrying")
            if time.time() > deadline:
                raise LinkError(f"vehicle {v.sysid}: arming refused for {timeout_s:g} s"
                                + (f": {texts[-1]}" if texts else ""))
            await asyncio.sleep(1.0)

    async def takeoff(self, v: VehicleClient, alt_m: float) -> None:
        raise NotImplementedError

    def _climbing(self, v: VehicleClient, alt0_m: float | None):
        """A predicate: the vehicle has started its takeoff (it says so, or it rose 0.3 m)."""
        def done() -> bool:
            if not v.armed:
                return False
            if v.landed_state in (ml.MAV_LANDED_STATE_TAKEOFF, ml.MAV_LANDED_STATE_IN_AIR):
                return True
            return v.sample is not None and alt0_m is not None and v.sample.alt_m > alt0_m + 0.3
        return done

    async def prepare(self, v: VehicleClient, alt_m: float) -> None:
        """From boot to hovering (or standing) at ``alt_m`` above the mission origin; a
        vehicle already flying (a previous run left it hovering) is taken where it is."""
        await self.wait_ready(v)
        if self.takes_off and self.airborne(v):
            self.log(f"vehicle {v.sysid} is already flying at {v.sample.alt_m:.1f} m: "
                     f"taking it where it is")
            await self.reposition(v, alt_m)
            await v.wait_for(lambda: v.sample is not None and abs(v.sample.alt_m - alt_m) < 0.5,
                             60.0, f"altitude {alt_m:g} m")
            return
        await self.before_arm(v)
        await self.arm(v)
        if self.takes_off:
            for attempt in range(TAKEOFF_ATTEMPTS):
                try:
                    await self.takeoff(v, alt_m)
                    break
                except LinkError as e:
                    # armed and idle on the ground, an autopilot disarms itself (PX4's
                    # COM_DISARM_PRFLT; ArduPilot's DISARM_DELAY, Copter::auto_disarm_check in
                    # ArduCopter/motors.cpp: 10 s); over a lossy link, or from a busy
                    # machine, the takeoff can come after that: arm again and ask again
                    if attempt == TAKEOFF_ATTEMPTS - 1:
                        raise
                    try:  # the heartbeat that says so comes at 1 Hz
                        await v.wait_for(lambda: not v.armed, DISARMED_WAIT_S, "disarmed")
                    except LinkError:
                        raise e from None  # refused for another reason
                    self.log(f"{e}; the vehicle disarmed before its takeoff: arming again")
                    await self.before_arm(v)
                    await self.arm(v)
            await v.wait_for(lambda: v.sample is not None and abs(v.sample.alt_m - alt_m) < 0.5,
                             60.0, f"altitude {alt_m:g} m")

    def airborne(self, v: VehicleClient) -> bool:
        """Armed and in the air (EXTENDED_SYS_STATE, else more than 1 m above its home)."""
        if not v.armed or v.sample is None:
            return False
        if v.landed_state is not None:
            return v.landed_state == ml.MAV_LANDED_STATE_IN_AIR
        home_up = (v.home.alt_m - v.origin.alt_m) if v.home is not None else 0.0
        return v.sample.alt_m - home_up > 1.0

    async def reposition(self, v: VehicleClient, alt_m: float) -> None:
        """Bring a flying vehicle to ``alt_m`` over where it is."""
        raise LinkError(f"vehicle {v.sysid} is already flying; {self.name} is only taken from "
                        f"the ground: land it first")

    async def before_arm(self, v: VehicleClient) -> None:
        """Mode to be in when arming (ArduPilot takes off from GUIDED)."""

    async def engage(self, v: VehicleClient, stop_waiting=None) -> bool:
        """Switch to external control (setpoints must already be streaming); True once a
        heartbeat shows it (:meth:`set_mode`)."""
        if self.in_mode(v, self.external):
            return True
        return await self.set_mode(v, self.external, stop_waiting=stop_waiting)

    async def release(self, v: VehicleClient, action: str) -> str:
        """At the end: ``hold`` (hover where it is), ``brake``, ``land`` or ``rtl``; returns
        what the vehicle was left doing."""
        if action == "hold":
            return await self.hold(v)
        name = {"land": self.table.land, "brake": self.table.brake, "rtl": "RTL"}.get(action)
        if name is None:
            raise LinkError(f"vehicle {v.sysid}: {self.name} has no {action} mode")
        await self.set_mode(v, name)
        return self.mode_name(v)

    async def hold(self, v: VehicleClient) -> str:
        """Leave the vehicle holding its position without a pilot."""
        await self.set_mode(v, self.table.hold)
        return self.mode_name(v)

    # ---------------------------------------------------------------- setpoints
    def setpoint(self, v: VehicleClient, kind: str, u: np.ndarray, alt_m: float,
                 time_boot_ms: int = 0, climb_max_m_s: float = ALT_MAX_CLIMB_M_S):
        """The message that streams ``u`` (the law's input kind) holding ``alt_m``.

        Velocity and acceleration setpoints carry all three axes, the vertical one from an
        altitude loop on the latest sample; attitude setpoints carry the tilt with yaw 0 and
        a thrust of 0.5 ± the altitude error (ArduCopter reads it as a climb rate, 0.5 =
        hold: ``handle_message_set_attitude_target``).
        """
        mav = v.link.mav
        target = v.sysid or 1
        s = v.sample
        alt_now = s.alt_m if s is not None else alt_m
        if kind == "velocity":
            vz = -climb_for(alt_m, alt_now, climb_max_m_s)
            return mav.set_position_target_local_ned_encode(
                time_boot_ms, target, 1, ml.MAV_FRAME_LOCAL_NED, _VEL_MASK,
                0, 0, 0, float(u[0]), float(u[1]), vz, 0, 0, 0, 0.0, 0.0)
        if kind == "acceleration":
            climb = s.climb_m_s if s is not None else 0.0
            az = -float(np.clip(ALT_ACC_KP * (alt_m - alt_now) - ALT_ACC_KD * climb,
                                -ALT_MAX_ACC_M_S2, ALT_MAX_ACC_M_S2))
            return mav.set_position_target_local_ned_encode(
                time_boot_ms, target, 1, ml.MAV_FRAME_LOCAL_NED, _ACC_MASK,
                0, 0, 0, 0, 0, 0, float(u[0]), float(u[1]), az, 0.0, 0.0)
        if kind == "attitude":
            q = quaternion_from_tilt(float(u[0]), float(u[1]), 0.0)
            thrust = float(np.clip(0.5 + 0.05 * (alt_m - alt_now), 0.2, 0.8))
            return mav.set_attitude_target_encode(time_boot_ms, target, 1, 0b00000111, q, 0, 0, 0,
                                                  thrust)
        raise ValueError(f"unknown input kind {kind!r}")

    def position_setpoint(self, v: VehicleClient, pos_ne: np.ndarray, alt_m: float,
                          time_boot_ms: int = 0):
        """A position target (mission frame north/east, altitude above the origin): what a
        vehicle is left with to hold where it is. It never times out in GUIDED."""
        n, e = v.local_ne_for(pos_ne)
        return v.link.mav.set_position_target_local_ned_encode(
            time_boot_ms, v.sysid or 1, 1, ml.MAV_FRAME_LOCAL_NED, _POS_MASK,
            float(n), float(e), v.local_down_for(alt_m), 0, 0, 0, 0, 0, 0, 0.0, 0.0)

class Px4(Autopilot):
    """PX4: arm, AUTO.TAKEOFF to an AMSL altitude, stream, OFFBOARD (after >= 1 s of
    setpoints), AUTO.LOITER or AUTO.LAND at the end."""

    name = "px4"

    async def takeoff(self, v: VehicleClient, alt_m: float) -> None:
        amsl = v.origin.alt_m + alt_m
        alt0 = v.sample.alt_m if v.sample is not None else None
        res = await v.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                              float("nan"), amsl, done=self._climbing(v, alt0))
        if res != ml.MAV_RESULT_ACCEPTED:
            raise LinkError(f"vehicle {v.sysid}: takeoff refused (result {res}): "
                            + "; ".join(v.texts_since(time.time() - 2)[-2:]))


class ArduCopter(Autopilot):
    """ArduPilot Copter: GUIDED, arm, NAV_TAKEOFF to a height above home at once (it
    disarms when armed and idle for 10 s), setpoints in GUIDED; at the end a position target
    in GUIDED (hold), BRAKE, LAND or RTL."""

    name = "ardupilot-copter"

    async def before_arm(self, v: VehicleClient) -> None:
        await self.set_mode(v, "GUIDED")

    async def hold(self, v: VehicleClient) -> str:
        """GUIDED with a position target where the copter is: it never times out, and it
        holds without RC, which LOITER does not (throttle at minimum: it descends and lands).
        Outside GUIDED, or without a position: BRAKE."""
        s = v.sample
        if s is None or not self.in_mode(v, self.external):
            await self.set_mode(v, self.table.brake)
            return self.mode_name(v)
        for _ in range(3):  # UDP: say it more than once
            v.send(self.position_setpoint(v, s.pos_ne, s.alt_m))
            await asyncio.sleep(0.05)
        return (f"GUIDED holding {s.pos_ne[0]:.1f} m N, {s.pos_ne[1]:.1f} m E, "
                f"{s.alt_m:.1f} m (position target)")

    async def reposition(self, v: VehicleClient, alt_m: float) -> None:
        if not self.in_mode(v, self.external):
            await self.set_mode(v, self.external)
        here = v.sample.pos_ne.copy()
        for _ in range(3):
            v.send(self.position_setpoint(v, here, alt_m))
            await asyncio.sleep(0.05)

    async def takeoff(self, v: VehicleClient, alt_m: float) -> None:
        rel = alt_m - ((v.home.alt_m - v.origin.alt_m) if v.home is not None else 0.0)
        alt0 = v.sample.alt_m if v.sample is not None else None
        res = await v.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, rel,
                              done=self._climbing(v, alt0))
        if res != ml.MAV_RESULT_ACCEPTED:
            raise LinkError(f"vehicle {v.sysid}: takeoff refused (result {res}): "
                            + "; ".join(v.texts_since(time.time() - 2)[-2:]))


class ArduRover(Autopilot):
    """ArduPilot Rover: GUIDED, arm, drive; HOLD at the end. No takeoff."""

    name = "ardupilot-rover"
    takes_off = False

    async def before_arm(self, v: VehicleClient) -> None:
        await self.set_mode(v, "GUIDED")


class Px4Rover(Px4):
    name = "px4-rover"
    takes_off = False


def strategy_for(autopilot: str, frame: str, log=print) -> Autopilot:
    """The strategy of a profile's ``autopilot`` (``stub`` behaves as PX4) and ``frame``."""
    table = mode_table(autopilot, frame)
    if autopilot == "ardupilot":
        return (ArduRover if frame == "rover" else ArduCopter)(table, log)
    return (Px4Rover if frame == "rover" else Px4)(table, log)
