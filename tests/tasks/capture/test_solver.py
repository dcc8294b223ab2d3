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


def test_the_model_stop_saves_the_confirming_evaluation_and_keeps_the_optimum():
    """`model_stop`: a linear problem (the model exact) stops after its first step; mildly and strongly nonlinear
    ones stop where the model predicts the step's decrease to within ftol of the cost: fewer evaluations than ftol
    alone, a cost within ftol of the optimum."""
    a = np.array([[1.0, 2.0], [3.0, -1.0], [0.5, 0.5]])
    b = np.array([1.0, 2.0, -1.0])
    best = 0.5 * np.sum((a @ np.linalg.lstsq(a, b, rcond=None)[0] - b) ** 2)
    linear = levenberg_marquardt(lambda x, j: (a @ x - b, a if j else None), np.zeros(2), LMSettings(model_stop=True))
    assert linear.reason == "model" and linear.iterations == 1 and linear.evaluations == 2
    assert best <= linear.cost <= best * (1 + 1e-6)
    for k in (0.05, 0.5):  # r = A x + k sin(3 x) - b

        def fn(x, want_jac, k=k):
            r = a @ x + k * np.array([np.sin(3 * x[0]), np.sin(3 * x[1]), 0.0]) - b
            return r, (a + k * np.diag([3 * np.cos(3 * x[0]), 3 * np.cos(3 * x[1]), 0.0])[:, :2] if want_jac else None)

        plain = levenberg_marquardt(fn, np.zeros(2), LMSettings(ftol=1e-4))
        model = levenberg_marquardt(fn, np.zeros(2), LMSettings(ftol=1e-4, model_stop=True))
        optimum = levenberg_marquardt(fn, np.zeros(2), LMSettings(ftol=1e-15, max_iterations=100)).cost
        assert model.reason == "model" and model.evaluations < plain.evaluations
        assert optimum <= model.cost <= optimum * (1 + 1e-4)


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
