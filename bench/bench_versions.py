"""train.py's training rate against an earlier commit's, the runs alternating, and whether both trained
the very same weights.

    python bench/bench_versions.py --reference 5bfdff2                       # highway and intersection
    python bench/bench_versions.py --reference 5bfdff2 --envs roundabout highway-fast --rounds 3
    python bench/bench_versions.py --reference 9210b48 --envs roundabout --train-args "--env-config='{\"duration\": 20}'"

The reference commit is checked out into a temporary git worktree; the working tree is the current
code. Per round and scenario both run `python train.py --env ENV --total-timesteps N --eval-episodes 0`
at the paper's settings (24 envs x 64 steps per update, the paper's DecisionPerceiver, seed 0), the one
that goes first alternating from round to round, so that both see the machine's drift alike. The rate
is the checkpoint's global_step over its wall_time_s (training only: no start-up, no evaluation);
ratios are taken within a round and the median over rounds is reported. The two policy.pt files are
compared tensor by tensor: a faster simulator must leave them bit-equal (the same trajectories, so the
same updates). Results: bench/results/versions.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402
import envs  # noqa: E402

PAPER_BATCH = 24 * 64  # env steps per update at the paper's settings


def train_once(tree: Path, env: str, steps: int, run_dir: Path, flags=()) -> dict:
    command = [sys.executable, "train.py", "--env", env, "--total-timesteps", str(steps), "--eval-episodes", "0",
               "--no-progress", "--run-dir", str(run_dir), *flags]
    environment = {**os.environ, "SDL_VIDEODRIVER": "offscreen"}
    subprocess.run(command, cwd=tree, check=True, stdout=subprocess.DEVNULL, env=environment)
    saved = checkpoint.load_checkpoint(run_dir / "checkpoint.pt")
    return {"steps": saved["global_step"], "training_s": saved["wall_time_s"],
            "steps_per_s": saved["global_step"] / saved["wall_time_s"], "load_avg_1min": os.getloadavg()[0]}


def compiled_frames(tree: Path) -> bool | None:
    """Whether fastsim's compiled frames run in that tree's code on this machine (None: it has none)."""
    probe = "import fastsim; k = getattr(fastsim, 'kernels', fastsim); print(getattr(k, '_KERNELS_EXACT', None))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=tree, capture_output=True, text=True).stdout.split()
    return {"True": True, "False": False}.get(out[-1] if out else "", None)


def same_weights(a: Path, b: Path) -> bool:
    first, second = (checkpoint.current_names(torch.load(p, weights_only=True)["model"]) for p in (a, b))
    return first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, help="the commit to compare against, e.g. 5bfdff2")
    parser.add_argument("--envs", nargs="+", default=["highway", "intersection"], choices=envs.SCENARIOS)
    parser.add_argument("--updates", type=int, default=2, help="PPO updates per run (1,536 env steps each)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--train-args", default="", help="more train.py arguments for both sides, split as a shell "
                        "would, e.g. \"--env-config='{\\\"duration\\\": 20}'\" where the reference predates a default")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "versions.json")
    args = parser.parse_args()
    steps = args.updates * PAPER_BATCH
    flags = shlex.split(args.train_args)
    measurements, compiled = [], {}
    with tempfile.TemporaryDirectory(prefix="bench_versions_") as scratch:
        reference = Path(scratch) / "reference"
        subprocess.run(["git", "worktree", "add", "--detach", str(reference), args.reference], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            compiled = {"reference": compiled_frames(reference), "current": compiled_frames(ROOT)}
            print(f"fastsim's compiled frames here: {compiled}", flush=True)
            for round_index in range(args.rounds):
                for env in args.envs:
                    trees = [("reference", reference), ("current", ROOT)]
                    if round_index % 2:
                        trees.reverse()
                    runs = {}
                    for name, tree in trees:
                        run_dir = Path(scratch) / f"{name}_{env}_{round_index}"
                        runs[name] = {**train_once(tree, env, steps, run_dir, flags), "policy": run_dir / "policy.pt"}
                    row = {"env": env, "round": round_index, "first": trees[0][0],
                           "reference_steps_per_s": runs["reference"]["steps_per_s"],
                           "current_steps_per_s": runs["current"]["steps_per_s"],
                           "ratio": runs["current"]["steps_per_s"] / runs["reference"]["steps_per_s"],
                           "same_weights": same_weights(runs["reference"]["policy"], runs["current"]["policy"]),
                           "load_avg_1min": [runs[n]["load_avg_1min"] for n in ("reference", "current")]}
                    measurements.append(row)
                    print(f"round {round_index} {env:>12}: reference {row['reference_steps_per_s']:6.1f}, current "
                          f"{row['current_steps_per_s']:6.1f} steps/s ({row['ratio']:.3f}x), same weights: "
                          f"{row['same_weights']}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(reference)], cwd=ROOT, check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    summary = {env: {"median_ratio": statistics.median(m["ratio"] for m in measurements if m["env"] == env),
                     "same_weights": all(m["same_weights"] for m in measurements if m["env"] == env)}
               for env in args.envs}
    print(json.dumps(summary, indent=2))
    record = {"command": "python bench/bench_versions.py " + " ".join(sys.argv[1:]),
              "reference": args.reference, "steps_per_run": steps, "train_args": flags,
              "compiled_frames": compiled,
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version(), "torch": torch.__version__,
                          # both sides inherit it: on an AVX-512 CPU "X86_V4 AVX512_ICL AVX512_SPR" lets the
                          # compiled frames run (docs/fastsim.md), for the reference and the current code alike
                          "NPY_DISABLE_CPU_FEATURES": os.environ.get("NPY_DISABLE_CPU_FEATURES")},
              "summary": summary, "measurements": measurements}
    checkpoint.write_atomic(args.out, json.dumps(record, indent=2) + "\n")
    print(f"saved {args.out}")
    return 0 if all(s["same_weights"] for s in summary.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
