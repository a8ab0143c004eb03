"""The MAVLink mission protocol of the stub (missions, geofences, rally points), sans I/O.

:class:`MissionServer` keeps the three plans (``mission_type`` 0, 1, 2) and runs the
transfers of https://mavlink.io/en/services/mission.html with MISSION_*_INT messages:
upload (MISSION_COUNT -> MISSION_REQUEST_INT -> MISSION_ITEM_INT ... -> MISSION_ACK),
download (MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT -> MISSION_ITEM_INT
... <- MISSION_ACK) and MISSION_CLEAR_ALL. Each ``on_*`` method takes a decoded message and
the simulated time and returns the replies; :meth:`MissionServer.tick` returns what the
timeouts send. Where PX4 and ArduPilot answer differently (an out-of-sequence item, a
second uploader, timeouts, ArduPilot's home at seq 0) the difference is a
:class:`MissionRules` object of the flavour, as everything else that differs.

Both flavours request items with MISSION_REQUEST_INT (PX4 in its int mode, which a
MISSION_ITEM_INT switches on; the copy of ArduPilot's ``MissionItemProtocol.cpp`` consulted
requests with MISSION_REQUEST, newer releases with MISSION_REQUEST_INT; clients answer either
with MISSION_ITEM_INT). Only MISSION_*_INT items are taken (MISSION_ITEM and
MISSION_REQUEST, deprecated, are counted as ignored).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from gfmav.mavlink.codec import mavlink2 as ml

__all__ = ["MissionItem", "MissionRules", "MissionServer", "PX4_MISSION_RULES",
           "ARDUPILOT_MISSION_RULES", "MISSION", "FENCE", "RALLY"]

MISSION = ml.MAV_MISSION_TYPE_MISSION
FENCE = ml.MAV_MISSION_TYPE_FENCE
RALLY = ml.MAV_MISSION_TYPE_RALLY
_TYPES = (MISSION, FENCE, RALLY)

_GLOBAL_FRAMES = frozenset({ml.MAV_FRAME_GLOBAL, ml.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                            ml.MAV_FRAME_GLOBAL_INT, ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
RELATIVE_FRAMES = frozenset({ml.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                             ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
"""Frames whose ``z`` is metres above home (the others in ``_GLOBAL_FRAMES``: AMSL)."""

_FENCE_COMMANDS = frozenset({
    ml.MAV_CMD_NAV_FENCE_RETURN_POINT, ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, ml.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    ml.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})
_POLYGON_COMMANDS = frozenset({ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                               ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION})
_POSITION_COMMANDS = frozenset({
    ml.MAV_CMD_NAV_WAYPOINT, ml.MAV_CMD_NAV_LOITER_UNLIM, ml.MAV_CMD_NAV_LOITER_TIME,
    ml.MAV_CMD_NAV_LAND, ml.MAV_CMD_NAV_TAKEOFF, ml.MAV_CMD_NAV_LOITER_TO_ALT,
    ml.MAV_CMD_DO_SET_ROI_LOCATION, ml.MAV_CMD_NAV_VTOL_TAKEOFF, ml.MAV_CMD_NAV_VTOL_LAND,
    ml.MAV_CMD_CONDITION_GATE, ml.MAV_CMD_NAV_RALLY_POINT, *_FENCE_COMMANDS})
"""Commands PX4's ``parse_mavlink_mission_item`` takes in a global frame."""
_MISSION_FRAME_COMMANDS = frozenset({
    ml.MAV_CMD_DO_JUMP, ml.MAV_CMD_DO_CHANGE_SPEED, ml.MAV_CMD_DO_SET_HOME,
    ml.MAV_CMD_DO_LAND_START, ml.MAV_CMD_DO_TRIGGER_CONTROL, ml.MAV_CMD_DO_DIGICAM_CONTROL,
    ml.MAV_CMD_DO_MOUNT_CONFIGURE, ml.MAV_CMD_DO_MOUNT_CONTROL,
    ml.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, ml.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    ml.MAV_CMD_IMAGE_START_CAPTURE, ml.MAV_CMD_IMAGE_STOP_CAPTURE,
    ml.MAV_CMD_VIDEO_START_CAPTURE, ml.MAV_CMD_VIDEO_STOP_CAPTURE,
    ml.MAV_CMD_DO_SET_CAM_TRIGG_DIST, ml.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
    ml.MAV_CMD_DO_VTOL_TRANSITION, ml.MAV_CMD_NAV_DELAY, ml.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    ml.MAV_CMD_CONDITION_DELAY, ml.MAV_CMD_CONDITION_DISTANCE, ml.MAV_CMD_DO_SET_ACTUATOR,
    ml.MAV_CMD_DO_WINCH, ml.MAV_CMD_DO_GRIPPER})
"""Commands PX4's ``parse_mavlink_mission_item`` takes in MAV_FRAME_MISSION."""


@dataclass(frozen=True)
class MissionItem:
    """One stored MISSION_ITEM_INT (``x``/``y``: degrees x 1e7 in a global frame)."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION

    @property
    def is_global(self) -> bool:
        return self.frame in _GLOBAL_FRAMES

    def message(self, target_system: int, target_component: int):
        return ml.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4, self.x,
            self.y, self.z, self.mission_type)


@dataclass(frozen=True)
class MissionRules:
    """How one autopilot runs the mission protocol."""

    max_items: dict[int, int]
    """Capacity by mission type; a larger MISSION_COUNT is answered MAV_MISSION_NO_SPACE."""
    retry_s: float
    """A missing item is requested again after this long."""
    timeout_s: float
    """An upload with nothing received for this long is abandoned."""
    timeout_ack: int | None
    """MISSION_ACK sent when an upload is abandoned (``None``: none, a STATUSTEXT)."""
    out_of_sequence_ack: int | None
    """MISSION_ACK answering an item that is not the one requested (``None``: ignored)."""
    other_uploader_ack: int
    """MISSION_ACK to a second client starting an upload during one."""
    home_at_zero: bool
    """The mission's item 0 is home (ArduPilot's AP_Mission): a download always starts with
    it, and an uploaded item 0 is not flown."""


PX4_MISSION_RULES = MissionRules(
    max_items={MISSION: 2000, FENCE: 64, RALLY: 8}, retry_s=0.25, timeout_s=5.0,
    timeout_ack=None, out_of_sequence_ack=None, other_uploader_ack=ml.MAV_MISSION_ERROR,
    home_at_zero=False)
"""PX4 ``src/modules/mavlink/mavlink_mission.cpp`` (``MavlinkMissionManager``): an item with
an unexpected seq is ignored (``/* Item sequence not expected, ignore item */``) and the
expected one requested again after MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT (250 ms); with
nothing received for MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT (5 s) the transfer ends with
the STATUSTEXT "Operation timeout" and no ACK; a MISSION_COUNT from another partner is
MAV_MISSION_ERROR. Capacities: the dataman's mission, fence and safe-point areas (stub
values 2000/64/8)."""

ARDUPILOT_MISSION_RULES = MissionRules(
    max_items={MISSION: 700, FENCE: 84, RALLY: 10}, retry_s=1.0, timeout_s=8.0,
    timeout_ack=ml.MAV_MISSION_OPERATION_CANCELLED,
    out_of_sequence_ack=ml.MAV_MISSION_INVALID_SEQUENCE,
    other_uploader_ack=ml.MAV_MISSION_DENIED, home_at_zero=True)
"""ArduPilot ``libraries/GCS_MAVLink/MissionItemProtocol.cpp``: ``cmd.seq != request_i`` is
MAV_MISSION_INVALID_SEQUENCE (the transfer goes on); a MISSION_COUNT from another system
during an upload is MAV_MISSION_DENIED (the same one restarts it); the request is resent
every 1 s (``wp_recv_timeout_ms``) and after ``upload_timeout_ms`` (8 s) the upload is
abandoned with MAV_MISSION_OPERATION_CANCELLED. AP_Mission keeps home as item 0.
Capacities are stub values of SITL's order (storage-dependent upstream)."""


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list
    next_seq: int = 0
    last_recv_t: float = 0.0
    last_request_t: float = 0.0


class MissionServer:
    """The plans of one vehicle and the transfer in progress.

    Parameters
    ----------
    rules : MissionRules
    home_item : callable
        ``home_item() -> MissionItem``: ArduPilot's item 0 (only with ``rules.home_at_zero``).
    """

    def __init__(self, rules: MissionRules, home_item=None):
        self.rules = rules
        self._home_item = home_item
        self.plans: dict[int, list[MissionItem]] = {t: [] for t in _TYPES}
        self.upload: _Upload | None = None
        self.version = {t: 0 for t in _TYPES}
        """Bumped whenever a plan changes (upload accepted, cleared)."""
        self.texts: list[str] = []
        """STATUSTEXTs the last call asked for (the vehicle sends and rate-limits them)."""

    # what is stored --------------------------------------------------------------------
    def items(self, mission_type: int = MISSION) -> list[MissionItem]:
        """The stored plan as a download returns it (ArduPilot: home first)."""
        plan = self.plans[mission_type]
        if mission_type == MISSION and self.rules.home_at_zero:
            return [self._home_item(), *plan[1:]]
        return list(plan)

    def count(self, mission_type: int) -> int:
        return len(self.items(mission_type))

    # incoming --------------------------------------------------------------------------
    def on_count(self, msg, t: float) -> list:
        self.texts = []
        mtype = msg.mission_type
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype not in _TYPES:
            return [self._ack(partner, ml.MAV_MISSION_UNSUPPORTED, mtype)]
        up = self.upload
        if up is not None:
            if partner != up.partner:
                return [self._ack(partner, self.rules.other_uploader_ack, mtype)]
            if self.rules.out_of_sequence_ack is None and up.next_seq > 0:
                # PX4: a repeated MISSION_COUNT is only taken as "my request was lost"
                self.texts.append("WPM: REJ. CMD: Busy")
                return [self._ack(partner, ml.MAV_MISSION_ERROR, mtype)]
            self.upload = None
        if msg.count > self.rules.max_items[mtype]:
            self.texts.append(f"Only {self.rules.max_items[mtype]} items are supported")
            return [self._ack(partner, ml.MAV_MISSION_NO_SPACE, mtype)]
        if msg.count == 0:
            self._store(mtype, [])
            return [self._ack(partner, ml.MAV_MISSION_ACCEPTED, mtype)]
        self.upload = _Upload(mtype, int(msg.count), partner, [], 0, t, t)
        return [self._request(self.upload)]

    def on_item(self, msg, t: float) -> list:
        self.texts = []
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        up = self.upload
        if up is None:
            self.texts.append("IGN MISSION_ITEM: No transfer")
            return [self._ack(partner, ml.MAV_MISSION_ERROR, msg.mission_type)]
        if partner != up.partner:
            return [self._ack(partner, ml.MAV_MISSION_DENIED, msg.mission_type)]
        if msg.mission_type != up.mission_type:
            return [self._ack(partner, ml.MAV_MISSION_ERROR, msg.mission_type)]
        up.last_recv_t = t
        if msg.seq != up.next_seq:
            if self.rules.out_of_sequence_ack is None:
                return []
            return [self._ack(partner, self.rules.out_of_sequence_ack, up.mission_type)]
        item = MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                           msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z,
                           up.mission_type)
        result = check_item(item)
        if result != ml.MAV_MISSION_ACCEPTED:
            self.upload = None
            self.texts.append("IGN MISSION_ITEM: Invalid item")
            return [self._ack(partner, result, up.mission_type)]
        up.items.append(item)
        up.next_seq += 1
        if up.next_seq < up.count:
            up.last_request_t = t
            return [self._request(up)]
        self.upload = None
        self._store(up.mission_type, up.items)
        return [self._ack(partner, ml.MAV_MISSION_ACCEPTED, up.mission_type)]

    def _reading(self, msg) -> tuple[tuple[int, int], list]:
        """A download request's partner, and the ACK refusing it: an unknown mission type
        (UNSUPPORTED), or an upload in progress (DENIED); no ACK when it may go on."""
        self.texts = []
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type not in _TYPES:
            return partner, [self._ack(partner, ml.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        if self.upload is not None:
            return partner, [self._ack(partner, ml.MAV_MISSION_DENIED, msg.mission_type)]
        return partner, []

    def on_request_list(self, msg, t: float) -> list:
        partner, refused = self._reading(msg)
        if refused:
            return refused
        return [ml.MAVLink_mission_count_message(*partner, self.count(msg.mission_type),
                                                 msg.mission_type)]

    def on_request_int(self, msg, t: float) -> list:
        """Both autopilots answer any stored seq (PX4 also re-sends the previous one);
        beyond the plan: MAV_MISSION_INVALID_SEQUENCE (ArduPilot ``get_item``) or
        MAV_MISSION_ERROR (PX4 ``handle_mission_request_both``)."""
        partner, refused = self._reading(msg)
        if refused:
            return refused
        items = self.items(msg.mission_type)
        if not 0 <= msg.seq < len(items):
            code = (ml.MAV_MISSION_INVALID_SEQUENCE if self.rules.home_at_zero
                    else ml.MAV_MISSION_ERROR)
            return [self._ack(partner, code, msg.mission_type)]
        return [items[msg.seq].message(*partner)]

    def on_clear_all(self, msg, t: float) -> list:
        self.texts = []
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.upload is not None:
            if self.rules.out_of_sequence_ack is None:
                self.texts.append("WPM: IGN CLEAR CMD: Busy")
                return []
            return [self._ack(partner, ml.MAV_MISSION_ERROR, msg.mission_type)]
        types = _TYPES if msg.mission_type == ml.MAV_MISSION_TYPE_ALL else (msg.mission_type,)
        if not all(tp in _TYPES for tp in types):
            return [self._ack(partner, ml.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        for tp in types:
            self._store(tp, [])
        return [self._ack(partner, ml.MAV_MISSION_ACCEPTED, msg.mission_type)]

    def tick(self, t: float) -> list:
        """Retries and the upload timeout at simulated time ``t``."""
        up = self.upload
        self.texts = []
        if up is None:
            return []
        if t - up.last_recv_t > self.rules.timeout_s:
            self.upload = None
            if self.rules.timeout_ack is None:
                self.texts.append("Operation timeout")
                return []
            return [self._ack(up.partner, self.rules.timeout_ack, up.mission_type)]
        if t - up.last_request_t > self.rules.retry_s:
            up.last_request_t = t
            return [self._request(up)]
        return []

    # helpers ---------------------------------------------------------------------------
    def _store(self, mission_type: int, items: list[MissionItem]) -> None:
        self.plans[mission_type] = [replace(it, seq=i) for i, it in enumerate(items)]
        self.version[mission_type] += 1

    @staticmethod
    def _request(up: _Upload):
        return ml.MAVLink_mission_request_int_message(*up.partner, up.next_seq, up.mission_type)

    @staticmethod
    def _ack(partner, result: int, mission_type: int):
        return ml.MAVLink_mission_ack_message(*partner, result, mission_type)


def check_item(item: MissionItem) -> int:
    """The MAV_MISSION_RESULT of storing ``item``, as PX4's ``parse_mavlink_mission_item``
    and ``handle_mission_item_both`` (``mavlink_mission.cpp``) decide: a frame other than a
    global one or MAV_FRAME_MISSION is MAV_MISSION_UNSUPPORTED_FRAME, a command the frame
    does not take MAV_MISSION_UNSUPPORTED, a fence or rally item in a mission, or a fence
    polygon vertex with fewer than 3 vertices, MAV_MISSION_ERROR. (ArduPilot's
    ``AP_Mission::mavlink_int_to_mission_cmd`` answers unknown commands and frames with the
    same two codes; its command table is larger, the stub uses PX4's for both.)"""
    if item.is_global:
        if item.command not in _POSITION_COMMANDS:
            return ml.MAV_MISSION_UNSUPPORTED
    elif item.frame == ml.MAV_FRAME_MISSION:
        if item.command not in _MISSION_FRAME_COMMANDS:
            return ml.MAV_MISSION_UNSUPPORTED
    else:
        return ml.MAV_MISSION_UNSUPPORTED_FRAME
    fence_or_rally = item.command in _FENCE_COMMANDS or item.command == ml.MAV_CMD_NAV_RALLY_POINT
    if item.mission_type == MISSION and fence_or_rally:
        return ml.MAV_MISSION_ERROR
    if item.mission_type == FENCE and item.command in _POLYGON_COMMANDS \
            and int(item.param1 + 0.5) < 3:
        return ml.MAV_MISSION_ERROR
    return ml.MAV_MISSION_ACCEPTED
