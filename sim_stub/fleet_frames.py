"""MAVLink 2 frames of many vehicles at once, for the rows of a :class:`sim_stub.fleet.Fleet`.

Holds MAVLink's X.25 checksum over many rows (:func:`x25_crc`), the row-wise encoder of one
message type (:class:`FrameEncoder`: a numpy record array of payloads in, unsigned frames
out, as :meth:`gfmav.mavlink.codec.Codec.encode` makes them) and the encoders of the streams
a fleet sends row-wise (:data:`VECTOR_STREAMS`).

May import numpy and :mod:`gfmav.mavlink`; nothing of :mod:`sim_stub` (the fleet modules
import this one).
"""

from __future__ import annotations

import numpy as np

from gfmav.mavlink.codec import mavlink2 as ml

__all__ = ["FrameEncoder", "VECTOR_STREAMS", "x25_crc"]

_LPN = ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_GPI = ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ATT = ml.MAVLINK_MSG_ID_ATTITUDE
_GPS = ml.MAVLINK_MSG_ID_GPS_RAW_INT
VECTOR_STREAMS = (_LPN, _GPI, _ATT, _GPS)
"""The streams a fleet encodes row-wise (the others stay the vehicle's)."""


def _crc_tables() -> tuple[np.ndarray, np.ndarray]:
    table = np.zeros(256, dtype=np.uint16)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table[i] = c
    # two bytes at once: for a 16-bit register the state after bytes b0, b1 depends only on
    # crc ^ (b0 | b1 << 8), so one lookup in a 65,536-entry table does both
    w = np.arange(65536, dtype=np.uint32)
    c1 = (w >> 8) ^ table[w & 0xFF]
    wide = ((c1 >> 8) ^ table[c1 & 0xFF]).astype(np.uint16)
    return table, wide


_CRC_TABLE, _CRC_TABLE2 = _crc_tables()
"""CRC-16/MCRF4XX (MAVLink's X.25 checksum: reflected 0x1021, initial 0xFFFF), by byte and
by pair of bytes."""


def x25_crc(rows: np.ndarray, lengths: np.ndarray | None = None,
            extra: int | None = None) -> np.ndarray:
    """MAVLink's checksum of every row of ``rows`` (uint8, shape ``(R, L)``), over its first
    ``lengths[r]`` bytes (default all), then ``extra`` (the message's CRC_EXTRA). Rows of one
    length are done together, two bytes per table lookup."""
    n = rows.shape[0]
    crc = np.full(n, 0xFFFF, dtype=np.uint16)
    if lengths is None:
        groups = [(rows.shape[1], slice(None))]
    else:
        lengths = np.asarray(lengths)
        groups = [(int(k), lengths == k) for k in np.unique(lengths)]
    for length, sel in groups:
        data = rows[sel, :length]
        c = np.full(data.shape[0], 0xFFFF, dtype=np.uint16)
        pairs = length // 2
        if pairs:
            words = np.ascontiguousarray(data[:, :2 * pairs]).view("<u2")
            for j in range(pairs):
                c = _CRC_TABLE2[c ^ words[:, j]]
        if length % 2:
            c = (c >> 8) ^ _CRC_TABLE[(c ^ data[:, -1]) & 0xFF]
        crc[sel] = c
    if extra is not None:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ np.uint16(extra)) & 0xFF]
    return crc


class FrameEncoder:
    """Unsigned MAVLink 2 frames of one message type, many at once.

    ``encode(fields, seq, sysid, compid)`` packs row ``r`` of every field array into the
    message's payload (wire order and types of pymavlink's dialect), trims trailing zero
    bytes (MAVLink 2, keeping one), frames it with ``seq[r]`` and the ids and appends the
    checksum: what :meth:`gfmav.mavlink.codec.Codec.encode` makes of the same message.
    Returns ``(frames, lengths)``: frame ``r`` is ``frames[r, :lengths[r]]``.
    """

    def __init__(self, cls):
        self.msg_id = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        codes = cls.unpacker.format.lstrip("<")
        if len(codes) != len(cls.ordered_fieldnames):
            raise ValueError(f"{cls.msgname}: array fields are not supported")
        self.dtype = np.dtype([(name, "<" + code) for name, code
                               in zip(cls.ordered_fieldnames, codes, strict=True)])
        self.size = self.dtype.itemsize

    def encode(self, fields: dict, seq: np.ndarray, sysid: np.ndarray,
               compid: int = 1) -> tuple[np.ndarray, np.ndarray]:
        n = len(seq)
        payload = np.zeros(n, dtype=self.dtype)
        for name, value in fields.items():
            payload[name] = value
        body = payload.view(np.uint8).reshape(n, self.size)
        nonzero = body != 0
        plen = np.where(nonzero.any(axis=1), self.size - np.argmax(nonzero[:, ::-1], axis=1), 1)
        frames = np.zeros((n, 12 + self.size), dtype=np.uint8)
        frames[:, 0] = 0xFD
        frames[:, 1] = plen
        frames[:, 4] = seq
        frames[:, 5] = sysid
        frames[:, 6] = compid
        frames[:, 7] = self.msg_id & 0xFF
        frames[:, 8] = (self.msg_id >> 8) & 0xFF
        frames[:, 9] = self.msg_id >> 16
        frames[:, 10:10 + self.size] = body
        crc = x25_crc(frames[:, 1:10 + self.size], 9 + plen, self.crc_extra)
        rows = np.arange(n)
        frames[rows, 10 + plen] = crc & 0xFF
        frames[rows, 11 + plen] = crc >> 8
        return frames, 12 + plen


_ENCODERS = {_LPN: FrameEncoder(ml.MAVLink_local_position_ned_message),
             _GPI: FrameEncoder(ml.MAVLink_global_position_int_message),
             _ATT: FrameEncoder(ml.MAVLink_attitude_message),
             _GPS: FrameEncoder(ml.MAVLink_gps_raw_int_message)}
