"""The one-line warning an agent's telemetry carries (``gfmav monitor`` shows it beside the
mode): the worst thing wrong, and an altitude slot while one is flown."""

from __future__ import annotations

import time
from types import SimpleNamespace

from gfmav.runtime.publishing import Publishing


def _agent(**kw):
    base = dict(override=None, follow=SimpleNamespace(following=True), _refusal_said={},
                alt_offset_m=0.0)
    return SimpleNamespace(**{**base, **kw})


def test_an_altitude_slot_shows_while_it_is_flown_and_faults_come_first():
    assert Publishing._warning(_agent()) is None
    assert Publishing._warning(_agent(alt_offset_m=-2.5)) == "vertical separation: slot -2.5 m"
    assert Publishing._warning(_agent(alt_offset_m=2.5, _refusal_said={"A2": time.monotonic()})
                               ) == "refusing states of A2"
    assert Publishing._warning(_agent(alt_offset_m=2.5, override="mode LOITER")
                               ).startswith("operator override")
