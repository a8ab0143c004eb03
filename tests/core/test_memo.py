"""The memo behind the live loop's repeated questions: by identity, per tag, bounded."""

import numpy as np
import pytest

from gfmav.core.memo import IdentityMemo


def test_one_computation_per_object_and_tag_never_for_an_equal_object():
    memo, calls = IdentityMemo(8), []

    def compute(x, tag):
        calls.append((x, tag))
        return len(calls)

    a, b = np.zeros(2), np.zeros(2)  # equal, not the same
    assert memo.get(a, 0.02, lambda: compute("a", 0.02)) == 1
    assert memo.get(a, 0.02, lambda: compute("a", 0.02)) == 1
    assert memo.get(b, 0.02, lambda: compute("b", 0.02)) == 2
    assert memo.get(a, 0.03, lambda: compute("a", 0.03)) == 3
    assert len(calls) == 3


def test_it_forgets_everything_when_full():
    memo = IdentityMemo(4)
    kept = [object() for _ in range(4)]
    for k, o in enumerate(kept):
        assert memo.get(o, None, lambda k=k: k) == k
    assert [memo.get(o, None, lambda: -1) for o in kept] == [0, 1, 2, 3]
    assert memo.get(object(), None, lambda: 9) == 9 and len(memo) == 1  # full: cleared first
    assert [memo.get(o, None, lambda: -1) for o in kept] == [-1] * 4  # computed again
    with pytest.raises(ValueError):
        IdentityMemo(0)
