"""What a vectorised or compiled highway-env step would have to reproduce, bit for bit, on this machine.

    python bench/exactness_probe.py            # 20,000 samples per check, ~10 s

highway-env computes with numpy scalars: np.dot of two 2-vectors (StraightLane.local_coordinates,
IDMVehicle.desired_gap) and np.sin, np.cos, np.tan, np.arcsin, np.arctan, np.power on one float at a
time. fastsim's copies keep exactly those calls. Faster paths (numpy over all vehicles at once, or a
compiled kernel) would replace them with plain float arithmetic, numpy array ufuncs, or the C library's
functions. This script counts, on random inputs of the sizes highway-env sees, how often each
replacement gives a different double:

  dot_vs_plain    np.dot(a, b) against a[0] * b[0] + a[1] * b[1]   (numpy's dot calls BLAS ddot, which
                  may use a fused multiply-add); mismatches are then checked against one fused
                  multiply-add (exact rational arithmetic, rounded once)
  ufunc_array     np.f(x) on a 1-element float against np.f over an array of all samples
  ufunc_vs_math   np.f(x) against the C library's (Python's math.f)

Results: bench/results/exactness_probe.json (the project's earlier Intel Xeon VM, 2026-12-17) and
bench/results/exactness_probe_amd_epyc.json (`--out` it; the AMD EPYC VM of 2026-12-21): the answers
differ between the two CPUs (np.dot fused on the first, not on the second; np.tan, np.arcsin, np.arctan
and np.power equal to the C library's on the second only), so highway-env itself computes other
doubles on each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402


def fused(a: float, b: float, c: float) -> float:
    """fma(a, b, c): a * b + c computed exactly, rounded once."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def probe(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    # positions up to 1e4 m, directions of unit length, velocity differences of a few m/s
    a = rng.uniform(-1e4, 1e4, size=(n, 2)) * rng.choice([1e-3, 1.0], size=(n, 2))
    angle = rng.uniform(-math.pi, math.pi, size=n)
    b = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    dots = np.array([np.dot(a[i], b[i]) for i in range(n)])
    plain = a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]
    differ = np.flatnonzero(dots != plain)
    second_fused = sum(dots[i] == fused(a[i, 1], b[i, 1], float(a[i, 0] * b[i, 0])) for i in differ)
    first_fused = sum(dots[i] == fused(a[i, 0], b[i, 0], float(a[i, 1] * b[i, 1])) for i in differ)
    result = {"dot_vs_plain": {"samples": n, "differ": int(len(differ)),
                               "equal_to_fma(a1, b1, a0 * b0)": int(second_fused),
                               "equal_to_fma(a0, b0, a1 * b1)": int(first_fused)}}
    inputs = {"sin": angle, "cos": angle, "tan": rng.uniform(-0.8, 0.8, size=n),
              "arcsin": rng.uniform(-1, 1, size=n), "arctan": rng.uniform(-3, 3, size=n)}
    for name, x in inputs.items():
        f, g = getattr(np, name), getattr(math, {"arcsin": "asin", "arctan": "atan"}.get(name, name))
        one = np.array([float(f(v)) for v in x])
        result[name] = {"ufunc_array_differ": int(np.sum(one != f(x))),
                        "ufunc_vs_math_differ": int(sum(o != g(v) for o, v in zip(one, x)))}
    x = rng.uniform(0, 2, size=n)  # IDM: np.power(speed / target_speed, 4) and np.power(gap ratio, 2)
    for exponent in (2, 4):
        one = np.array([float(np.power(v, exponent)) for v in x])
        result[f"power_{exponent}"] = {"ufunc_array_differ": int(np.sum(one != np.power(x, exponent))),
                                       "ufunc_vs_math_differ": int(sum(o != math.pow(v, exponent)
                                                                       for o, v in zip(one, x)))}
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "exactness_probe.json")
    args = parser.parse_args()
    result = probe(args.samples, args.seed)
    record = {"command": "python bench/exactness_probe.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          **checkpoint.machine_info()},  # the answers depend on the CPU: record which
              "result": result}
    print(json.dumps(result, indent=2))
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
