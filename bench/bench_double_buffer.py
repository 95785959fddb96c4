"""A/B of train.py's --double-buffer against its default (one synchronous vector step), in one run.

    python bench/bench_double_buffer.py                         # highway-fast and roundabout, 4 pairs each
    python bench/bench_double_buffer.py --envs roundabout --pairs 8 --steps 1536

Each pair is two train.train runs with the same seed, settings and budget (the paper's PPO settings,
the paper's DecisionPerceiver, 2 envs), one with double buffering and one without, back to back; the
order within a pair alternates so that neither variant always runs second. The pair's ratio is taken
within the pair (a shared VM's speed drifts by tens of percent over minutes) and the median over
pairs is reported. Time = the loop's rollouts, updates and logging (the checkpoint's timing record).
Results: bench/results/double_buffer.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import train  # noqa: E402


def steps_per_s(env: str, steps: int, seed: int, double_buffer: bool) -> float:
    run_dir = Path(tempfile.mkdtemp(prefix="bench_db_"))
    try:
        train.train(train.Args(env=env, n_envs=2, total_timesteps=steps, eval_every=steps, eval_episodes=0,
                               seed=seed, run_dir=str(run_dir / "run"), progress=False, double_buffer=double_buffer))
        timing = train.load_checkpoint(run_dir / "run" / "checkpoint.pt")["timing"]
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    return timing["env_steps"] / timing["loop_s"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["highway-fast", "roundabout"])
    parser.add_argument("--steps", type=int, default=768, help="environment steps per run")
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "double_buffer.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    pairs, summary = [], {}
    for env in args.envs:
        ratios = []
        for p in range(args.pairs):
            order = (True, False) if p % 2 == 0 else (False, True)
            speed = {db: steps_per_s(env, args.steps, seed=p, double_buffer=db) for db in order}
            ratios.append(speed[True] / speed[False])
            pairs.append({"env": env, "pair": p, "seed": p, "first": "double_buffer" if order[0] else "sync",
                          "double_buffer_steps_per_s": speed[True], "sync_steps_per_s": speed[False],
                          "ratio": ratios[-1], "load_avg_1min": os.getloadavg()[0]})
            print(f"{env:>12} pair {p}: double buffer {speed[True]:6.1f}, sync {speed[False]:6.1f} steps/s, "
                  f"ratio {ratios[-1]:.3f}", flush=True)
        summary[env] = {"median_ratio": statistics.median(ratios), "min_ratio": min(ratios), "max_ratio": max(ratios)}
        print(f"{env:>12}: double buffer / sync, median over {args.pairs} pairs: {summary[env]['median_ratio']:.3f} "
              f"(range {min(ratios):.3f}-{max(ratios):.3f})", flush=True)

    record = {"command": "python bench/bench_double_buffer.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "torch": torch.__version__},
              "settings": {"steps": args.steps, "pairs": args.pairs, "n_envs": 2}, "summary": summary, "pairs": pairs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    temporary = args.out.with_name(args.out.name + ".tmp")
    temporary.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(temporary, args.out)
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
