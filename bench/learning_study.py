"""The learning study: train.py on the paper's tasks, one change from the paper's settings at a time.

    python bench/learning_study.py --plan roundabout-screen           # run (or continue) every run of a plan
    python bench/learning_study.py --plan roundabout-screen --list    # what it holds and what is done
    python bench/learning_study.py --plan roundabout-screen --collect # results.csv from finished runs

Each run is `train.py --env ENV --seed S <variant flags>` followed by `evaluate.py RUN --episodes E`
(greedy test episodes, seeds 20_000 onwards, never seen in training). Runs go to
bench/results/study/<plan>/<variant>__s<seed>/ and the whole plan is resumable: a finished run (its
test.json exists) is skipped, a run with a checkpoint continues with `train.py --resume`, exactly.
Only eval.csv, test.json and args.json are committed; checkpoints and TensorBoard files are ignored.

One run at a time: every run already uses all cores through its environment workers.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "study"  # --results moves it (e.g. when running a frozen copy of the code)

# variant name -> train.py flags on top of the paper's settings (one change each)
VARIANTS = {
    "paper": [],
    "gamma0.8": ["--gamma", "0.8"],
    "ent0.01": ["--ent-coef", "0.01"],
    "envs2": ["--n-envs", "2"],
    "lr1e-4": ["--learning-rate", "1e-4"],
    "anneal_lr": ["--anneal-lr"],
    "vf0.5": ["--vf-coef", "0.5"],
    # not train.py: Stable-Baselines3 PPO with the same network and settings (bench/sb3_train.py)
    "sb3": None,
}

# plan -> (env, steps, eval_every, eval_episodes, test_episodes, [(variant, seed), ...]) in run order:
# every variant's first seed before any second seed, so a cut-short plan still screens every variant.
PLANS = {
    "roundabout-screen": ("roundabout", 100_000, 25_000, 50, 200,
                          [(v, s) for s in (0, 1) for v in ("gamma0.8", "paper", "ent0.01")]),
    "highway-fast-screen": ("highway-fast", 100_000, 25_000, 50, 200,
                            [(v, s) for s in (0, 1) for v in ("gamma0.8", "paper", "ent0.01")]),
    "roundabout-sb3": ("roundabout", 100_000, 25_000, 50, 200, [("sb3", 0), ("sb3", 1)]),
    "highway-fast-sb3": ("highway-fast", 100_000, 25_000, 50, 200, [("sb3", 0), ("sb3", 1)]),
}


def run_dir(plan: str, variant: str, seed: int) -> Path:
    return RESULTS / plan / f"{variant}__s{seed}"


def status(directory: Path) -> str:
    if (directory / "test.json").exists():
        return "done"
    if (directory / "checkpoint.pt").exists():
        return "started"
    return "todo"


def run_one(plan: str, variant: str, seed: int) -> None:
    env, steps, eval_every, eval_episodes, test_episodes, _ = PLANS[plan]
    directory = run_dir(plan, variant, seed)
    common = ["--total-timesteps", str(steps), "--no-progress"]
    if VARIANTS[variant] is None:  # SB3 cannot resume exactly: a cut-short run starts again
        command = ["bench/sb3_train.py", "--env", env, "--seed", str(seed), "--run-dir", str(directory),
                   "--total-timesteps", str(steps), "--eval-every", str(eval_every),
                   "--eval-episodes", str(eval_episodes), "--test-episodes", str(test_episodes)]
        print("$ python", " ".join(command), flush=True)
        subprocess.run([sys.executable, *command], cwd=ROOT, check=True)
        return
    if status(directory) == "started":
        command = ["train.py", "--resume", str(directory), *common]
    else:
        command = ["train.py", "--env", env, "--seed", str(seed), "--run-dir", str(directory),
                   "--eval-every", str(eval_every), "--eval-episodes", str(eval_episodes),
                   *VARIANTS[variant], *common]
    print("$ python", " ".join(command), flush=True)
    subprocess.run([sys.executable, *command], cwd=ROOT, check=True)
    evaluate = ["evaluate.py", str(directory), "--episodes", str(test_episodes),
                "--out", str(RESULTS / plan / "_report")]
    print("$ python", " ".join(evaluate), flush=True)
    subprocess.run([sys.executable, *evaluate], cwd=ROOT, check=True)


def collect(plan: str) -> Path:
    """results.csv: one row per finished run (the test summary and the last periodic evaluation)."""
    rows = []
    for variant, seed in PLANS[plan][5]:
        directory = run_dir(plan, variant, seed)
        if status(directory) != "done":
            continue
        test = json.loads((directory / "test.json").read_text())
        rows.append({"variant": variant, "seed": seed,
                     **{k: v for k, v in test.items() if not isinstance(v, (list, dict))}})
    out = RESULTS / plan / "results.csv"
    if rows:
        fields = list(dict.fromkeys(k for row in rows for k in row))
        with open(out, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
    return out


def main(argv=None) -> int:
    global RESULTS
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", required=True, choices=tuple(PLANS))
    parser.add_argument("--list", action="store_true", help="show the plan's runs and their state")
    parser.add_argument("--collect", action="store_true", help="write results.csv from the finished runs")
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder of the plans' run directories")
    args = parser.parse_args(argv)
    RESULTS = args.results.resolve()
    runs = PLANS[args.plan][5]
    if args.list:
        for variant, seed in runs:
            print(f"{status(run_dir(args.plan, variant, seed)):8s} {variant} seed {seed}")
        return 0
    if not args.collect:
        for variant, seed in runs:
            if status(run_dir(args.plan, variant, seed)) != "done":
                run_one(args.plan, variant, seed)
    print(collect(args.plan))
    return 0


if __name__ == "__main__":
    sys.exit(main())
