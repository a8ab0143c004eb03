import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gfmav.core.dynamics import LinearPropagator, foh, zoh

RNG = np.random.default_rng(3)
MATRICES = {
    "observer": np.kron(np.eye(2), [[0, 1], [-2, -3]]),
    "oscillator": np.kron(np.eye(2), [[0, 1], [-1, 0]]),
    "random": RNG.normal(size=(4, 4)),
    "defective": np.array([[0.0, 1.0], [0.0, 0.0]]),  # not diagonalisable: expm fallback
}


@pytest.mark.parametrize("name", sorted(MATRICES))
@pytest.mark.parametrize("t", [1e-7, 0.004, 0.0201, 0.7])
def test_propagator_matches_augmented_exponentials(name, t):
    F = MATRICES[name]
    G = RNG.normal(size=(F.shape[0], 2))
    P = LinearPropagator(F)
    for a, b in zip(zoh(F, G, t), P.zoh(G, t), strict=True):
        np.testing.assert_allclose(b, a, atol=1e-12)
    for a, b in zip(foh(F, G, t), P.foh(G, t), strict=True):
        np.testing.assert_allclose(b, a, atol=1e-12)


@pytest.mark.parametrize("name", ["oscillator", "defective"])
def test_a_remembered_hold_is_the_computed_one_and_cannot_be_changed(name):
    """A live loop asks for its period's hold every tick: the propagator remembers it, per
    input matrix and interval, exactly as a fresh propagator computes it, read-only."""
    F = MATRICES[name]
    G1, G2 = RNG.normal(size=(F.shape[0], 2)), RNG.normal(size=(F.shape[0], 2))
    P = LinearPropagator(F)
    first = P.zoh(G1, 0.02)
    again = P.zoh(G1, 0.02)
    assert again[0] is first[0] and again[1] is first[1]
    for t, G in [(0.02, G1), (0.02, G2), (0.020000000000003, G1), (0.7, G2)]:
        for a, b in zip(LinearPropagator(F).zoh(G, t), P.zoh(G, t), strict=True):
            np.testing.assert_array_equal(b, a)
    with pytest.raises(ValueError):
        first[0][0, 0] = 1.0
    for k in range(200):  # bounded: a wall clock's intervals never repeat
        P.zoh(G1, 0.02 + k * 1e-6)
    assert len(P._zoh) <= 64



@pytest.mark.parametrize("name", ["oscillator", "defective"])
def test_remembered_stacks_and_exponentials_are_the_computed_ones(name):
    """A clock that ticks at its period (lockstep, the offline twin) asks for the same
    stacks of holds and the same exponential every tick: remembered by the exact intervals
    and input matrices, equal to a fresh propagator's, read-only, bounded."""
    F = MATRICES[name]
    Gu, Gy = RNG.normal(size=(F.shape[0], 2)), RNG.normal(size=(F.shape[0], 2))
    P = LinearPropagator(F)
    ts = np.array([0.02, 0.02, 0.013])
    calls = [lambda Q, ts: Q.holds_many(Gu, Gy, ts), lambda Q, ts: Q.holds_many(Gy, Gu, ts),
             lambda Q, ts: Q.zoh_many(Gu, ts), lambda Q, ts: Q.foh_many(Gu, ts),
             lambda Q, ts: Q.foh_many(Gy, ts)]
    for call in calls:
        first = call(P, ts)
        assert all(a is b for a, b in zip(call(P, ts.copy()), first, strict=True))
        with pytest.raises(ValueError):
            first[0][0, 0, 0] = 1.0
        # another interval, by one rounding of the last digit: computed, not remembered
        for t in (ts, np.array([0.02, 0.02, np.nextafter(0.013, 1.0)]), ts[:2]):
            for a, b in zip(call(LinearPropagator(F), t), call(P, t), strict=True):
                np.testing.assert_array_equal(b, a)
    # the stacks are the single holds, one row per interval
    for k, t in enumerate(ts):
        for a, b in zip(P.holds(Gu, Gy, t), P.holds_many(Gu, Gy, ts), strict=True):
            np.testing.assert_allclose(b[k], a, atol=1e-14)
    E = P.expm(0.02)
    assert P.expm(0.02) is E
    np.testing.assert_array_equal(E, LinearPropagator(F).expm(0.02))
    np.testing.assert_allclose(P.expm(0.7), LinearPropagator(F).expm(0.7), atol=0)
    with pytest.raises(ValueError):
        E[0, 0] = 1.0
    for k in range(200):  # a wall clock's intervals never repeat: bounded
        P.zoh_many(Gu, [0.02 + k * 1e-6])
        P.expm(0.02 + k * 1e-6)
    assert len(P._many) <= 64 and len(P._expm) <= 64

def test_foh_is_exact_for_a_linear_input():
    F = MATRICES["random"]
    G = RNG.normal(size=(4, 2))
    w0, w1, x0, t = np.array([1.0, -2.0]), np.array([0.5, 3.0]), RNG.normal(size=4), 0.3
    ref = solve_ivp(lambda s, x: F @ x + G @ (w0 + (w1 - w0) * s / t), (0, t), x0,
                    rtol=1e-12, atol=1e-14).y[:, -1]
    Fd, G0, G1 = foh(F, G, t)
    np.testing.assert_allclose(Fd @ x0 + G0 @ w0 + G1 @ w1, ref, atol=1e-9)
