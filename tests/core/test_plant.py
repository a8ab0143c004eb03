"""The inner loop the twin, the stub and the barrier fly (gfmav.core.plant): exact where the
model is linear, the acceleration bound and the delay as their definitions say."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gfmav.core.dynamics import LinearModel
from gfmav.core.plant import AccelShaper, InnerLoop

TAU, K = 0.275, 0.998


def velocity_model(tau=TAU, k=K) -> LinearModel:
    blk_A, blk_B = np.array([[0, 1], [0, -1 / tau]]), np.array([[0], [k / tau]])
    return LinearModel(np.kron(np.eye(2), blk_A), np.kron(np.eye(2), blk_B),
                       np.kron(np.eye(2), np.array([[1.0, 0]])))


def test_without_a_bound_the_loop_is_the_exact_solution_of_the_delayed_model():
    m = velocity_model()
    loop = InnerLoop(m, np.zeros(4), delay_s=0.4)
    cmds = [(0.0, [1.0, -2.0]), (0.3, [3.0, 0.5]), (1.1, [-1.0, 1.0])]
    for t, u in cmds:
        loop.command(t, u)
    x = loop.advance(2.0)

    def u_at(t):
        u = np.zeros(2)
        for ts, v in cmds:
            if t >= ts + 0.4:
                u = np.array(v)
        return u
    ref = solve_ivp(lambda t, x: m.A @ x + m.B @ u_at(t), (0, 2.0), np.zeros(4), rtol=1e-11,
                    atol=1e-12, max_step=0.01).y[:, -1]
    assert np.allclose(x, ref, atol=1e-6)


def test_nothing_moves_before_the_delay_has_passed():
    loop = InnerLoop(velocity_model(), np.zeros(4), delay_s=0.476)
    loop.command(0.0, [5.0, 0.0])
    assert np.array_equal(loop.predict(0.476), np.zeros(4))
    assert loop.predict(0.5)[1] > 0


def test_a_reversal_brakes_at_the_bound_analytically():
    """From 5 m/s, the command -5 m/s: the lag alone asks for (k·5 + 5)/τ = 36 m/s²; bounded
    at 2.5 m/s² the velocity falls on the line 5 − 2.5 (t − d) while the bound holds."""
    m = velocity_model(k=1.0)   # unit gain: 5 m/s is the steady state of the 5 m/s command
    d = 0.476
    x0 = np.array([0.0, 5.0, 0.0, 0.0])
    loop = InnerLoop(m, x0, delay_s=d, accel_m_s2=2.5)
    loop.command(-1.0, [5.0, 0.0])   # in force until the reversal acts
    loop.command(0.0, [-5.0, 0.0])
    for t in (0.0, d, d + 1.0, d + 2.0, d + 3.0):
        v = loop.predict(t)[1]
        assert v == pytest.approx(5.0 - 2.5 * max(0.0, t - d), abs=2e-3), t
    # the position is the integral of that line: 5 d + 5 s − 1.25 s²
    s = 3.0
    assert loop.predict(d + s)[0] == pytest.approx(5 * d + 5 * s - 1.25 * s * s, abs=5e-3)
    unbounded = InnerLoop(m, x0, delay_s=d)
    unbounded.command(-1.0, [5.0, 0.0])
    unbounded.command(0.0, [-5.0, 0.0])
    assert unbounded.predict(d + 1.0)[1] < -4.0   # the model alone reverses within ~4 τ


def test_the_bound_is_a_norm_and_keeps_the_direction():
    m = velocity_model()
    sh = AccelShaper(m, 2.5)
    x = np.array([0.0, 1.0, 0.0, -2.0])
    u = sh.shape(x, np.array([-4.0, 3.0]))
    a_free = sh.accel(x, np.array([-4.0, 3.0]))
    a = sh.accel(x, u)
    assert np.linalg.norm(a) == pytest.approx(2.5)
    assert np.allclose(a / np.linalg.norm(a), a_free / np.linalg.norm(a_free))
    small = np.array([1.1, -1.9])
    assert np.array_equal(sh.shape(x, small), small)


def test_a_bound_on_a_model_whose_input_moves_the_output_directly_is_refused():
    m = LinearModel(np.zeros((2, 2)), np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="C B = 0"):
        AccelShaper(m, 1.0)
