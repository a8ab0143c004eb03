"""The barrier's prediction on the wire (StateMsg.plan): round trip, layout, refusals."""

import struct

import pytest

from gfmav.bus.payload import PayloadError, StateMsg, decode, encode


def _msg(**kw):
    base = dict(agent="A1", seq=7, stamp_s=1.25, wall_s=2.0, y=(1.0, 2.0), yhat=(0.5, 0.5),
                vel=(0.1, -0.2), eta=(1.0, 2.0, 3.0, 4.0))
    base.update(kw)
    return StateMsg(**base)


def test_a_plan_round_trips_and_adds_8_plus_16p_bytes():
    plain, planned = _msg(), _msg(plan=(1.75, (3.0, 4.0), (5.0, -6.0)))
    assert len(encode(planned)) == len(encode(plain)) + 8 + 16 * 2
    back = decode(encode(planned))
    assert back.plan == (1.75, (3.0, 4.0), (5.0, -6.0))
    assert decode(encode(plain)).plan is None
    # the plan's three fields at the offsets the docstring gives (after eta)
    raw = encode(planned)
    assert struct.unpack_from("<5d", raw, len(raw) - 40) == (1.75, 3.0, 4.0, 5.0, -6.0)


def test_bad_plans_are_refused_with_a_reason():
    with pytest.raises(PayloadError, match="plan has 1 and 2 values"):
        _msg(plan=(1.0, (3.0,), (5.0, 6.0)))
    with pytest.raises(PayloadError, match="only with vel and eta"):
        StateMsg(agent="A1", seq=1, stamp_s=0, wall_s=0, y=(1.0, 2.0), yhat=(0.0, 0.0),
                 plan=(1.0, (3.0, 4.0), (5.0, 6.0)))
    raw = bytearray(encode(_msg(plan=(1.0, (3.0, 4.0), (5.0, 6.0)))))
    with pytest.raises(PayloadError, match="trailing bytes|truncated"):
        decode(bytes(raw[:-8]))
    with pytest.raises(PayloadError, match="plan_t"):
        _msg(plan=(float("nan"), (3.0, 4.0), (5.0, 6.0)))
