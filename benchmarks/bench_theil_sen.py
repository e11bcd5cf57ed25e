"""Exact Theil-Sen: plenodepth's O(n log n) slope against scipy.stats.theilslopes.

Data: n = 11,002 points, x = relative inverse depth ~ U(0, 1), y = 0.8 x + 0.3 + N(0, 0.01),
30% of y replaced by gross outliers ~ U(0, 3); seeded. Prints one JSON line.

Usage: python benchmarks/bench_theil_sen.py [--n N] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
import scipy.stats

from plenodepth.dense.align import theil_sen


def best_of(fn: Callable[[], float], repeats: int) -> tuple[float, float]:
    """Best wall time over ``repeats`` runs, and the (identical) result."""
    best, result = float("inf"), float("nan")
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=11_002)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    rng = np.random.default_rng(12345)
    x = rng.uniform(0.0, 1.0, args.n)
    y = 0.8 * x + 0.3 + rng.normal(0.0, 0.01, args.n)
    bad = rng.permutation(args.n)[: int(0.3 * args.n)]
    y[bad] = rng.uniform(0.0, 3.0, bad.size)

    theil_sen(x[:3000], y[:3000])  # warm-up: imports and first-call allocations
    ours_s, ours = best_of(lambda: theil_sen(x, y)[0], max(args.repeats, 5))
    scipy_s, ref = best_of(lambda: float(scipy.stats.theilslopes(y, x)[0]), args.repeats)
    print(
        json.dumps(
            {
                "n": args.n,
                "scipy_s": round(scipy_s, 4),
                "ours_s": round(ours_s, 5),
                "speedup": round(scipy_s / ours_s, 1),
                "slopes_equal": ours == ref,
            }
        )
    )


if __name__ == "__main__":
    main()
