import numpy as np
import pytest
from scipy.optimize import least_squares
from totalcapture.tasks.capture.solver import LMSettings, levenberg_marquardt


def rosenbrock(x, want_jac):
    r = np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])
    jac = np.array([[-20 * x[0], 10.0], [-1.0, 0.0]]) if want_jac else None
    return r, jac


def test_rosenbrock_reaches_the_minimum():
    res = levenberg_marquardt(rosenbrock, np.array([-1.2, 1.0]), LMSettings(max_iterations=200, ftol=1e-15))
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-6)
    assert res.cost < 1e-12 < res.initial_cost


def test_exponential_fit_matches_scipy():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 4, 50)
    y = 2.5 * np.exp(-1.3 * t) + 0.5 + rng.normal(0, 0.01, t.size)

    def fn(x, want_jac):
        e = np.exp(-x[1] * t)
        r = x[0] * e + x[2] - y
        jac = np.stack([e, -x[0] * t * e, np.ones_like(t)], axis=1) if want_jac else None
        return r, jac

    ours = levenberg_marquardt(fn, np.array([1.0, 0.5, 0.0]), LMSettings(max_iterations=100, ftol=1e-14))
    ref = least_squares(lambda x: fn(x, False)[0], [1.0, 0.5, 0.0], xtol=1e-14, ftol=1e-14)
    np.testing.assert_allclose(ours.x, ref.x, rtol=1e-6)
    assert ours.cost <= ref.cost * (1 + 1e-9)


def test_free_mask_keeps_fixed_parameters():
    def fn(x, want_jac):
        return x - np.array([1.0, 2.0, 3.0]), (np.eye(3) if want_jac else None)

    res = levenberg_marquardt(fn, np.zeros(3), free=np.array([True, False, True]))
    assert res.x[1] == 0.0
    np.testing.assert_allclose(res.x[[0, 2]], [1.0, 3.0], atol=1e-6)
    with pytest.raises(ValueError, match="free: shape"):
        levenberg_marquardt(fn, np.zeros(3), free=np.ones(2, bool))


def test_normal_equations_give_the_same_iterates():
    from totalcapture.tasks.capture.solver import NormalEquations

    t = np.linspace(0, 4, 50)
    y = 2.5 * np.exp(-1.3 * t) + 0.5

    def fn(x, want_jac):
        e = np.exp(-x[1] * t)
        r = x[0] * e + x[2] - y
        return r, (np.stack([e, -x[0] * t * e, np.ones_like(t)], axis=1) if want_jac else None)

    def fn_ne(x, want_jac):
        r, jac = fn(x, want_jac)
        return r, (NormalEquations(jac.T @ jac, jac.T @ r) if want_jac else None)

    for free in (None, np.array([True, True, False])):
        a = levenberg_marquardt(fn, np.array([1.0, 0.5, 0.0]), LMSettings(max_iterations=50), free)
        b = levenberg_marquardt(fn_ne, np.array([1.0, 0.5, 0.0]), LMSettings(max_iterations=50), free)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-10)
        assert a.iterations == b.iterations
