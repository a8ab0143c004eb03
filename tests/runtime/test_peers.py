"""A neighbour's state as the core reads it: made once per message for all its readers."""

import numpy as np
import pytest

from gfmav.bus.payload import StateMsg
from gfmav.runtime.agent import _peer_of


def _msg(seq, extended=True):
    return StateMsg(agent="f1", seq=seq, stamp_s=0.02 * seq, wall_s=1.7e9, y=(1.0, 2.0),
                    yhat=(3.0, 4.0), vel=(0.5, -0.5) if extended else None,
                    eta=(1.0, 0.5, 2.0, -0.5) if extended else None)


def test_each_message_becomes_one_read_only_peer_with_its_values():
    m = _msg(1)
    p = _peer_of(m)
    assert _peer_of(m) is p  # the second follower of f1 reads the first one's arrays
    np.testing.assert_array_equal(p.y, m.y)
    np.testing.assert_array_equal(p.vel, m.vel)
    np.testing.assert_array_equal(p.eta, m.eta)
    np.testing.assert_array_equal(p.yhat, m.yhat)
    assert p.stamp_s == m.stamp_s
    with pytest.raises(ValueError):
        p.y[0] = 0.0  # shared: a reader that wrote into it would change the others' view
    # an equal message is another message (another arrival): its own peer
    twin = _msg(1)
    assert _peer_of(twin) is not p
    short = _peer_of(_msg(2, extended=False))
    assert short.vel is None and short.eta is None and short.stamp_s == pytest.approx(0.04)
