"""cProfile of the accelerated (or stock) env on one scenario: what remains hot.

    python bench/profile_fastsim.py highway --steps 30
    python bench/profile_fastsim.py roundabout --steps 200 --stock --top 40
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", choices=envs.SCENARIOS)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--actions", default="nine", choices=envs.ACTION_SETS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stock", action="store_true", help="profile stock highway-env instead")
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--sort", default="tottime", choices=["tottime", "cumulative"])
    args = parser.parse_args()

    env = envs.make_env(args.scenario, actions=args.actions, seed=args.seed, accelerate=not args.stock)
    rng = np.random.default_rng(args.seed)
    profiler = cProfile.Profile()
    episodes = 0
    profiler.enable()
    for _ in range(args.steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            episodes += 1
            env.reset(seed=args.seed + episodes)
    profiler.disable()
    stats = pstats.Stats(profiler)
    stats.sort_stats(args.sort).print_stats(args.top)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
