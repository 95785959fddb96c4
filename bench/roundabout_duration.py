"""Which episode length the paper's roundabout ran: DecisionPerceiver at the paper's settings on 11, 17, 20
and 23 s episodes, judged against Table III's DecisionPerceiver row on evaluation episodes only.

    python bench/roundabout_duration.py           # writes bench/results/roundabout_duration/{table.md,duration.json}

The runs (3 seeds each, 1e5 steps, 50 greedy evaluation episodes every 2.5e4 steps, seeds + 10000 on):
    python grid.py --budget tables --scenarios roundabout --models decision_perceiver --preset paper \\
        --no-ablations --seeds 0 1 2 --train-args "--env-config '{\"duration\": D}'" \\
        --out bench/results/roundabout_duration/dD                                  # D = 17, 20, 23
and, for 11 s (highway-env's own), the tables grid's paper-settings runs (bench/results/tables).

Why about 20 s: highway-env's roundabout reward is at most 1 per policy step (1 Hz), and near 10 m/s a
step earns 0.90-0.95 (standing 0.833, 8 m/s 0.917, 16 m/s 1.0). Table III's returns, 17.90-18.28, so
need about 20 steps; roundabout-v0's 11 can return at most 11.

The rule. Each duration's evaluation episodes of the last two evaluations (about 7.5e4 and 1e5 steps) of
its 3 seeds are pooled: 300 episodes. Five figures are compared with the paper's row: velocity mean and
std across episodes, return mean and std, early termination. Each figure ranks the durations by their
distance to the paper's value (1 = nearest); the duration with the smallest rank sum is chosen, a tie
going to the nearer return. The test episodes (seeds + 20000) are not read.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "roundabout_duration"
TABLES_RUNS = ROOT / "bench" / "results" / "tables" / "runs"
SEEDS = (0, 1, 2)
LAST_EVALUATIONS = 2
# Table III, DecisionPerceiver (500 test episodes, 3e6 steps): velocity mean, std; return mean, std; early term. %
PAPER_ROW = {"velocity_mean": 9.951, "velocity_std": 2.922, "return_mean": 18.05, "return_std": 1.960,
             "early_termination_pct": 0.0}
FIGURES = tuple(PAPER_ROW)


def run_dirs(duration: int) -> list[Path]:
    """The 3 seeds' run directories of one duration (11: the tables grid's paper-settings runs)."""
    if duration == envs.HIGHWAY_ENV_DURATION["roundabout"]:
        return [TABLES_RUNS / f"roundabout__decision_perceiver__nine__mdefault__s{seed}__paper" for seed in SEEDS]
    return [RESULTS / f"d{duration}" / "runs" / f"roundabout__decision_perceiver__nine__mdefault__s{seed}"
            for seed in SEEDS]


def durations() -> list[int]:
    found = sorted(int(path.name[1:]) for path in RESULTS.glob("d[0-9]*") if path.is_dir())
    return [envs.HIGHWAY_ENV_DURATION["roundabout"], *found]


def pooled(rows: list[dict]) -> dict:
    """Mean and std (ddof 0, over episodes) of equally many episodes per row, from each row's mean and std."""
    def pool(key: str) -> tuple[float, float]:
        means = np.array([float(r[f"{key}_mean"]) for r in rows])
        stds = np.array([float(r[f"{key}_std"]) for r in rows])
        mean = means.mean()
        return float(mean), float(np.sqrt(np.mean(stds ** 2 + means ** 2) - mean ** 2))

    velocity, velocity_std = pool("velocity")
    ret, return_std = pool("return")
    return {"velocity_mean": velocity, "velocity_std": velocity_std, "return_mean": ret, "return_std": return_std,
            "early_termination_pct": 100 * float(np.mean([float(r["early_termination_rate"]) for r in rows]))}


def evaluation_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    if len(rows) < LAST_EVALUATIONS or len({r["episodes"] for r in rows}) != 1:
        raise ValueError(f"{run_dir}: needs {LAST_EVALUATIONS} evaluations of equal size, has {len(rows)}")
    return rows[-LAST_EVALUATIONS:]


def summarise() -> dict:
    table = {}
    for duration in durations():
        dirs = run_dirs(duration)
        if not all((d / "eval.csv").is_file() for d in dirs):
            continue
        per_seed = [evaluation_rows(d) for d in dirs]
        if any(int(rows[-1]["global_step"]) < 100_000 for rows in per_seed):
            continue  # a run still training
        table[duration] = {**pooled([row for rows in per_seed for row in rows]),
                           "episodes": sum(int(r["episodes"]) for rows in per_seed for r in rows),
                           "last_steps": [int(rows[-1]["global_step"]) for rows in per_seed],
                           "per_seed_velocity": [pooled(rows)["velocity_mean"] for rows in per_seed],
                           "runs": [str(d.relative_to(ROOT)) for d in dirs]}
    ranks = {d: {} for d in table}
    for figure in FIGURES:
        order = sorted(table, key=lambda d: abs(table[d][figure] - PAPER_ROW[figure]))
        for rank, d in enumerate(order, start=1):
            ranks[d][figure] = rank
    for d in table:
        table[d]["ranks"] = ranks[d]
        table[d]["rank_sum"] = sum(ranks[d].values())
    chosen = min(table, key=lambda d: (table[d]["rank_sum"], abs(table[d]["return_mean"] - PAPER_ROW["return_mean"])),
                 default=None)
    return {"paper": PAPER_ROW, "durations": table, "chosen": chosen,
            "rule": "rank sum over the five figures of the distance to Table III's DecisionPerceiver row, "
                    f"pooled over the last {LAST_EVALUATIONS} evaluations of seeds {', '.join(map(str, SEEDS))} "
                    "(evaluation episodes, seeds + 10000); ties to the nearer return"}


def markdown(summary: dict) -> str:
    lines = ["| duration [s] | episodes | velocity [m/s] | return | early term. [%] | rank sum |",
             "|---|---:|---:|---:|---:|---:|"]
    for d, row in summary["durations"].items():
        mark = " (chosen)" if d == summary["chosen"] else (" (highway-env's)" if d == 11 else "")
        lines.append(f"| {d}{mark} | {row['episodes']} | {row['velocity_mean']:.2f} ± {row['velocity_std']:.2f} | "
                     f"{row['return_mean']:.2f} ± {row['return_std']:.2f} | {row['early_termination_pct']:.1f} | "
                     f"{row['rank_sum']} |")
    paper = summary["paper"]
    lines.append(f"| paper, Table III (500 test episodes, 3e6 steps) | 500 | {paper['velocity_mean']:.2f} ± "
                 f"{paper['velocity_std']:.2f} | {paper['return_mean']:.2f} ± {paper['return_std']:.2f} | "
                 f"{paper['early_termination_pct']:.1f} | |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    summary = summarise()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "duration.json").write_text(json.dumps(summary, indent=2) + "\n")
    (args.out / "table.md").write_text(markdown(summary))
    print(markdown(summary), end="")
    print(f"chosen: {summary['chosen']} s ({summary['rule']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
