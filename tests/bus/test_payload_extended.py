import pytest

from gfmav.bus.payload import PayloadError, StateMsg, decode, encode


def test_extended_state_round_trip():
    m = StateMsg("a1", 7, 1.25, 1e9, (1.0, 2.0), (3.0, 4.0), vel=(5.0, -6.0), eta=(1.0, 2.0, 3.0, 4.0))
    b = encode(m)
    assert decode(b) == m
    assert len(b) == len(encode(StateMsg("a1", 7, 1.25, 1e9, (1.0, 2.0), (3.0, 4.0)))) + 16 + 1 + 32


def test_extended_state_truncated_or_half_given_is_refused():
    m = StateMsg("a1", 7, 1.25, 1e9, (1.0, 2.0), (3.0, 4.0), vel=(5.0, -6.0), eta=(1.0, 2.0))
    b = encode(m)
    for cut in range(len(b) - 17, len(b)):
        with pytest.raises(PayloadError):
            decode(b[:cut])
    with pytest.raises(PayloadError):
        StateMsg("a1", 7, 1.25, 1e9, (1.0, 2.0), (3.0, 4.0), vel=(5.0, -6.0))
