"""sim_stub: MAVLink stub vehicles that fly a vehicle profile's linear model.

A stub is what a MAVLink client (pymavlink, MAVSDK, MAVProxy, QGroundControl, the gfmav
runtime) takes for an autopilot: HEARTBEAT, arming, modes, takeoff and landing, setpoints
under the autopilot's OFFBOARD/GUIDED rules with their failsafes, parameters, telemetry.
Underneath, the horizontal motion is the profile's ``x' = A x + B u`` integrated exactly
(SPEC §4). Many stubs share one process and one asyncio loop.

Starting
--------
::

    python -m sim_stub --profile vehicles/multirotor_velocity.toml --instance 0
    python -m sim_stub --profile vehicles/multirotor_velocity.toml --count 20   # instances 0-19
    gfmav stub [MISSION]          # one stub per agent, leaders then followers

Each prints the line ``stub 'NAME' sysid S (FLAVOUR): listening on udp H:L, streaming to
H:R``. Options: ``--base-port``, ``--host`` (where the stream goes), ``--bind`` (default
127.0.0.1; 0.0.0.0 to serve another machine), ``--sysid``, ``--speedup K``, ``--lockstep``
(``--control-hz HZ``), ``--home LAT,LON,ALT``, ``--x0 ...``, ``--boot-delay S``, ``--rate-hz``,
``--duration S``, ``--mavlink-key FILE`` (signing, below), ``--gcs-port``/``--gcs-local-base``/
``--no-gcs-link`` and ``--tcp-base-port``/``--no-tcp`` (the swarm's other ports, below).

Fleets
------
``--count N`` runs the vehicles as one :class:`sim_stub.fleet.Fleet`: while a vehicle flies a
velocity setpoint in its external mode, or sits disarmed on the ground, it is a row of numpy
arrays (physics, altitude, the 50 Hz streams and GPS_RAW_INT encoded for all rows at once,
velocity setpoints parsed and applied in batches); everything else is done by the vehicle
itself, after the fleet writes the row back. The frames are the same either way
(``tests/stub/test_stub_fleet.py``). ``StubServer(fleet=True)`` does the same in Python.

Ports
-----
=========================  ==========================  ===================  =========
profile ``autopilot``      stream goes to (remote R)   stub listens (L)      system id
=========================  ==========================  ===================  =========
``px4``, ``stub``          127.0.0.1:14540+i           14580+i              i+1
``ardupilot``              127.0.0.1:14550+10*i        14555+10*i           i+1
=========================  ==========================  ===================  =========

The PX4 row is PX4's multi-vehicle SITL (instance ``i`` streams to 14540+i from port
14580+i, ``MAV_SYS_ID = i+1``). The ArduPilot row is ``sim_vehicle.py -I i`` with MAVProxy
(``--out 127.0.0.1:14550+10*i``); ArduPilot gives every instance system id 1 unless
``--auto-sysid`` or ``SYSID_THISMAV`` says otherwise, the stub uses i+1 so that several
fit on one network. Replies go to whoever sent a command (and to R); a client that sends to L
first (``udpout:127.0.0.1:14580``) also gets the stream, as with PX4. ``--base-port``
moves R (and L with it).

``python -m sim_stub`` with the standard layout also serves the other ports of a SITL swarm
(:mod:`sim_stub.ports`, from PX4's ``px4-rc.mavlink`` and ArduPilot's ``SITL_cmdline.cpp``):
a PX4/stub instance from 10 on streams to 14549 (shared, as PX4 SITL); a PX4/stub vehicle
has a GCS link on udp 18570+i streaming to 14550 (QGroundControl), off with
``--no-gcs-link``; an ArduPilot vehicle serves MAVLink on tcp 5760+10*i (SITL's SERIAL0,
``tcp:127.0.0.1:5760``), off with ``--no-tcp``. With ``--base-port`` (a private layout, as in
tests) only the extra ports named by ``--gcs-port``/``--tcp-base-port`` are served; in Python
(``add_vehicle``) they are off unless asked for, and ``gfmav stub`` serves them with
``--gcs-port``/``--tcp-base-port`` (each PX4 vehicle keeps its own stream port there, since
every agent binds one).

Signing
-------
``--mavlink-key FILE`` (32 bytes as 64 hex digits, mode 0600; ``python -m
gfmav.mavlink.signing new FILE`` writes one), or a SETUP_SIGNING sent to the vehicle, turns on
MAVLink 2 signing as ArduPilot does it (:mod:`sim_stub.signing`): everything the stub sends
is signed, and unsigned, wrongly signed or replayed frames are dropped before the vehicle sees
them (``Counters.rx_signing_rejected``), except RADIO_STATUS and RADIO. ``gfmav agent
--mavlink-key FILE`` and ``gfmav run --mavlink-key FILE`` sign on the controller's side.

Clients
-------
- pymavlink: ``mavutil.mavlink_connection("udpin:0.0.0.0:14540")``, then
  ``wait_heartbeat()``; modes with ``set_mode("OFFBOARD")`` (PX4) or ``set_mode("GUIDED")``.
- MAVSDK (native binding, ``mavsdk>=4``): ``await mavsdk.add_any_connection(
  "udpin://0.0.0.0:14540")``, ``await mavsdk.first_autopilot(10)``, then the ``action``,
  ``telemetry``, ``offboard`` plugins as with PX4.
- MAVProxy: ``mavproxy.py --master udpin:0.0.0.0:14540`` (ArduPilot layout:
  ``--master udpin:0.0.0.0:14550``); QGroundControl listens on 14550 by default, so start
  the stub with ``--base-port 14550`` or add a UDP link on 14540 in QGC's comm links.
- Replacing a stub by real SITL needs no client change: PX4 ``make px4_sitl`` (or
  ``Tools/simulation/gazebo-classic/sitl_multiple_run.sh -n N``) streams to 14540+i;
  ArduPilot ``sim_vehicle.py -v ArduCopter -I i`` (MAVProxy) to 14550+10*i. Set
  ``SYSID_THISMAV`` on ArduPilot when several vehicles share a network.

Flavours
--------
``px4`` (PX4 v1.14-like), ``stub`` (the same rules and protocol; HEARTBEAT says PX4 so
that clients drive it as PX4), ``ardupilot`` (Copter 4.5 or Rover by the profile's
``frame``). Mode numbers come from :mod:`gfmav.mavlink.modes`.

- PX4: boots in POSCTL; simulated modes POSCTL and AUTO.LOITER (hold), OFFBOARD,
  AUTO.TAKEOFF, AUTO.LAND; others are refused with COMMAND_ACK DENIED and a STATUSTEXT.
  OFFBOARD (by DO_SET_MODE or arming in it) needs a setpoint received within COM_OF_LOSS_T
  (1 s), as PX4's commander ``offboardCheck.cpp``: one setpoint then ``offboard.start()``
  works. Armed in OFFBOARD, no setpoint for COM_OF_LOSS_T switches to the COM_OBL_RC_ACT
  mode (stub default 5 = Hold; 4 = Land, 0 = Position) and sends a STATUSTEXT.
  NAV_TAKEOFF climbs to ``param7`` (AMSL) or MIS_TAKEOFF_ALT (2.5 m) when NaN, then holds;
  a multirotor disarms itself 10 s after arming without takeoff (COM_DISARM_PRFLT) and 2 s
  after landing (COM_DISARM_LAND). On disarming it returns to the last mode asked for that
  allows arming and is not a takeoff (commander ``UserModeIntention``: AUTO.LOITER after a
  takeoff), so the next sortie arms at once. Streams run from start (GPS_RAW_INT at 8 Hz,
  the simulated receiver's rate); PROTOCOL_VERSION is answered (MAVLink 2).
- ArduPilot Copter: boots in STABILIZE; GUIDED, LOITER, LAND, BRAKE (and STABILIZE,
  held) simulated. Only HEARTBEAT is sent until a client asks (SET_MESSAGE_INTERVAL or
  REQUEST_DATA_STREAM). Setpoints are taken in GUIDED only; velocity, acceleration or
  attitude setpoints that stop for GUID_TIMEOUT (3 s) make it stop and hold, still in
  GUIDED. NAV_TAKEOFF needs GUIDED and arming, ``param7`` metres above home. Armed and not
  taken off within DISARM_DELAY (10 s) it disarms itself; it disarms on touchdown in LAND.
  REQUEST_DATA_STREAM sets a stream group's rate (EXTENDED_STATUS: SYS_STATUS, GPS_RAW_INT,
  EXTENDED_SYS_STATE; POSITION; EXTRA1), which SET_MESSAGE_INTERVAL 0 restores (SR defaults
  0: not streamed); SYS_STATUS has the geofence present and healthy, not enabled.
- ArduPilot Rover: boots in MANUAL (stopped); HOLD, LOITER, GUIDED simulated; no takeoff
  or landing; GUIDED timeout as Copter.
- All: arming refused during ``boot_delay_s`` with the reason as STATUSTEXT; disarming
  refused in the air unless forced (``param2 = 21196``); every COMMAND_LONG/COMMAND_INT
  addressed to the stub gets a COMMAND_ACK (unknown commands: UNSUPPORTED); REQUEST_MESSAGE,
  SET/GET_MESSAGE_INTERVAL (interval -1 stops a stream, 0 restores its default, both as
  each autopilot does), AUTOPILOT_VERSION, HOME_POSITION, TIMESYNC replies,
  PARAM_REQUEST_LIST/READ/SET for the flavour's few parameters (PX4 bytewise, ArduPilot
  C-cast encoding), MISSION_COUNT 0 for a mission download, and an immediate NAK to every
  MAVLink FTP request (FileNotFound for a path, InvalidSession, UnknownCommand; ACK for
  None and ResetSessions, which cannot fail), so that MAVProxy and QGroundControl fall back
  to PARAM_REQUEST_LIST at once (:mod:`sim_stub.mavlink_extras`).

Setpoints and the tracker
-------------------------
SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED, position/velocity/acceleration by
``type_mask``) and SET_ATTITUDE_TARGET (quaternion; ``tilt_n = -pitch``, ``tilt_e =
roll``; thrust ignored, altitude held). When a setpoint carries the field named by the
profile's input and no position, that field is ``u``. Otherwise (position setpoints,
velocity on an acceleration profile, ...) a tracker inverts the model's output dynamics:
``a = a_ff + kv (v_ff + kp (p_sp - y) - y')`` and ``u`` solves ``C A^2 x + C A B u = a``
(``C B = 0``) or ``C A x + C B u = v_ref`` (``C B`` invertible), with the profile's
``tracker_kp``/``tracker_kv``; see :mod:`sim_stub.vehicle`. Holding, takeoff and landing
use the same tracker on a fixed point. Values beyond the profile's limits are clamped,
counted and reported (STATUSTEXT at most every 2 s); NaN/inf setpoints, other frames,
force setpoints and rate-only attitude targets are refused and counted. The altitude
follows its target with a first-order lag ``alt_tau_s``, limited to ``climb_m_s``.

Frames: LOCAL_POSITION_NED is relative to the vehicle's own home (where it was switched
on), GLOBAL_POSITION_INT is absolute: mission origin + mission-frame position, converted
by :mod:`gfmav.mavlink.geo` (which the runtime uses to convert back).

Bad input (garbage, truncated or CRC-broken frames, unknown ids, other system ids, NaN,
absurd modes) is dropped or refused and counted in ``StubVehicle.counters``; it never
stops the stub or corrupts its state.

Time and tests
--------------
Time is a :class:`sim_stub.clock.Clock`. ``--speedup K`` runs K times real time; the
physics step stays fixed (100 Hz simulated), telemetry rates are in simulated time. In
Python, ``StubVehicle.advance(dt)`` steps the pure model; ``StubServer(clock=ManualClock())``
with ``server.step(n)`` (or :class:`sim_stub.server.StubThread`) runs real UDP endpoints in
lockstep. Fault injection: :class:`sim_stub.faults.LossyLink` wraps an endpoint (loss,
delay, jitter, duplication) without touching the transport.

Lockstep with the controllers (``gfmav stub MISSION --lockstep``, the mission's rate; or
``--lockstep --control-hz HZ``): simulated time advances ``--speedup`` times real time at
most, and not past ``stamp + 1/HZ`` of any armed vehicle in OFFBOARD/GUIDED whose latest
setpoint carried a stamp (its ``time_boot_ms`` within 1 s of the vehicle's clock; a
controller on the vehicle's clock stamps each command with the sample time it was computed
for). A busy machine then slows simulated time instead of flying vehicles on old commands.
A controller that sends no newer stamp for ``gate_timeout_s`` (5 s, longer than a stalled
host: the world waits for a stopped agent as for a slow tick) is released (a line
on the stub's output, ``Counters.lockstep_releases``) until it stamps again; a stamp older
than the one in force is not applied (``Counters.setpoints_stale``), one whose interval is
over is applied but holds nothing, and a new OFFBOARD/GUIDED engagement forgets the old
stamps. Unstamped setpoints never hold the clock. ``--control-hz`` must be the controller's
rate (``gfmav stub MISSION --lockstep`` takes the mission's). A vehicle the clock waits for
sends its LOCAL_POSITION_NED at the gate's time when its stream has none there (a 40 Hz
ArduPilot stream is 25 ms, not a whole number of 10 ms physics steps): a controller ticks on
the sample at its tick time, and the clock waits for that tick's command.

Modules: :mod:`sim_stub.vehicle` (pure), :mod:`sim_stub.flavours` (autopilot strategies:
:mod:`sim_stub.flavour_base`, :mod:`sim_stub.flavour_px4`, :mod:`sim_stub.flavour_ardupilot`),
:mod:`sim_stub.mavlink_extras` (PROTOCOL_VERSION, MAVLink FTP replies), :mod:`sim_stub.server`
(the clock; the asyncio UDP and TCP links in :mod:`sim_stub.endpoints`, the thread host in
:mod:`sim_stub.stub_thread`), :mod:`sim_stub.fleet` (array rows; their messaging in
:mod:`sim_stub.fleet_messaging`, :mod:`sim_stub.fleet_frames`), :mod:`sim_stub.ports` (SITL
swarm port rules), :mod:`sim_stub.signing` (MAVLink 2 signing), :mod:`sim_stub.faults`,
:mod:`sim_stub.clock`, :mod:`sim_stub.cli`.
"""

__all__ = ["StubVehicle", "StubServer", "StubThread", "ManualClock", "RealTimeClock"]


def __getattr__(name):
    # Lazy, so that ``import sim_stub`` does no work (and ``sim_stub.vehicle`` stays the
    # only thing a pure user imports).
    if name == "StubVehicle":
        from sim_stub.vehicle import StubVehicle
        return StubVehicle
    if name in ("StubServer", "StubThread"):
        from sim_stub import server
        return getattr(server, name)
    if name in ("ManualClock", "RealTimeClock"):
        from sim_stub import clock
        return getattr(clock, name)
    raise AttributeError(f"module 'sim_stub' has no attribute {name!r}")
