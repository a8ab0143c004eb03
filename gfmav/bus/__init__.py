"""The Zenoh bus through which gfmav agents share neighbour state and telemetry.

Modules: :mod:`~gfmav.bus.keys` (key expressions), :mod:`~gfmav.bus.payload` (binary
codec), :mod:`~gfmav.bus.session` (opening a session), :mod:`~gfmav.bus.neighbours`
(state publisher, neighbour table), :mod:`~gfmav.bus.telemetry`,
:mod:`~gfmav.bus.presence` (liveliness) and :mod:`~gfmav.bus.barrier` (start barrier).

Key expressions
---------------
Mission and agent names are key chunks: 1 to 64 ASCII letters, digits, ``_``, ``-``,
``.``, starting with a letter or digit.

======================================  =========================  =================
key expression                          payload                    Zenoh primitive
======================================  =========================  =================
``gfmav/<mission>/<agent>/state``       ``StateMsg`` (kind 1)      put, each step
``gfmav/<mission>/<agent>/telemetry``   ``TelemetryMsg`` (kind 2)  put, a few Hz
``gfmav/<mission>/<agent>/presence``    none                       liveliness token
``gfmav/<mission>/<agent>/ready``       ``ReadyMsg`` (kind 3)      put, until start
======================================  =========================  =================

Subscribers to a whole mission use ``gfmav/<mission>/*/<topic>``.

Payload layout
--------------
Little endian. Every payload starts with a 4-byte header:

======  ====  ==============================================
offset  size  field
======  ====  ==============================================
0       2     magic ``b"GF"`` (``0x47 0x46``)
2       1     version, currently 1
3       1     kind: 1 state, 2 telemetry, 3 ready
======  ====  ==============================================

State (kind 1), ``27 + n + 16 p`` bytes for a name of ``n`` bytes and output dimension
``p``:

=========  =====  ======================================================
offset     size   field
=========  =====  ======================================================
4          4      ``seq``, u32
8          8      ``stamp_s``, f64: mission-clock time the values refer to
16         8      ``wall_s``, f64: unix time of publication
24         1      flags: bit 0 degraded, bit 1 leader (bits 2-4: gfmav.bus.payload.StateMsg)
25         1      ``p``, u8, 1 to 16
26         1      ``n``, u8, 1 to 64
27         n      agent id, ASCII
27+n       8p     ``y``, p × f64: measured output in the mission frame
27+n+8p    8p     ``yhat``, p × f64: ``C_0 η̂`` (a leader repeats ``y``)
=========  =====  ======================================================

Ready (kind 3), ``14 + n`` bytes:

======  ====  ==============================================
offset  size  field
======  ====  ==============================================
4       8     ``start_epoch_s``, f64: proposed start, unix s
12      1     ready, 0 or 1
13      1     ``n``, u8, 1 to 64
14      n     agent id, ASCII
======  ====  ==============================================

Telemetry (kind 2), ``6 + L`` bytes: a u16 ``L`` at offset 4 (at most 8192), then
``L`` bytes of UTF-8 JSON, one object whose keys are exactly the fields of
:class:`~gfmav.bus.payload.TelemetryMsg`.

A payload of the wrong magic, version or kind, truncated or with trailing bytes, with
a non-finite float or an out-of-range field is refused with a
:class:`~gfmav.bus.payload.PayloadError`; receivers count it and carry on.
"""

from gfmav.bus.barrier import BarrierError, StartBarrier
from gfmav.bus.keys import (
    agent_of,
    all_presence_key,
    all_ready_key,
    all_state_key,
    all_telemetry_key,
    presence_key,
    ready_key,
    state_key,
    telemetry_key,
)
from gfmav.bus.neighbours import (
    DEFAULT_MAX_AGE_S,
    Neighbour,
    NeighbourStats,
    NeighbourTable,
    StateFeed,
    StatePublisher,
)
from gfmav.bus.payload import PayloadError, ReadyMsg, StateMsg, TelemetryMsg, decode, encode
from gfmav.bus.presence import PresenceWatcher, declare_presence
from gfmav.bus.session import open_session
from gfmav.bus.telemetry import TelemetryEntry, TelemetryPublisher, TelemetryTable

__all__ = [
    "BarrierError",
    "DEFAULT_MAX_AGE_S",
    "Neighbour",
    "NeighbourStats",
    "NeighbourTable",
    "PayloadError",
    "PresenceWatcher",
    "ReadyMsg",
    "StartBarrier",
    "StateFeed",
    "StateMsg",
    "StatePublisher",
    "TelemetryEntry",
    "TelemetryMsg",
    "TelemetryPublisher",
    "TelemetryTable",
    "agent_of",
    "all_presence_key",
    "all_ready_key",
    "all_state_key",
    "all_telemetry_key",
    "declare_presence",
    "decode",
    "encode",
    "open_session",
    "presence_key",
    "ready_key",
    "state_key",
    "telemetry_key",
]
