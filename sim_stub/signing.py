"""MAVLink 2 signing of a stub vehicle, as ArduPilot and PX4 do it.

ArduPilot ``libraries/GCS_MAVLink/GCS_Signing.cpp`` (``handle_setup_signing``,
``load_signing_key``, ``accept_unsigned_callback``) and PX4
``src/modules/mavlink/mavlink_sign_control.cpp`` (``check_for_signing``,
``accept_unsigned``), with the checks of the C library's ``mavlink_signature_check``
(:mod:`gfmav.mavlink.signing`):

- one key, one own time stamp and one table of incoming streams for the whole vehicle,
  shared by all its links (ArduPilot's ``signing`` and ``signing_streams`` are static);
- SETUP_SIGNING addressed to the vehicle sets the key and activates it at once; with a key
  in force the message itself must be signed, since unsigned frames are dropped before any
  handler sees them. A key of 32 zero bytes with ``initial_timestamp`` 0 turns signing off;
- after SETUP_SIGNING ArduPilot's own stamp starts one minute past ``initial_timestamp``
  (against a replay of frames sent before a reboot), PX4's at it; the wall clock moves it
  on, as ArduPilot's GPS time does (``update_signing_timestamp``);
- unsigned or wrongly signed frames are accepted only for RADIO_STATUS and RADIO on
  ArduPilot, RADIO_STATUS, ADSB_VEHICLE and COLLISION on PX4.

Not modelled: ArduPilot accepts everything unsigned on its channel 0 (USB, taken as secure),
and PX4 only enforces a key with ``MAV_SIGN_CFG`` 1 (not on USB) or 2 (always); its default
0 signs but accepts unsigned messages. The stub has no USB link and enforces the key on every
link, as PX4 with ``MAV_SIGN_CFG`` 2.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from gfmav.mavlink.codec import Codec, mavlink2
from gfmav.mavlink.signing import Signing

__all__ = ["VehicleSigning", "SigningRules", "ARDUPILOT_RULES", "PX4_RULES", "rules_for"]


@dataclass(frozen=True)
class SigningRules:
    """What an autopilot accepts unsigned, and where a SETUP_SIGNING key's stamps start."""

    accept_unsigned: frozenset[int]
    """Message ids taken unsigned (or wrongly signed) although a key is set."""
    setup_lead: int
    """Added to SETUP_SIGNING's ``initial_timestamp`` (10 µs units)."""


ARDUPILOT_RULES = SigningRules(
    frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, mavlink2.MAVLINK_MSG_ID_RADIO}),
    setup_lead=60 * 100_000)
"""``accept_list`` and ``load_signing_key`` (a minute past the stored stamp)."""
PX4_RULES = SigningRules(
    frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
               mavlink2.MAVLINK_MSG_ID_COLLISION}),
    setup_lead=0)
"""``unsigned_messages`` and ``check_for_signing`` (the stamp as given)."""


def rules_for(flavour_name: str) -> SigningRules:
    """The signing rules of a stub flavour (``ardupilot``; ``px4`` and ``stub``: PX4's)."""
    return ARDUPILOT_RULES if flavour_name == "ardupilot" else PX4_RULES


class VehicleSigning:
    """The signing state of one stub vehicle, applied to the codec of each of its links.

    Parameters
    ----------
    key : bytes, optional
        Signing from the start (``--mavlink-key``); None: off until SETUP_SIGNING.
    rules : SigningRules
        The autopilot's (:func:`rules_for`).
    clock : callable
        Unix time, s.
    """

    def __init__(self, key: bytes | None = None, rules: SigningRules = ARDUPILOT_RULES,
                 clock: Callable[[], float] = time.time):
        self.rules = rules
        self.clock = clock
        self._codecs: list[Codec] = []
        self.signing: Signing | None = None
        """The state in force (key, stamps, ``counts`` by reason), or None: signing off."""
        self.setups = 0
        """SETUP_SIGNING messages applied."""
        if key is not None:
            self._set(Signing(key, accept_unsigned=rules.accept_unsigned, clock=clock))

    def attach(self, codec: Codec) -> None:
        """Make a link's codec sign and check with this vehicle's key."""
        self._codecs.append(codec)
        codec.signing = self.signing

    def handle(self, msg, system_id: int) -> bool:
        """Act on SETUP_SIGNING addressed to ``system_id``; False for any other message."""
        if msg.get_msgId() != mavlink2.MAVLINK_MSG_ID_SETUP_SIGNING:
            return False
        if msg.target_system not in (0, system_id):
            return True
        key = bytes(msg.secret_key)
        if msg.initial_timestamp == 0 and not any(key):
            self._set(None)
        else:
            self._set(Signing(key, accept_unsigned=self.rules.accept_unsigned, clock=self.clock,
                              initial_timestamp=msg.initial_timestamp + self.rules.setup_lead))
        self.setups += 1
        return True

    def _set(self, signing: Signing | None) -> None:
        if self.signing is not None and signing is not None:
            signing.counts.update(self.signing.counts)  # the counts go on across keys
        self.signing = signing
        for codec in self._codecs:
            codec.signing = signing
