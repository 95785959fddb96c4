"""A sampling profile (SIGPROF every 1 ms of CPU) of the accelerated env: where the time goes by
function (own time) and by line, with far less distortion than cProfile on code made of small calls.

    python bench/sample_fastsim.py roundabout --steps 300
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", choices=envs.SCENARIOS)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--actions", default="nine", choices=envs.ACTION_SETS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stock", action="store_true", help="profile stock highway-env instead")
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args()

    env = envs.make_env(args.scenario, actions=args.actions, seed=args.seed, accelerate=not args.stock)
    rng = np.random.default_rng(args.seed)
    own, lines, callers, total = collections.Counter(), collections.Counter(), collections.Counter(), [0]
    inside = collections.Counter()  # by the innermost fastsim function on the stack, if any

    def sample(signum, frame):
        total[0] += 1
        code = frame.f_code
        own[(os.path.basename(code.co_filename), code.co_name)] += 1
        lines[(os.path.basename(code.co_filename), frame.f_lineno, code.co_name)] += 1
        f = frame
        while f is not None and "fastsim" not in Path(f.f_code.co_filename).parts:
            f = f.f_back
        inside[f.f_code.co_name if f is not None else "(outside fastsim)"] += 1
        if frame.f_back is not None:  # who called the function running
            back = frame.f_back
            callers[(code.co_name, os.path.basename(back.f_code.co_filename), back.f_lineno, back.f_code.co_name)] += 1

    signal.signal(signal.SIGPROF, sample)
    signal.setitimer(signal.ITIMER_PROF, 0.001, 0.001)
    episodes = 0
    for _ in range(args.steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            episodes += 1
            env.reset(seed=args.seed + episodes)
    signal.setitimer(signal.ITIMER_PROF, 0, 0)
    n = max(total[0], 1)
    print(f"{total[0]} samples ({args.scenario}, {'stock' if args.stock else 'accelerated'}, {args.steps} steps)")
    print("\nown time by function (the Python function running when sampled; numpy calls count for their caller)")
    for (f, name), c in own.most_common(args.top):
        print(f"{100 * c / n:6.1f}%  {f}:{name}")
    print("\nby the innermost fastsim function on the stack (its own time and what it calls)")
    for name, c in inside.most_common(args.top):
        print(f"{100 * c / n:6.1f}%  {name}")
    print("\nby line")
    for (f, line, name), c in lines.most_common(args.top):
        print(f"{100 * c / n:6.1f}%  {f}:{line} ({name})")
    print("\nby caller (function running <- the line that called it)")
    for (name, f, line, caller), c in callers.most_common(args.top):
        print(f"{100 * c / n:6.1f}%  {name} <- {f}:{line} ({caller})")


if __name__ == "__main__":
    main()
