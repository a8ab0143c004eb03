"""MAVLink 2 message signing without I/O: key files, outgoing time stamps, the incoming check.

The rules are those of the MAVLink guide (mavlink.io ``guide/message_signing``) as the C
library implements them (``mavlink_helpers.h``: ``mavlink_sign_packet``,
``mavlink_signature_check``), which is what ArduPilot and PX4 run:

- a signed frame carries ``link_id`` (1 byte), a 48-bit time stamp in 10 µs units since
  2015-01-01 00:00 UTC and the first 6 bytes of ``sha256(key + frame + link_id + stamp)``;
- a sender's stamps grow by at least one per frame; here they also follow the wall clock
  (:meth:`Signing.next_timestamp`), and never go back when the clock does;
- the receiver checks the signature first, then the stamp per stream ``(link_id, system id,
  component id)``: a known stream must send a stamp greater than its last one (a replayed
  frame is refused), a new stream one no more than a minute behind the receiver's own
  stamp, and at most :data:`MAX_STREAMS` streams are tracked; an accepted stamp that is
  ahead of the receiver's own moves it forward.

pymavlink's own ``check_signature`` records a stream's stamp *before* it checks the
signature, so one forged frame with a far-future stamp would lock the real sender out; this
module checks in the C library's order instead and uses pymavlink only to write signatures.

Key files hold the 32-byte secret as 64 hexadecimal digits (whitespace ignored) and must not
be readable by group or others (``chmod 600``), as ssh demands of private keys.
``python -m gfmav.mavlink.signing new FILE`` writes a fresh one.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Collection
from pathlib import Path

from gfmav.errors import ConfigError

__all__ = [
    "KEY_LEN", "MAVLINK_EPOCH_UNIX_S", "MAX_STREAMS", "NEW_STREAM_WINDOW", "REJECTS",
    "Signing", "signing_timestamp", "load_key", "write_key", "parse_key", "frame_signature",
]

KEY_LEN = 32
MAVLINK_EPOCH_UNIX_S = 1420070400
"""2015-01-01 00:00 UTC in unix seconds: the origin of signing time stamps."""
NEW_STREAM_WINDOW = 60 * 100_000
"""A new stream's first stamp may be this far (10 µs units: one minute) behind ours."""
MAX_STREAMS = 16
"""``MAVLINK_MAX_SIGNING_STREAMS`` of the C library."""
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13

REJECTS = ("unsigned", "bad_signature", "replayed", "stale_stream", "too_many_streams")
"""Why :meth:`Signing.check` refuses a frame."""


def signing_timestamp(unix_s: float) -> int:
    """A signing time stamp (10 µs units since 2015-01-01 UTC) of a unix time."""
    return max(0, int((unix_s - MAVLINK_EPOCH_UNIX_S) * 100_000))


def parse_key(text: str, origin: str = "key") -> bytes:
    """The 32-byte key written as 64 hexadecimal digits; :class:`ConfigError` naming ``origin``."""
    digits = "".join(text.split())
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise ConfigError(f"{origin}: expected {2 * KEY_LEN} hexadecimal digits") from None
    if len(key) != KEY_LEN:
        raise ConfigError(f"{origin}: expected {2 * KEY_LEN} hexadecimal digits, "
                          f"got {len(digits)}")
    return key


def load_key(path: str | os.PathLike) -> bytes:
    """Read a key file; refuse one that group or others may read (one-line :class:`ConfigError`)."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ConfigError(f"MAVLink key file {p} is accessible by others (mode "
                              f"{stat.S_IMODE(mode):04o}); run chmod 600 {p}")
        text = p.read_text(encoding="ascii")
    except OSError as e:
        raise ConfigError(f"MAVLink key file {p}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"MAVLink key file {p}: expected {2 * KEY_LEN} hexadecimal "
                          f"digits") from None
    return parse_key(text, f"MAVLink key file {p}")


def write_key(path: str | os.PathLike, key: bytes | None = None) -> bytes:
    """Create a key file (mode 0600; never overwrites) with ``key`` or a fresh random one."""
    key = secrets.token_bytes(KEY_LEN) if key is None else bytes(key)
    if len(key) != KEY_LEN:
        raise ConfigError(f"a MAVLink key has {KEY_LEN} bytes, got {len(key)}")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise ConfigError(f"MAVLink key file {path}: {e.strerror or e}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    return key


def frame_signature(key: bytes, frame_without_signature: bytes, link_id: int, stamp: int) -> bytes:
    """The 13-byte signature block of a frame (header, payload, CRC)."""
    block = struct.pack("<BQ", link_id, stamp)[:7]
    return block + hashlib.sha256(key + frame_without_signature + block).digest()[:6]


class Signing:
    """One endpoint's signing state: its key, link id, own stamp and the streams it heard.

    Parameters
    ----------
    key : bytes
        The 32-byte secret.
    link_id : int
        Written into every frame this endpoint signs (the MAVLink channel, 0..255).
    accept_unsigned : collection of int
        Message ids accepted unsigned or wrongly signed (ArduPilot: RADIO_STATUS, RADIO).
    clock : callable
        Unix time, s (injected for tests).
    initial_timestamp : int, optional
        Own stamp to start from (default: the clock's).
    """

    def __init__(self, key: bytes, *, link_id: int = 0, accept_unsigned: Collection[int] = (),
                 clock: Callable[[], float] = time.time, initial_timestamp: int | None = None):
        if len(key) != KEY_LEN:
            raise ValueError(f"a MAVLink key has {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id must be 0..255, got {link_id}")
        self.key = bytes(key)
        self.link_id = link_id
        self.accept_unsigned = frozenset(accept_unsigned)
        self.clock = clock
        self.timestamp = (signing_timestamp(clock()) if initial_timestamp is None
                          else int(initial_timestamp))
        """The last stamp used or accepted (10 µs units since 2015)."""
        self.streams: dict[tuple[int, int, int], int] = {}
        """Last accepted stamp per ``(link_id, system id, component id)``."""
        self.counts: Counter[str] = Counter()
        """``signed`` (accepted), ``unsigned_accepted`` and each of :data:`REJECTS`."""

    def next_timestamp(self) -> int:
        """The stamp of the next outgoing frame: the clock's, at least one more than the last."""
        self.timestamp = max(self.timestamp + 1, signing_timestamp(self.clock()))
        return self.timestamp

    def check(self, frame: bytes, msg_id: int) -> str | None:
        """``None`` when the frame may be used, else the reason it is refused (:data:`REJECTS`).

        ``frame`` is one whole MAVLink frame as received (a MAVLink 1 frame is unsigned).
        """
        signed = len(frame) > 2 and frame[0] == 0xFD and frame[2] & IFLAG_SIGNED \
            and len(frame) >= 12 + SIGNATURE_LEN
        reason = self._verify(frame) if signed else "unsigned"
        if reason is None:
            self.counts["signed"] += 1
            return None
        if msg_id in self.accept_unsigned:
            self.counts["unsigned_accepted"] += 1
            return None
        self.counts[reason] += 1
        return reason

    def _verify(self, frame: bytes) -> str | None:
        body, sig = frame[:-SIGNATURE_LEN], frame[-SIGNATURE_LEN:]
        link_id = sig[0]
        stamp = int.from_bytes(sig[1:7], "little")
        if frame_signature(self.key, body, link_id, stamp) != sig:
            return "bad_signature"
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is None:
            if len(self.streams) >= MAX_STREAMS:
                return "too_many_streams"
            if stamp + NEW_STREAM_WINDOW < self.timestamp:
                return "stale_stream"
        elif stamp <= last:
            return "replayed"
        self.streams[stream] = stamp
        self.timestamp = max(self.timestamp, stamp)
        return None

    @property
    def rejected(self) -> int:
        """Frames refused so far."""
        return sum(self.counts[r] for r in REJECTS)


def _main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] != "new":
        print("usage: python -m gfmav.mavlink.signing new FILE   (writes a 32-byte key, mode 0600)",
              file=sys.stderr)
        return 2
    try:
        write_key(argv[1])
    except ConfigError as e:
        print(f"gfmav: error: {e}", file=sys.stderr)
        return 1
    print(f"wrote a new MAVLink signing key to {argv[1]} (mode 0600)")
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
