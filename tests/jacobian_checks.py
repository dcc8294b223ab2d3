"""Shared helpers of the Jacobian tests: random parameters, central differences, per-block comparison."""

import numpy as np
from totalcapture.tasks.models.body_model import BLOCK_NAMES


def random_params(model, rng, scale=0.3):
    p = model.default_params() + rng.normal(size=model.num_params) * scale
    for name in ("hand_left_scale", "hand_right_scale"):
        sl = model.param_slices[name]
        p[sl] = 1.0 + rng.uniform(-0.2, 0.2, size=sl.stop - sl.start)
    return p


def finite_difference(fun, p, h=1e-6):
    cols = []
    for i in range(p.size):
        e = np.zeros_like(p)
        e[i] = h
        cols.append((fun(p + e) - fun(p - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def assert_jacobian_blocks(model, jac, fd, label):
    """Relative error (max abs error / max abs value of the block, floored at 1e-3) <= 1e-6 for every block."""
    checked = 0
    for name in BLOCK_NAMES:
        sl = model.param_slices[name]
        if sl.stop == sl.start:
            continue
        ref = fd[..., sl]
        err = np.abs(jac[..., sl] - ref).max() / max(np.abs(ref).max(), 1e-3)  # zero blocks: abs error
        assert err <= 1e-6, f"{label}: block {name} relative error {err:.3g}"
        checked += 1
    assert checked >= 3
