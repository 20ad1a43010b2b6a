"""The cases of a sweep: every combination of the grids, ``samples`` random
draws at each, and a device seed per case; deterministic for the sweep's seed.

Case i (0-based) is grid point i // samples (the grids in file order, the
first varying slowest) and draw i % samples. The random variables are drawn
in file order from one numpy Generator (PCG64) seeded with the sweep's seed,
n_cases values each, so a case's values do not depend on how the work is
split. Bounds truncate: values outside are redrawn. The device seed of case
i, which seeds the sensor noise as ``pservo --seed`` does, is the first
32-bit word of numpy's SeedSequence([seed, i]).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from pservo.errors import BadInput

MAX_REDRAWS = 1000


def _grids(spec):
    return [v for v in spec.vary if v.dist == "grid"]


def case_count(spec) -> int:
    return math.prod(len(v.values) for v in _grids(spec)) * spec.samples


def _draw(rng: np.random.Generator, v, n: int) -> np.ndarray:
    def sample(k):
        if v.dist == "normal":
            return rng.normal(v.mean, v.std, k)
        if v.dist == "uniform":
            return rng.uniform(v.low, v.high, k)
        sigma2 = math.log1p((v.std / v.mean) ** 2)
        return rng.lognormal(math.log(v.mean) - sigma2 / 2.0, math.sqrt(sigma2), k)

    x = sample(n)
    lo, hi = v.bounds
    for _ in range(MAX_REDRAWS):
        bad = np.nonzero((x < lo) | (x > hi))[0]
        if bad.size == 0:
            return x
        x[bad] = sample(bad.size)
    raise BadInput(f"[vary.{v.name}]: the bounds {list(v.bounds)} keep too few draws of the distribution")


def case_values(spec) -> dict[str, np.ndarray]:
    """name -> value per case (float64, length case_count(spec)), file order."""
    n = case_count(spec)
    out = {}
    grids = _grids(spec)
    points = list(itertools.product(*(v.values for v in grids))) if grids else [()]
    for k, v in enumerate(grids):
        column = np.array([p[k] for p in points], dtype=float)
        out[v.name] = np.repeat(column, spec.samples)
    rng = np.random.default_rng(spec.seed)
    for v in spec.vary:
        if v.dist != "grid":
            out[v.name] = _draw(rng, v, n)
    return {v.name: out[v.name] for v in spec.vary}


def case_seeds(spec) -> np.ndarray:
    n = case_count(spec)
    return np.array([int(np.random.SeedSequence([spec.seed, i]).generate_state(1)[0]) for i in range(n)],
                    dtype=np.int64)
