"""Wall time of the README's commands, and the size of what a run writes, measured in one go.

    python bench/bench_commands.py                   # the first run, and 3 updates of the main job (~3 min)
    python bench/bench_commands.py --main-updates 5

  first_run   the README's first run: `train.py` on the roundabout with 2 envs for 2,048 steps (two
              evaluations of 5 episodes), then `evaluate.py` on it with 20 test episodes; wall time of
              each command, start-up included
  main_job    `python train.py --env roundabout` (the paper's settings: 24 envs x 64 steps per update)
              for --main-updates updates, no evaluation: its training rate (steps over the checkpoint's
              wall_time_s, which leaves out start-up), the time 3e6 steps would take at that rate, and
              the sizes of policy.pt and checkpoint.pt

The machine's load average is recorded before and after: on a machine shared with other jobs the
rates are lower than on an idle one. Results: bench/results/commands.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402

FIRST_RUN = [
    ["train.py", "--env", "roundabout", "--n-envs", "2", "--total-timesteps", "2048", "--eval-every", "1024",
     "--eval-episodes", "5", "--run-dir", "{run}"],
    ["evaluate.py", "{run}", "--episodes", "20"],
]
PAPER_BATCH = 24 * 64  # the paper's envs x steps per rollout
PAPER_ROUNDABOUT_STEPS = 3_000_000


def timed(command: list[str], run: Path) -> float:
    command = [sys.executable] + [part.format(run=run) for part in command]
    print("$", " ".join(command[1:]), flush=True)
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--main-updates", type=int, default=3, help="updates of the main job to time")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "commands.json")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_commands_") as scratch:
        first = Path(scratch) / "first"
        first_run = {"commands": [" ".join(["python"] + [p.format(run="runs/first") for p in c]) for c in FIRST_RUN],
                     "wall_s": [round(timed(command, first), 1) for command in FIRST_RUN]}
        first_run["total_wall_s"] = round(sum(first_run["wall_s"]), 1)

        main_dir = Path(scratch) / "main"
        steps = args.main_updates * PAPER_BATCH
        command = ["train.py", "--env", "roundabout", "--total-timesteps", str(steps), "--eval-episodes", "0",
                   "--no-progress", "--run-dir", "{run}"]
        whole = timed(command, main_dir)
        saved = checkpoint.load_checkpoint(main_dir / "checkpoint.pt")
        rate = saved["global_step"] / saved["wall_time_s"]
        main_job = {"command": "python train.py --env roundabout, stopped after "
                               f"{args.main_updates} updates: " + " ".join(["python"] + command[:-2]),
                    "steps": saved["global_step"], "training_s": round(saved["wall_time_s"], 1),
                    "whole_command_s": round(whole, 1), "steps_per_s": round(rate, 1),
                    "hours_for_3e6_steps": round(PAPER_ROUNDABOUT_STEPS / rate / 3600, 2),
                    "minutes_to_first_evaluation_at_1e5": round(100_000 / rate / 60, 1),
                    "policy_pt_bytes": (main_dir / "policy.pt").stat().st_size,
                    "checkpoint_pt_bytes": (main_dir / "checkpoint.pt").stat().st_size}
    record = {"command": "python bench/bench_commands.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "load_avg_1min_before": load_before,
                          "load_avg_1min_after": os.getloadavg()[0]},
              "first_run": first_run, "main_job": main_job}
    print(json.dumps(record, indent=2))
    checkpoint.write_atomic(args.out, json.dumps(record, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
