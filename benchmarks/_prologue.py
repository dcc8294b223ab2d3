"""The benchmarks' common prologue: one thread for BLAS and OpenMP, set before numpy (or anything that loads it) is
imported.

Every benchmark that times on one core imports this module before numpy, as its first third-party import::

    import _prologue  # noqa: F401  (BLAS and OpenMP threads = 1, before numpy loads)

The benchmarks run as scripts (``python benchmarks/bench_x.py``), so their folder is on ``sys.path`` and this
module imports by its bare name, as `benchmarks/_results.py` does. Importing it sets `THREAD_VARIABLES` to "1" in
``os.environ`` (overriding what the caller's environment says: the figures are one-core figures), so the BLAS and
OpenMP libraries that numpy, scipy and open3d load read one thread, and so do the worker processes the
benchmark starts (they inherit the environment). The variables are read once, when a library loads, so setting
them after numpy was imported would change nothing: hence a module imported first, not a function called later.

(The isort order puts the standard library's imports above it; none of them loads numpy.)
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")

for _var in THREAD_VARIABLES:
    os.environ[_var] = "1"
