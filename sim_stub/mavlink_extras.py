"""MAVLink pieces the stub needs that pymavlink's dialect does not provide ready-made.

- :class:`ProtocolVersionMessage`: PROTOCOL_VERSION (id 300). pymavlink 2.4's generated
  dialects (``ardupilotmega``, ``common``, ``minimal``) do not contain it, so it is defined
  here from the message definition (``uint16 version, min_version, max_version;
  uint8[8] spec_version_hash, library_version_hash``; CRC extra 217, computed from that
  definition as the MAVLink generator does). A client whose dialect has it (QGroundControl,
  MAVSDK, the C library) decodes it normally; pymavlink sees ``UNKNOWN_300``.
- :func:`ftp_reply`: the answer of a file server without files to a FILE_TRANSFER_PROTOCOL
  (id 110) request, following https://mavlink.io/en/services/ftp.html (payload header,
  opcodes, error codes) and PX4's ``src/modules/mavlink/mavlink_ftp.cpp``
  (``MavlinkFTP::_process_request``: the reply reuses the request's header with
  ``seq_number + 1``, ``req_opcode`` = the request's opcode, a NAK has ``size = 1`` and the
  error code in ``data[0]``). The reply is addressed to the requesting system and component,
  as ArduPilot's ``libraries/GCS_MAVLink/GCS_FTP.cpp`` sends it (``reply.sysid,
  reply.compid``).
"""

from __future__ import annotations

import struct

from gfmav.mavlink.codec import mavlink2 as ml

__all__ = [
    "MAVLINK_MSG_ID_PROTOCOL_VERSION", "ProtocolVersionMessage", "ftp_reply",
    "FTP_ACK", "FTP_NAK", "FTP_ERR_INVALID_SESSION", "FTP_ERR_UNKNOWN_COMMAND",
    "FTP_ERR_FILE_NOT_FOUND",
]

MAVLINK_MSG_ID_PROTOCOL_VERSION = 300


class ProtocolVersionMessage(ml.MAVLink_message):
    """PROTOCOL_VERSION, laid out as pymavlink lays out its generated messages."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash",
                  "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int,
                 spec_version_hash=(0,) * 8, library_version_hash=(0,) * 8):
        ml.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash,
            *self.library_version_hash), force_mavlink1=force_mavlink1)


# MAVLink FTP (https://mavlink.io/en/services/ftp.html) ----------------------------------------
FTP_NONE = 0
FTP_TERMINATE_SESSION = 1
FTP_RESET_SESSIONS = 2
FTP_LIST_DIRECTORY = 3
FTP_OPEN_FILE_RO = 4
FTP_READ_FILE = 5
FTP_CREATE_FILE = 6
FTP_WRITE_FILE = 7
FTP_REMOVE_FILE = 8
FTP_CREATE_DIRECTORY = 9
FTP_REMOVE_DIRECTORY = 10
FTP_OPEN_FILE_WO = 11
FTP_TRUNCATE_FILE = 12
FTP_RENAME = 13
FTP_CALC_FILE_CRC32 = 14
FTP_BURST_READ_FILE = 15
FTP_ACK = 128
FTP_NAK = 129

FTP_ERR_INVALID_SESSION = 4
"""InvalidSession: session is not currently open."""
FTP_ERR_UNKNOWN_COMMAND = 7
"""UnknownCommand: unknown command / opcode."""
FTP_ERR_FILE_NOT_FOUND = 10
"""FileNotFound: file/directory not found."""

_PATH_OPCODES = frozenset({
    FTP_LIST_DIRECTORY, FTP_OPEN_FILE_RO, FTP_CREATE_FILE, FTP_REMOVE_FILE,
    FTP_CREATE_DIRECTORY, FTP_REMOVE_DIRECTORY, FTP_OPEN_FILE_WO, FTP_TRUNCATE_FILE,
    FTP_RENAME, FTP_CALC_FILE_CRC32,
})
"""Requests that name a path: a server without files answers FileNotFound (so MAVProxy and
QGroundControl fall back to PARAM_REQUEST_LIST for ``@PARAM/param.pck`` at once)."""
_SESSION_OPCODES = frozenset({FTP_TERMINATE_SESSION, FTP_READ_FILE, FTP_WRITE_FILE,
                              FTP_BURST_READ_FILE})
"""Requests on a session: none can be open, so InvalidSession."""

_HEADER = struct.Struct("<HBBBBBBI")
"""seq_number, session, opcode, size, req_opcode, burst_complete, padding, offset."""
PAYLOAD_LEN = 251


def ftp_reply(payload) -> list[int]:
    """The 251-byte payload answering the FTP request ``payload``.

    Every request gets a NAK except two that cannot fail, answered with an ACK of size 0 as
    PX4 does: None (the spec: "ignored, always ACKed"; ``kCmdNone`` sets no error) and
    ResetSessions (``MavlinkFTP::_workReset`` returns ``kErrNone``, here with nothing to
    reset). A path (OpenFileRO of ``@PARAM/param.pck``, ListDirectory, ...) is FileNotFound
    (where PX4, on a real file system, answers FailErrno with ENOENT), a session command
    InvalidSession (``_workRead``/``_workTerminate``: no session open), anything else
    UnknownCommand (the ``default:`` of ``_process_request``).
    """
    raw = bytes(payload)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\0")
    seq, session, opcode, _size, _req, _burst, _pad, offset = _HEADER.unpack_from(raw)
    if opcode in (FTP_NONE, FTP_RESET_SESSIONS):
        reply_opcode, data = FTP_ACK, b""
    elif opcode in _PATH_OPCODES:
        reply_opcode, data = FTP_NAK, bytes([FTP_ERR_FILE_NOT_FOUND])
    elif opcode in _SESSION_OPCODES:
        reply_opcode, data = FTP_NAK, bytes([FTP_ERR_INVALID_SESSION])
    else:
        reply_opcode, data = FTP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND])
    header = _HEADER.pack((seq + 1) & 0xFFFF, session, reply_opcode, len(data), opcode, 0, 0,
                          offset)
    return list((header + data).ljust(PAYLOAD_LEN, b"\0"))
