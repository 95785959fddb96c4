"""fastsim's batched frames against its per-vehicle copies (or its compiled frames against the batched
ones): CPU per env step, in lockstep, one run.

    python bench/bench_batch.py                               # every scenario, frames of 16+ vehicles batched
    python bench/bench_batch.py --min-vehicles 1 --out bench/results/batch_every_frame.json
    python bench/bench_batch.py --switch kernels --scenarios highway highway-fast   # section 5 against 4

Two accelerated envs of one scenario, the same seed and random actions, step in turn (which goes first
alternates): one with `fastsim.batched.BATCH` on, one with it off. Each step's CPU time (this thread's, so a
loaded machine's waits do not count) is summed per variant; the ratio is copies / batched. Every step
the rewards and the ego's position are compared by their bytes (test_all.py compares every attribute).
`--min-vehicles` sets fastsim.batched.BATCH_MIN_VEHICLES: 1 batches every frame, however few its vehicles,
which is how the default threshold was chosen. Writes bench/results/batch.json. With `--switch kernels`
the two envs differ in `fastsim.kernels.KERNELS` instead (compiled frames on; off: the batched frames), and the
result goes to bench/results/kernels.json. With `--switch numpy_acts` (where numpy computes arcsin, ...
pow between the kernels) they differ in `fastsim.compiled.NUMPY_ACTS_MIN_VEHICLES`: as it is (frames of
fewer vehicles act on the copies) against 1 (every frame's acts compiled). With `--switch checked_once`
they differ in `fastsim.steps._checked_once_scope` (frames_checked_once's and simulate's): a policy step's frames (and the intersection's warm-up) sharing
one check of the classes and vehicles, against every frame making its own. With `--switch frames` they
differ in `fastsim.frames_at_once.FRAMES`: a policy step's frames several at a time in one compiled call
(FastRoad.run_frames) against one at a time. Resets are timed apart: the
`_with_resets` columns add them (the intersection's reset runs 45 frames).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402
import envs  # noqa: E402
import fastsim  # noqa: E402

DEFAULT_STEPS = {"highway": 60, "highway-fast": 300, "intersection": 300, "roundabout": 300}


# --switch: the fastsim module and its setting the two envs differ in, and that setting's value for each
# (True: the env whose rate is the "on" column)
def _checked_each_frame(env, loop):
    """fastsim.steps._checked_once_scope that never opens the scope: every frame makes its own checks."""
    return None


SWITCHES = {"BATCH": (fastsim.batched, "BATCH", {True: True, False: False}),
            "KERNELS": (fastsim.kernels, "KERNELS", {True: True, False: False}),
            "NUMPY_ACTS": (fastsim.compiled, "NUMPY_ACTS_MIN_VEHICLES",
                           {True: fastsim.compiled.NUMPY_ACTS_MIN_VEHICLES, False: 1}),
            "CHECKED_ONCE": (fastsim.steps, "_checked_once_scope", {True: fastsim.steps._checked_once_scope,
                                                                     False: _checked_each_frame}),
            "FRAMES": (fastsim.frames_at_once, "FRAMES", {True: True, False: False})}


def measure(name: str, steps: int, seed: int, switch: str = "BATCH", on: str = "batched", off: str = "copies") -> dict:
    """CPU ms per env step with the fastsim setting of SWITCHES[switch] on (`on`) and off (`off`), the two
    envs in lockstep."""
    layer, attribute, values = SWITCHES[switch]
    pair = {True: envs.make_env(name, seed=seed), False: envs.make_env(name, seed=seed)}
    cpu, reset_cpu = {True: 0.0, False: 0.0}, {True: 0.0, False: 0.0}
    rng = np.random.default_rng(seed)
    vehicles = []
    for t in range(steps):
        action = int(rng.integers(pair[True].action_space.n))
        rewards = {}
        for batch in ((True, False) if t % 2 else (False, True)):
            env = pair[batch]
            setattr(layer, attribute, values[batch])
            start = time.thread_time()
            _, rewards[batch], terminated, truncated, _ = env.step(action)
            cpu[batch] += time.thread_time() - start
            if terminated or truncated:
                start = time.thread_time()
                env.reset(seed=seed + 1000 * (t + 1))
                reset_cpu[batch] += time.thread_time() - start
        same_ego = pair[True].unwrapped.vehicle.position.tobytes() == pair[False].unwrapped.vehicle.position.tobytes()
        if np.float64(rewards[True]).tobytes() != np.float64(rewards[False]).tobytes() or not same_ego:
            raise SystemExit(f"{name}: the runs with {switch} on and off differ at step {t}")
        vehicles.append(len(pair[True].unwrapped.road.vehicles))
    setattr(layer, attribute, values[True])
    return {"scenario": name, "steps": steps, "vehicles_mean": float(np.mean(vehicles)),
            f"{on}_cpu_ms_per_step": 1000 * cpu[True] / steps, f"{off}_cpu_ms_per_step": 1000 * cpu[False] / steps,
            "speedup": cpu[False] / cpu[True],
            f"{on}_cpu_ms_per_step_with_resets": 1000 * (cpu[True] + reset_cpu[True]) / steps,
            f"{off}_cpu_ms_per_step_with_resets": 1000 * (cpu[False] + reset_cpu[False]) / steps,
            "speedup_with_resets": (cpu[False] + reset_cpu[False]) / (cpu[True] + reset_cpu[True]), "identical": True}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=list(DEFAULT_STEPS), choices=envs.SCENARIOS)
    parser.add_argument("--steps", type=int, help="policy steps per scenario (default: 60 on highway, 300 else)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-vehicles", type=int, default=fastsim.batched.BATCH_MIN_VEHICLES,
                        help=f"fastsim.batched.BATCH_MIN_VEHICLES for this run (default {fastsim.batched.BATCH_MIN_VEHICLES})")
    parser.add_argument("--switch", choices=("batch", "kernels", "numpy_acts", "checked_once", "frames"), default="batch",
                        help="batch: batched frames against the copies; kernels: compiled frames against batched "
                             "ones; numpy_acts: compiled.NUMPY_ACTS_MIN_VEHICLES as it is against 1 (every frame's "
                             "acts compiled); checked_once: a policy step's frames sharing their checks against "
                             "each frame making its own; frames: several frames in one compiled call against one "
                             "at a time")
    parser.add_argument("--out", type=Path, default=None,
                        help="result file (default bench/results/batch.json, or kernels.json with --switch kernels)")
    args = parser.parse_args()
    switch = args.switch.upper()
    out = args.out or ROOT / "bench" / "results" / f"{switch.lower()}.json"
    if switch != "BATCH" and not fastsim.kernels._KERNELS_EXACT:
        parser.error("the compiled frames are off on this machine (fastsim.kernels._KERNELS_EXACT is False): nothing to compare")
    if switch == "NUMPY_ACTS" and fastsim.kernels._LIBM_EXACT:
        parser.error("the kernels call the C library's functions on this machine (fastsim.kernels._LIBM_EXACT): "
                     "NUMPY_ACTS_MIN_VEHICLES does not apply, nothing to compare")
    if args.min_vehicles < 1:
        parser.error(f"--min-vehicles must be at least 1, got {args.min_vehicles}")
    fastsim.batched.BATCH_MIN_VEHICLES = args.min_vehicles
    rows = []
    on, off = {"BATCH": ("batched", "copies"), "KERNELS": ("compiled", "batched"),
               "NUMPY_ACTS": ("small_acts_on_copies", "all_acts_compiled"),
               "CHECKED_ONCE": ("checked_once", "checked_each_frame"),
               "FRAMES": ("frames_at_once", "frame_by_frame")}[switch]
    print(f"| scenario | vehicles | {on} CPU ms/step | {off} CPU ms/step | speed-up | with resets |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in args.scenarios:
        row = measure(name, args.steps or DEFAULT_STEPS[name], args.seed, switch, on, off)
        rows.append(row)
        print(f"| {name} | {row['vehicles_mean']:.1f} | {row[on + '_cpu_ms_per_step']:.2f} | "
              f"{row[off + '_cpu_ms_per_step']:.2f} | {row['speedup']:.2f}x | {row['speedup_with_resets']:.2f}x |", flush=True)
    record = {"command": "python bench/bench_batch.py " + " ".join(sys.argv[1:]), "switch": switch,
              "on": on, "off": off, "min_vehicles": args.min_vehicles,
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "load_avg_1min_at_end": os.getloadavg()[0]},
              "rows": rows}
    checkpoint.write_atomic(out, json.dumps(record, indent=2) + "\n")
    print(f"saved {out}")


if __name__ == "__main__":
    main()
