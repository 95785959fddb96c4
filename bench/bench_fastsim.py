"""Stock against accelerated highway-env: environment steps per second, per scenario, in one run.

    python bench/bench_fastsim.py                  # 100 steps on highway, 300 on the others
    python bench/bench_fastsim.py --scenarios roundabout --steps 50

A stock and an accelerated env run in lockstep: the same seed, the same random action, one step of
each in turn (which one goes first alternates), each step timed on its own (resets included). The machine is shared and its speed
drifts by minutes; in lockstep both variants see the same drift, so the ratio stays meaningful even
when the absolute numbers do not. Each step is timed twice: wall clock (what a training run waits)
and this thread's CPU time (what it costs; on a loaded machine far less noisy, since time spent
waiting for a core is not counted). Each step's reward and ego state are compared exactly.
Prints a Markdown table and writes bench/results/fastsim.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoint  # noqa: E402
import envs  # noqa: E402

DEFAULT_STEPS = {"highway": 100, "highway-fast": 300, "intersection": 300, "roundabout": 300}


def _timed(f, *args):
    """(f(*args), (wall seconds, CPU seconds of this thread) it took)."""
    start, start_cpu = time.perf_counter(), time.thread_time()
    out = f(*args)
    return out, np.array([time.perf_counter() - start, time.thread_time() - start_cpu])


def _ego(env) -> bytes:
    ego = env.unwrapped.vehicle
    return np.array([ego.speed, ego.heading, *ego.position], dtype=np.float64).tobytes()


def run_lockstep(name: str, actions: str, steps: int, seed: int) -> dict:
    pair = {False: envs.make_env(name, actions=actions, seed=seed, accelerate=False),
            True: envs.make_env(name, actions=actions, seed=seed, accelerate=True)}
    seconds = {False: np.zeros(2), True: np.zeros(2)}  # wall, CPU
    identical, episodes = True, 0
    rng = np.random.default_rng(seed)
    for t in range(steps):
        action = int(rng.integers(pair[False].action_space.n))
        out = {}
        # Which variant steps first alternates: the first of two back-to-back steps runs measurably
        # slower here (a few %), which would otherwise always count against the same variant.
        for accelerate in ((False, True) if t % 2 == 0 else (True, False)):
            out[accelerate], dt = _timed(pair[accelerate].step, action)
            seconds[accelerate] += dt
        identical &= out[False][1:4] == out[True][1:4] and _ego(pair[False]) == _ego(pair[True])
        if out[False][2] or out[False][3]:
            episodes += 1
            for accelerate, env in pair.items():
                _, dt = _timed(lambda: env.reset(seed=seed + episodes))
                seconds[accelerate] += dt
    for env in pair.values():
        env.close()
    (wall_stock, cpu_stock), (wall_fast, cpu_fast) = seconds[False], seconds[True]
    return {"scenario": name, "steps": steps, "episodes_ended": episodes,
            "stock_steps_per_s": steps / wall_stock, "fast_steps_per_s": steps / wall_fast,
            "speedup": wall_stock / wall_fast,
            "stock_cpu_ms_per_step": 1000 * cpu_stock / steps, "fast_cpu_ms_per_step": 1000 * cpu_fast / steps,
            "speedup_cpu": cpu_stock / cpu_fast, "identical": bool(identical)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", nargs="+", default=list(envs.SCENARIOS), choices=envs.SCENARIOS)
    parser.add_argument("--actions", default="nine", choices=envs.ACTION_SETS)
    parser.add_argument("--steps", type=int, default=None, help="steps per scenario (default: 100 highway, 300 others)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "fastsim.json"))
    args = parser.parse_args()

    load_before = os.getloadavg()
    rows = []
    for name in args.scenarios:
        rows.append(run_lockstep(name, args.actions, args.steps or DEFAULT_STEPS[name], args.seed))
        print(f"{name}: {rows[-1]['speedup']:.2f}x wall, {rows[-1]['speedup_cpu']:.2f}x CPU", file=sys.stderr, flush=True)

    print("| scenario | steps | stock steps/s | accelerated steps/s | speed-up (wall) "
          "| stock CPU ms/step | accelerated CPU ms/step | speed-up (CPU) | identical |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['scenario']} | {r['steps']} | {r['stock_steps_per_s']:.2f} | {r['fast_steps_per_s']:.2f} "
              f"| {r['speedup']:.2f}x | {r['stock_cpu_ms_per_step']:.2f} | {r['fast_cpu_ms_per_step']:.2f} "
              f"| {r['speedup_cpu']:.2f}x | {'yes' if r['identical'] else 'NO'} |")
    load_after = os.getloadavg()
    result = {
        "command": " ".join(["python", "bench/bench_fastsim.py", *sys.argv[1:]]),
        "actions": args.actions, "seed": args.seed,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), **checkpoint.machine_info(),
                    "load_average_before": load_before, "load_average_after": load_after},
        "results": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".tmp", "w") as f:
        json.dump(result, f, indent=2)
    os.replace(args.out + ".tmp", args.out)
    print(f"\nload average (1 min) before {load_before[0]:.2f}, after {load_after[0]:.2f}; wrote {args.out}")


if __name__ == "__main__":
    main()
