import numpy as np
import pytest

from gfmav.core.formation import (
    ExpressionError,
    ExpressionFormation,
    FormationSet,
    RotatingPolygon,
    parse_expression,
)


def test_paper_polygon_matches_the_printed_formula():
    f = RotatingPolygon(radius_m=15.0, phase_rad=np.pi / 2)
    t = 0.7
    phi = t + np.pi / 2
    np.testing.assert_allclose(
        f.h(t), [15 * np.sin(phi), 15 * np.cos(phi), 15 * np.cos(phi), -15 * np.sin(phi)])


@pytest.mark.parametrize("rate", [1.0, 0.3])
def test_polygon_derivative_is_exact(rate):
    f = RotatingPolygon(radius_m=5.0, phase_rad=0.4, rate_rad_s=rate)
    for t in (0.0, 1.3, 7.9):
        e = 1e-6
        fd = (f.h(t + e) - f.h(t - e)) / (2 * e)
        np.testing.assert_allclose(f.hdot(t), fd, atol=1e-6)


def test_expression_derivative_is_symbolic():
    f = ExpressionFormation.parse(["3*sin(2*t) + t**2", "exp(-t/4)*cos(t)", "sqrt(1+t)", "atan(t)/pi"])
    t = np.linspace(0.1, 5, 17)
    e = 1e-6
    fd = (f.h(t + e) - f.h(t - e)) / (2 * e)
    np.testing.assert_allclose(f.hdot(t), fd, atol=1e-6)
    # against hand-derived derivatives
    np.testing.assert_allclose(f.hdot(t)[0], 6 * np.cos(2 * t) + 2 * t)
    np.testing.assert_allclose(f.hdot(t)[2], 0.5 / np.sqrt(1 + t))


@pytest.mark.parametrize("text", ["__import__('os')", "t.real", "open('x')", "x + 1",
                                  "[1, 2]", "t if t else 1", "lambda: 1", "sin(t, 2)", "1 +"])
def test_unsafe_or_unknown_expressions_are_refused(text):
    with pytest.raises(ExpressionError):
        parse_expression(text)


def test_formation_set_matches_individual_formations():
    fs = [RotatingPolygon(15.0, k * np.pi / 2) for k in range(4)]
    fs.append(ExpressionFormation.parse(["t", "1", "0", "0"]))
    h, hd = FormationSet(fs).both(2.5)
    for k, f in enumerate(fs):
        np.testing.assert_allclose(h[k], f.h(2.5))
        np.testing.assert_allclose(hd[k], f.hdot(2.5))
