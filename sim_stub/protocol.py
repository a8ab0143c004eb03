"""The MAVLink protocol of a stub vehicle: what each incoming message and command does.

:class:`MavlinkProtocol` is the part of :class:`sim_stub.vehicle.StubVehicle` that reads
decoded messages (``handle``): commands (COMMAND_LONG/INT and their ACKs), modes, setpoints
(SET_POSITION_TARGET_LOCAL_NED / GLOBAL_INT, SET_ATTITUDE_TARGET, parsed into a
:class:`sim_stub.vehicle.Setpoint`), parameters, TIMESYNC, stream requests, the mission
protocol (handed to :class:`sim_stub.mission.MissionServer`) and MAVLink FTP (NAKed). What a
command *means* for the autopilot (may it arm, which mode, what a takeoff does) is the
flavour's (:mod:`sim_stub.flavours`); what the vehicle then does is the vehicle's
(:mod:`sim_stub.vehicle`) and its physics' (:mod:`sim_stub.physics`).
"""

from __future__ import annotations

import math

import numpy as np

from gfmav.mavlink.codec import (
    AttitudeTargetMask,
    euler_from_quaternion,
    param_from_wire,
    param_to_wire,
    position_target_fields,
    tilt_from_quaternion,
)
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.vehicle import GRAVITY_M_S2
from sim_stub.mavlink_extras import MAVLINK_MSG_ID_PROTOCOL_VERSION, ProtocolVersionMessage, ftp_reply
from sim_stub.mission import MISSION
from sim_stub.modes import FORCE_MAGIC, Behaviour
from sim_stub.physics import Setpoint

__all__ = ["MavlinkProtocol", "STAMP_WINDOW_S", "STAMP_AHEAD_S"]

STAMP_WINDOW_S = 1.0
"""A setpoint's ``time_boot_ms`` up to this behind the vehicle's clock is a lockstep stamp
(a client stamping with its own boot time is almost never this close)."""
STAMP_AHEAD_S = 10.0
"""... and up to this ahead: a controller that holds its vehicle until an agreed start stamps
its hold with the start from when it is agreed (a host of many agents, whose view of the
clock may lag, could otherwise stamp too late for the clock to wait there)."""
_ACK = ml.MAV_RESULT_ACCEPTED
_DENIED = ml.MAV_RESULT_DENIED
_UNSUPPORTED = ml.MAV_RESULT_UNSUPPORTED
_FAILED = ml.MAV_RESULT_FAILED
_STREAMED_ONLY = (ml.MAVLINK_MSG_ID_ODOMETRY,)
"""Messages REQUEST_MESSAGE may ask for only where the flavour streams them."""


class MavlinkProtocol:
    """Incoming messages and commands of :class:`sim_stub.vehicle.StubVehicle` (a mixin: it
    reads and changes the vehicle's state and queues replies on its ``outbox``)."""

    # incoming ----------------------------------------------------------------------------
    def handle(self, msg) -> None:
        """Act on one decoded message and queue the replies."""
        self.counters.rx_messages += 1
        handler = self._HANDLERS.get(msg.get_msgId())
        if handler is None:
            self.counters.rx_ignored += 1
            return
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        if target_system not in (0, self.system_id) or target_component not in (0, 1):
            self.counters.rx_other_target += 1
            return
        try:
            handler(self, msg)
        except (ValueError, OverflowError, TypeError):
            # A value the handlers did not foresee (e.g. an absurd float in an int field).
            self.counters.rx_invalid += 1

    def _on_command_long(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._cmd_frame = None
        self._command(msg.command, params, msg)

    def _on_command_int(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z)
        self._cmd_frame = msg.frame
        self._command(msg.command, params, msg)

    def _command(self, command: int, params: tuple, msg) -> None:
        self.counters.commands += 1
        self._after_ack: list = []
        handler = self._COMMANDS.get(command)
        if handler is None:
            result, text = _UNSUPPORTED, None
        else:
            result, text = handler(self, tuple(float(p) for p in params))
        if result == _UNSUPPORTED:
            self.counters.commands_unsupported += 1
        elif result != _ACK:
            self.counters.commands_denied += 1
        self.outbox.append(ml.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if text:
            self.statustext(text, ml.MAV_SEVERITY_CRITICAL if result != _ACK
                            else ml.MAV_SEVERITY_INFO)
        self.outbox.extend(self._after_ack)

    def _on_set_mode(self, msg) -> None:
        self.counters.commands += 1
        if not msg.base_mode & 1:
            result, text = _DENIED, "Mode denied: custom mode flag not set"
        else:
            result, text = self._enter_mode(int(msg.custom_mode))
        if result != _ACK:
            self.counters.commands_denied += 1
        self.outbox.append(ml.MAVLink_command_ack_message(
            ml.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if text:
            self.statustext(text, ml.MAV_SEVERITY_CRITICAL)

    def _enter_mode(self, custom_mode: int) -> tuple[int, str | None]:
        name = self.flavour.modes.name_of(custom_mode)
        if name is None:
            return _DENIED, f"Mode denied: unknown mode {custom_mode:#x}"
        if name == self.mode:
            return _ACK, None
        if name not in self.flavour.behaviours:
            return _DENIED, f"Mode denied: {name} not simulated"
        why = self.flavour.mode_refusal(self, name)
        if why is not None:
            return _DENIED, why
        self.set_mode(name)
        return _ACK, None

    def _on_position_target(self, msg) -> None:
        if msg.coordinate_frame != ml.MAV_FRAME_LOCAL_NED:
            return self._reject_setpoint(f"Setpoint refused: frame {msg.coordinate_frame} "
                                         f"(use LOCAL_NED)", "frame")
        pt, refusal, hold = self.flavour.position_target(position_target_fields(msg))
        if pt is None:
            if hold and self.flavour.accepts_setpoints(self):
                self.counters.setpoints_held += 1
                self.target = Setpoint(t=self.t, pos_ne=self.position_ne_m, vel_ne=np.zeros(2),
                                       alt_m=self.alt_m)
            return self._reject_setpoint(f"Setpoint type_mask {msg.type_mask}: {refusal}", "mask")
        if not all(math.isfinite(v) for v in pt.used_values()):
            return self._reject_setpoint("Setpoint refused: non-finite value", "nan")
        lim = self.profile.limits
        clamped = False
        vel = acc = pos = None
        if pt.vel_ne is not None:
            vel, c = _clip_norm_flag(np.array(pt.vel_ne), lim.speed_m_s)
            clamped |= c
        if pt.acc_ne is not None:
            acc, c = _clip_norm_flag(np.array(pt.acc_ne), lim.accel_m_s2)
            clamped |= c
        climb = None
        alt = None
        if pt.pos_d is not None:
            alt = -pt.pos_d
        elif pt.vel_d is not None:
            climb = -pt.vel_d
            if abs(climb) > lim.climb_m_s:
                climb = math.copysign(lim.climb_m_s, climb)
                clamped = True
        u = None
        if pt.pos_ne is not None:
            pos = np.array(pt.pos_ne) + self.home_ne
        elif self.profile.input == "velocity" and vel is not None:
            u = vel
        elif self.profile.input == "acceleration" and acc is not None:
            u = acc
        elif vel is None and acc is None:
            pos = self.position_ne_m
        sp = Setpoint(t=self.t, pos_ne=pos, vel_ne=vel, acc_ne=acc, u=u, alt_m=alt,
                      climb_m_s=climb, yaw_rad=pt.yaw_rad,
                      times_out=pt.pos_ne is None and (vel is not None or acc is not None))
        self._take_setpoint(sp, clamped, msg.time_boot_ms)

    def _on_position_target_global(self, msg) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, read as the LOCAL_NED target at the same point
        (ArduCopter ``handle_message_set_position_target_global_int``, PX4
        ``MavlinkReceiver::handle_message_set_position_target_global_int``): lat/lon in
        degrees x 1e7; ``alt`` AMSL (GLOBAL_INT) or above home (RELATIVE_ALT_INT, and
        TERRAIN_ALT_INT over the stub's flat ground); velocities NED as in LOCAL_NED."""
        frames = {ml.MAV_FRAME_GLOBAL_INT: self.home.alt_m,
                  ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: 0.0,
                  ml.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: 0.0}
        if msg.coordinate_frame not in frames:
            return self._reject_setpoint(f"Setpoint refused: frame {msg.coordinate_frame} "
                                         f"(use GLOBAL_INT or GLOBAL_RELATIVE_ALT_INT)", "frame")
        lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return self._reject_setpoint("Setpoint refused: latitude/longitude out of range",
                                         "nan")
        north, east = self.to_ne(lat, lon) - self.home_ne
        local = ml.MAVLink_set_position_target_local_ned_message(
            msg.time_boot_ms, msg.target_system, msg.target_component, ml.MAV_FRAME_LOCAL_NED,
            msg.type_mask, float(north), float(east), -(msg.alt - frames[msg.coordinate_frame]),
            msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate)
        self._on_position_target(local)

    def _on_attitude_target(self, msg) -> None:
        if msg.type_mask & AttitudeTargetMask.ATTITUDE_IGNORE:
            return self._reject_setpoint("Setpoint refused: rate-only attitude", "rates")
        try:
            tilt = np.array(tilt_from_quaternion(msg.q))
            _, _, yaw = euler_from_quaternion(msg.q)
        except ValueError:
            return self._reject_setpoint("Setpoint refused: non-finite quaternion", "nan")
        lim = self.profile.limits.tilt_rad
        clamped = bool(np.any(np.abs(tilt) > lim))
        tilt = np.clip(tilt, -lim, lim)
        if self.profile.input == "attitude":
            sp = Setpoint(t=self.t, u=tilt, yaw_rad=yaw, times_out=True)
        else:
            sp = Setpoint(t=self.t, acc_ne=GRAVITY_M_S2 * np.tan(tilt), yaw_rad=yaw,
                          times_out=True)
        self._take_setpoint(sp, clamped, msg.time_boot_ms)

    def _reject_setpoint(self, text: str, key: str) -> None:
        self.counters.setpoints_rejected += 1
        self.counters.rx_invalid += 1
        self.statustext(text, ml.MAV_SEVERITY_WARNING, key="sp-" + key)

    def _take_setpoint(self, sp: Setpoint, clamped: bool, time_boot_ms: int = 0) -> None:
        if not self.flavour.accepts_setpoints(self):
            self.counters.setpoints_ignored += 1
            return
        stamp = time_boot_ms * 1e-3
        if time_boot_ms > 0 and -STAMP_WINDOW_S <= stamp - self.t <= STAMP_AHEAD_S \
                and self.behaviour is Behaviour.EXTERNAL:
            hold = self.lockstep_hold_s
            if hold is not None and self.stamp_t is not None and stamp < self.stamp_t:
                # older than a command already taken (reordered on the way): not applied
                self.counters.setpoints_stale += 1
                return
            # a stamp whose interval is already over (a late controller) is applied but
            # holds nothing
            if hold is None or stamp + hold >= self.t - 1e-9:
                if self.stamp_t is None or stamp > self.stamp_t:
                    self._gate_released = False
                self.stamp_t = stamp
        if clamped:
            self.counters.setpoints_clamped += 1
            self.statustext(f"Setpoint clamped to limits "
                            f"({self.counters.setpoints_clamped} so far)",
                            ml.MAV_SEVERITY_WARNING, key="clamp")
        self.counters.setpoints += 1
        self.last_setpoint_t = self.t
        previous = self.target
        if sp.climb_m_s is not None and (previous is None or previous.climb_m_s is None):
            self.alt_target_m = self.alt_m
        if sp.yaw_rad is not None:
            self.yaw_rad = sp.yaw_rad
        self.target = sp

    def _on_param_request_list(self, msg) -> None:
        for i in range(len(self.params)):
            self.outbox.append(self._param_value(i))

    def _on_param_request_read(self, msg) -> None:
        names = list(self.params)
        if 0 <= msg.param_index < len(names):
            self.outbox.append(self._param_value(msg.param_index))
        elif msg.param_id in self.params:
            self.outbox.append(self._param_value(names.index(msg.param_id)))
        else:
            self.counters.rx_invalid += 1

    def _on_param_set(self, msg) -> None:
        spec = self._param_specs.get(msg.param_id)
        if spec is None:
            self.counters.rx_invalid += 1
            self.statustext(f"Parameter {msg.param_id[:16]} unknown", ml.MAV_SEVERITY_WARNING,
                            key="param")
            return
        try:
            value = float(param_from_wire(msg.param_value, spec.param_type,
                                          self.flavour.param_bytewise))
            why = spec.check(value)
        except (ValueError, OverflowError):
            why = f"{spec.name}: not a number"
        if why is None:
            self.params[spec.name] = value
        else:
            self.counters.rx_invalid += 1
            self.statustext(f"Parameter refused: {why}", ml.MAV_SEVERITY_WARNING)
        self.outbox.append(self._param_value(list(self.params).index(spec.name)))

    def _param_value(self, index: int):
        name = list(self.params)[index]
        spec = self._param_specs[name]
        wire = param_to_wire(self.params[name], spec.param_type, self.flavour.param_bytewise)
        return ml.MAVLink_param_value_message(name.encode("ascii"), wire, spec.param_type,
                                              len(self.params), index)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            now = max(self.t, self._t_clock)
            self.outbox.append(ml.MAVLink_timesync_message(int(now * 1e9), msg.ts1))

    def _on_request_data_stream(self, msg) -> None:
        if not self.flavour.request_data_stream(self, msg.req_stream_id,
                                                float(msg.req_message_rate), bool(msg.start_stop)):
            self.counters.rx_ignored += 1

    # mission protocol (sim_stub.mission) ------------------------------------------------
    def _on_mission_request_list(self, msg) -> None:
        self._send_mission(self.missions.on_request_list(msg, self.t))

    def _on_mission_count(self, msg) -> None:
        self._send_mission(self.missions.on_count(msg, self.t))
        self._mission_changed()

    def _on_mission_item_int(self, msg) -> None:
        self._send_mission(self.missions.on_item(msg, self.t))
        self._mission_changed()

    def _on_mission_request_int(self, msg) -> None:
        self._send_mission(self.missions.on_request_int(msg, self.t))

    def _on_mission_clear_all(self, msg) -> None:
        self._send_mission(self.missions.on_clear_all(msg, self.t))
        self._mission_changed()

    def _on_mission_ack(self, msg) -> None:
        pass  # the end of a download; nothing is pending on the vehicle's side

    def _on_mission_set_current(self, msg) -> None:
        self._set_mission_current(msg.seq)

    def _set_mission_current(self, seq: int) -> bool:
        """PX4 ``handle_mission_set_current`` / ArduPilot ``handle_mission_set_current``:
        a stored seq becomes current (in AUTO the vehicle flies on from it)."""
        if not 0 <= seq < self.missions.count(MISSION):
            self.statustext("WPM: WP CURR CMD: Not in list", ml.MAV_SEVERITY_CRITICAL,
                            key="mission")
            return False
        self.mission_seq = int(seq)
        self.mission_complete = False
        if self.behaviour is Behaviour.AUTO and self.mode != self.flavour.rtl_mode:
            self.plan = self.flavour.plan(self, self.mode)
        self.outbox.append(self._msg_mission_current())
        return True

    def _mission_changed(self) -> None:
        version = self.missions.version[MISSION]
        if version != self._mission_version:
            self._mission_version = version
            self.mission_seq = 0
            self.mission_complete = False

    def _on_heartbeat(self, msg) -> None:
        pass

    def _on_file_transfer_protocol(self, msg) -> None:
        # No files: NAK (or ACK where nothing can fail), see sim_stub.mavlink_extras.ftp_reply
        self.outbox.append(ml.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), ftp_reply(msg.payload)))

    _HANDLERS = {
        ml.MAVLINK_MSG_ID_HEARTBEAT: _on_heartbeat,
        ml.MAVLINK_MSG_ID_COMMAND_LONG: _on_command_long,
        ml.MAVLINK_MSG_ID_COMMAND_INT: _on_command_int,
        ml.MAVLINK_MSG_ID_SET_MODE: _on_set_mode,
        ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _on_position_target,
        ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _on_position_target_global,
        ml.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: _on_attitude_target,
        ml.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _on_param_request_list,
        ml.MAVLINK_MSG_ID_PARAM_REQUEST_READ: _on_param_request_read,
        ml.MAVLINK_MSG_ID_PARAM_SET: _on_param_set,
        ml.MAVLINK_MSG_ID_TIMESYNC: _on_timesync,
        ml.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: _on_request_data_stream,
        ml.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _on_mission_request_list,
        ml.MAVLINK_MSG_ID_MISSION_COUNT: _on_mission_count,
        ml.MAVLINK_MSG_ID_MISSION_ITEM_INT: _on_mission_item_int,
        ml.MAVLINK_MSG_ID_MISSION_REQUEST_INT: _on_mission_request_int,
        ml.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: _on_mission_clear_all,
        ml.MAVLINK_MSG_ID_MISSION_ACK: _on_mission_ack,
        ml.MAVLINK_MSG_ID_MISSION_SET_CURRENT: _on_mission_set_current,
        ml.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: _on_file_transfer_protocol,
    }

    # commands ----------------------------------------------------------------------------
    def _cmd_arm_disarm(self, p):
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return _ACK, None
            why = None if force else self.flavour.arm_refusal(self)
            if why is not None:
                return _DENIED, why
            self.arm()
            return _ACK, None
        if p[0] == 0.0:
            if not self.armed:
                return _ACK, None
            why = None if force else self.flavour.disarm_refusal(self)
            if why is not None:
                return _DENIED, why
            self.disarm()
            return _ACK, None
        return _DENIED, "Arm denied: param1 must be 0 or 1"

    def _cmd_set_mode(self, p):
        custom = self.flavour.mode_from_command(p[0], p[1], p[2])
        if custom is None:
            return _DENIED, "Mode change denied: malformed DO_SET_MODE"
        return self._enter_mode(custom)

    def _cmd_takeoff(self, p):
        why = self.flavour.takeoff(self, p)
        return (_DENIED, why) if why else (_ACK, None)

    def _cmd_land(self, p):
        why = self.flavour.land(self)
        return (_DENIED, why) if why else (_ACK, None)

    def _cmd_set_message_interval(self, p):
        mid, interval_us = p[0], p[1]
        if not (math.isfinite(mid) and math.isfinite(interval_us)):
            return _FAILED, None
        # interval < 0 stops, 0 restores the default, > 0 sets: each autopilot's own rules
        return self.flavour.set_message_interval(self, int(round(mid)), interval_us), None

    def _cmd_get_message_interval(self, p):
        if not math.isfinite(p[0]):
            return _DENIED, None
        mid = int(p[0])
        interval = self.streams.get(mid)
        us = -1 if interval is None else int(round(interval * 1e6))
        self._after_ack.append(ml.MAVLink_message_interval_message(mid, us))
        return _ACK, None

    def _cmd_request_message(self, p):
        if not math.isfinite(p[0]):
            return self.flavour.request_unknown_result, None
        mid = int(round(p[0]))
        if mid == MAVLINK_MSG_ID_PROTOCOL_VERSION and self.flavour.answers_protocol_version:
            return self._cmd_request_protocol_version(p)
        build = self._BUILDERS.get(mid)
        if build is None or (mid not in self.flavour.streamable and mid in _STREAMED_ONLY):
            return self.flavour.request_unknown_result, None
        self._after_ack.append(build(self))
        return _ACK, None

    def _cmd_request_protocol_version(self, p):
        """PX4 ``Mavlink::send_protocol_version`` (``src/modules/mavlink/mavlink_main.cpp``):
        version = protocol in use x 100 (MAVLink 2 here), min 100, max 200, sent as MAVLink 2.
        ArduPilot has no PROTOCOL_VERSION (see ``_ArduPilotFlavour.request_unknown_result``)."""
        if not self.flavour.answers_protocol_version:
            return _UNSUPPORTED, None
        self._after_ack.append(ProtocolVersionMessage(200, 100, 200))
        return _ACK, None

    def _cmd_autopilot_capabilities(self, p):
        self._after_ack.append(self._msg_autopilot_version())
        return _ACK, None

    def _cmd_get_home(self, p):
        self._after_ack.append(self._msg_home_position())
        return _ACK, None

    def _cmd_return_to_launch(self, p):
        """PX4 Commander (VEHICLE_CMD_NAV_RETURN_TO_LAUNCH: AUTO.RTL, TEMPORARILY_REJECTED
        when it cannot); ArduCopter ``GCS_MAVLINK_Copter`` (``set_mode(RTL)``, FAILED)."""
        mode = self.flavour.rtl_mode
        if mode is None:
            return _UNSUPPORTED, None
        result, text = self._enter_mode(self.flavour.modes.custom_mode(mode))
        if result == _ACK:
            return _ACK, None
        return self.flavour.mode_rejected_result, text

    def _cmd_reposition(self, p):
        return self.flavour.reposition(self, p, self._cmd_frame)

    def _cmd_change_speed(self, p):
        return self.flavour.change_speed(self, p)

    def _cmd_set_mission_current(self, p):
        if not math.isfinite(p[0]):
            return _DENIED, None
        return (_ACK, None) if self._set_mission_current(int(p[0])) else (_DENIED, None)

    _COMMANDS = {
        ml.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        ml.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        ml.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        ml.MAV_CMD_NAV_LAND: _cmd_land,
        ml.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        ml.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        ml.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        ml.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
        ml.MAV_CMD_REQUEST_PROTOCOL_VERSION: _cmd_request_protocol_version,
        ml.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_return_to_launch,
        ml.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        ml.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        ml.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
    }


def _clip_norm_flag(v: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    n = float(np.hypot(v[0], v[1]))
    return (v * (limit / n), True) if n > limit else (v, False)
