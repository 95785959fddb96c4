"""DecisionPerceiver's two forms of the attention on a whole training run: train.py's training rate with
`--attention folded` (the default) against `--attention plain` (eq. 4 as written), the runs alternating.

    python bench/bench_attention_train.py                        # roundabout, 4 updates, 3 rounds
    python bench/bench_attention_train.py --envs highway-fast --rounds 5

Per round both run `python train.py --env ENV --total-timesteps N --eval-episodes 0` at the paper's
settings (24 envs x 64 steps per update, seed 0), the one that goes first alternating from round to round.
The rate is the checkpoint's global_step over its wall_time_s (training: the env steps and the PPO updates,
no start-up); the median over rounds of the within-round ratio is reported. The two forms compute the same
numbers up to float rounding, so their weights are compared by their largest difference, not bit for bit.
Results: bench/results/attention_train.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_versions  # noqa: E402  (bench/bench_versions.py: one timed train.py run)
import checkpoint  # noqa: E402
import envs  # noqa: E402


def largest_difference(a: Path, b: Path) -> float:
    first, second = (torch.load(p, weights_only=True)["model"] for p in (a, b))
    return max(float((first[k] - second[k]).abs().max()) for k in first)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["roundabout"], choices=envs.SCENARIOS)
    parser.add_argument("--updates", type=int, default=4, help="PPO updates per run (1,536 env steps each)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "attention_train.json")
    args = parser.parse_args()
    steps = args.updates * bench_versions.PAPER_BATCH
    measurements = []
    with tempfile.TemporaryDirectory(prefix="bench_attention_train_") as scratch:
        for round_index in range(args.rounds):
            for env in args.envs:
                forms = ["plain", "folded"] if round_index % 2 else ["folded", "plain"]
                runs = {}
                for form in forms:
                    run_dir = Path(scratch) / f"{form}_{env}_{round_index}"
                    runs[form] = {**bench_versions.train_once(ROOT, env, steps, run_dir, ("--attention", form)),
                                  "policy": run_dir / "policy.pt"}
                row = {"env": env, "round": round_index, "first": forms[0],
                       "folded_steps_per_s": runs["folded"]["steps_per_s"],
                       "plain_steps_per_s": runs["plain"]["steps_per_s"],
                       "ratio": runs["folded"]["steps_per_s"] / runs["plain"]["steps_per_s"],
                       "largest_weight_difference": largest_difference(runs["folded"]["policy"], runs["plain"]["policy"]),
                       "load_avg_1min": [runs[f]["load_avg_1min"] for f in ("folded", "plain")]}
                measurements.append(row)
                print(f"round {round_index} {env:>12}: folded {row['folded_steps_per_s']:6.1f}, plain "
                      f"{row['plain_steps_per_s']:6.1f} steps/s ({row['ratio']:.3f}x), largest weight difference "
                      f"{row['largest_weight_difference']:.2e}", flush=True)
    summary = {env: {"median_ratio": statistics.median(m["ratio"] for m in measurements if m["env"] == env),
                     "ratios": [round(m["ratio"], 3) for m in measurements if m["env"] == env]}
               for env in args.envs}
    print(json.dumps(summary, indent=2))
    record = {"command": "python bench/bench_attention_train.py " + " ".join(sys.argv[1:]), "steps_per_run": steps,
              "machine": {"cpus": os.cpu_count(), "processor": checkpoint.machine_info()["cpu"],
                          "python": platform.python_version(), "torch": torch.__version__},
              "summary": summary, "measurements": measurements}
    checkpoint.write_atomic(args.out, json.dumps(record, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
