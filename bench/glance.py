"""The README's "Results at a glance": DecisionPerceiver's headline rows, from the committed results files.

    python bench/glance.py            # print the tables
    python bench/glance.py --readme   # and rewrite README.md's block between README_BEGIN and README_END

Every number comes from a results file of the repository, never from a hand-typed copy:
  grid runs     bench/results/tables/runs/<run>/test.json (grid.py --budget tables), a cell once it has
                all of the budget's seeds
  study runs    bench/results/study/<plan>/<variant>__s<seed>/test.json (bench/learning_study.py), where
                the grid has no such cell, or (marked †) until the grid's cell has all its seeds
  main command  bench/results/main_command/test.json (python train.py --env roundabout, 3e6 steps, the
                paper's 20 s roundabout; highway-env's own 11 s is docs/learning.md's)
  long run      bench/results/highway_1e6/ (python train.py --env highway --preset highway: 1e6
                steps, seed 0): its row once tested, and below the tables what its
                evaluations did, whether its early termination fell toward the paper's 0 %, and its curve
                (curve.png, drawn by --readme)
  floors        bench/results/floors.json (bench/floors.py: fixed policies on the same test seeds, at each
                table's episode length)
  paper         bench/comparison.py's PAPER (Tables I-III)
Each row: the mean over its seeds of each seed's test mean; a row of another seed count than the
budget's says how many. test_all.py checks that the README shows what these files give.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import checkpoint  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import grid  # noqa: E402
import comparison  # noqa: E402  (bench/comparison.py and bench/floors.py, beside this script)
import floors  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
GRID = RESULTS / "tables"
MAIN_COMMAND = RESULTS / "main_command"
LONG_RUN = RESULTS / "highway_1e6"  # the highway preset at the paper's highway budget, once (seed 0)
LONG_RUN_COMMAND = "python train.py --env highway --preset highway"  # its args.json (a test checks)
README_BEGIN = "<!-- glance: written by `python bench/glance.py --readme`; not by hand -->"
README_END = "<!-- end of glance -->"


@dataclass(frozen=True)
class Row:
    """One trained policy's row. grid: a cell of the `tables` grid, (group, env, model); runs: run folders
    under bench/results (used where there is no grid cell, or, marked †, until it is complete)."""

    label: str
    steps: str
    grid: tuple | None = None
    runs: tuple[str, ...] = ()
    headline: bool = False  # the scenario's preset: its velocity and early termination in bold
    count_seeds: bool = True  # say "(n seeds)" when n is not the budget's (a row naming its seed does not)


# Per scenario: heading, rows, the paper's DecisionPerceiver (steps; its return where comparable), floors.
# A table's key is its scenario, or for a second task of one scenario "<scenario>:<duration>s" (its floors
# are read at that episode length).
PAPER_ROUNDABOUT = envs.DURATION["roundabout"]
SCENARIOS = {
    "roundabout": {
        "heading": (f"**Roundabout** (roundabout-v0 for {PAPER_ROUNDABOUT} s, the paper's episode; target speeds "
                    f"0-16 m/s)"),
        "rows": (Row("**paper settings**, the main command (seed 0, 500 test episodes)", "3e6",
                     runs=("main_command",), count_seeds=False, headline=True),
                 Row("paper settings, Table III's runs (`bench/results/tables_20s`)", "1e5",
                     runs=tuple(f"tables_20s/runs/roundabout__decision_perceiver__nine__mdefault__s{s}"
                                for s in comparison.ROUNDABOUT_SEEDS))),
        "paper": ("3e6", "18.05"),
        "floors": ("stop and wait", "keep lane", "always faster", "random"),
    },
    "highway": {
        "heading": "**Highway** (highway-v0, the paper's Highway: 40 s, 4 lanes, 50 vehicles, target speeds 20-30 m/s)",
        "rows": (Row("**`--preset highway`**", "1e5", grid=("main", "highway", "decision_perceiver"),
                     runs=tuple(f"study/highway-confirm/gamma0.9_lanes10_anneal__s{s}" for s in (0, 1, 2)),
                     headline=True),
                 Row("`--preset highway`, the paper's budget (seed 0, 500 test episodes)", "1e6",
                     runs=(LONG_RUN.name,), count_seeds=False)),
        "paper": ("1e6", ""),
        "floors": ("stop and wait", "keep lane", "always faster", "random"),
    },
    "highway-fast": {
        "heading": ("**Highway-fast** (highway-fast-v0: highway-env's cheaper variant, 30 s, 3 lanes, 20 vehicles; "
                    "not in the paper)"),
        "rows": (Row("**`--preset highway`**", "1e5",
                     runs=tuple(f"study/highway-fast-screen/gamma0.9_lanes10_anneal__s{s}" for s in (0, 1, 2)),
                     headline=True),
                 Row("paper settings (this project)", "1e5",
                     runs=tuple(f"study/highway-fast-screen/paper__s{s}" for s in (0, 1)))),
        "paper": None,
        "floors": ("stop and wait", "keep lane", "always faster", "random"),
    },
    "intersection": {
        "heading": "**Intersection** (intersection-v0: 13 s, an unprotected left turn; the episode ends on arrival)",
        "rows": (Row("**`--preset short-horizon`**", "2e5", grid=("main", "intersection", "decision_perceiver"),
                     headline=True),
                 Row("paper settings (this project)", "2e5", runs=("study/intersection-screen/paper__s0",))),
        "paper": ("1e6", ""),
        # no "always faster": it is keep lane here, the ego starting at its top target speed
        "floors": ("stop and wait", "keep lane", "random"),
    },
}


def row_runs(row: Row, cells: dict, budget: grid.Budget) -> tuple[list[Path], bool]:
    """The run folders a row averages, and whether they stand in for an incomplete grid cell (†)."""
    if row.grid is not None and len(cells.get(row.grid, [])) == len(budget.seeds):
        return cells[row.grid], False
    if row.runs:
        return [RESULTS / name for name in row.runs], row.grid is not None
    return cells.get(row.grid, []), False


def seed_means(run_dirs: list[Path]) -> dict:
    """comparison.cell_numbers' seed means (velocity, return, early termination in %), and the arrival in %
    where every test recorded it."""
    numbers = comparison.cell_numbers(run_dirs)
    means = {key: numbers[key]["mean"] for key in ("velocity", "return", "early_termination")}
    tests = [json.loads((d / "test.json").read_text())["per_episode"] for d in run_dirs]
    if all("arrived" in t for t in tests):
        means["arrived"] = 100.0 * float(np.mean([np.mean(t["arrived"]) for t in tests]))
    return {**means, "seeds": numbers["seeds"]}


def _bold(values: list[str], bold: bool) -> list[str]:
    return [f"**{v}**" if bold else v for v in values]


def table_task(key: str) -> tuple[str, int]:
    """A table's scenario and episode length: "roundabout:11s" -> ("roundabout", 11)."""
    env, _, duration = key.partition(":")
    return env, int(duration[:-1]) if duration else envs.DURATION[env]


def scenario_table(key: str, cells: dict, budget: grid.Budget, floors_path: Path) -> tuple[str, bool]:
    """One table's markdown, and whether a row used the study's seeds for the grid's (†)."""
    spec = SCENARIOS[key]
    env, duration = table_task(key)
    found_floors = floors.read_results(floors_path, {**envs.DURATION, env: duration})
    arrival = env == "intersection"
    columns = ["policy", "steps", "velocity [m/s]", "early termination [%]"] + (["arrived [%]"] if arrival else [])
    lines = [spec["heading"], "", "| " + " | ".join(columns + ["return"]) + " |",
             "|---|---|" + "---:|" * (len(columns) - 1)]
    dagger = False
    for row in spec["rows"]:
        run_dirs, stand_in = row_runs(row, cells, budget)
        if not run_dirs or not all((d / "test.json").is_file() for d in run_dirs):
            continue  # a run still training (the long run) has its row once it is tested
        dagger |= stand_in
        numbers = seed_means(run_dirs)
        velocity, early = _bold([f"{numbers['velocity']:.2f}", f"{numbers['early_termination']:.1f}"], row.headline)
        if row.count_seeds and numbers["seeds"] != len(budget.seeds):
            velocity += f" ({numbers['seeds']} seed{'s' if numbers['seeds'] > 1 else ''})"
        values = [row.label + (" †" if stand_in else ""), row.steps, velocity, early]
        values += [f"{numbers['arrived']:.1f}" if "arrived" in numbers else ""] if arrival else []
        lines.append("| " + " | ".join(values + [f"{numbers['return']:.2f}"]) + " |")
    if spec["paper"]:
        steps, paper_return = spec["paper"]
        velocity, _, _, _, early, _ = comparison.PAPER[env]["decision_perceiver"]
        values = ["paper, DecisionPerceiver", steps, f"{velocity:.2f}", f"{early:.1f}"] + ([""] if arrival else [])
        lines.append("| " + " | ".join(values + [paper_return]) + " |")
    policies = [p for p in spec["floors"] if (env, p) in found_floors]
    if policies:
        def joined(key, scale, digits):
            return " / ".join(f"{found_floors[(env, p)][key] * scale:.{digits}f}" for p in policies)
        values = [f"floor: {' / '.join(policies)}", "—", joined("velocity_mean", 1, 2),
                  joined("early_termination_rate", 100, 1)]
        values += [joined("arrival_rate", 100, 1)] if arrival else []
        lines.append("| " + " | ".join(values + [joined("return_mean", 1, 2)]) + " |")
    return "\n".join(lines), dagger


def long_run_numbers(run_dir: Path, short_runs: list[Path]) -> dict | None:
    """What the long run's files say: steps so far, wall time, CPUs, its evaluations (step, velocity,
    early termination in %), its test (once run), whether it has a policy.pt, and the short-budget runs it is set against (their
    seed-mean early termination and its std across seeds, in %); None before its first evaluation."""
    eval_rows, train_rows = (checkpoint.read_rows(run_dir / name) for name in ("eval.csv", "train.csv"))
    if not eval_rows:
        return None
    evaluations = [{"step": int(float(r["global_step"])), "velocity": float(r["velocity_mean"]),
                    "early_termination": 100 * float(r["early_termination_rate"]), "episodes": int(r["episodes"])}
                   for r in eval_rows]
    # the later of the last evaluation and the last update (train.py writes both, evaluations included)
    last = [rows[-1] for rows in (eval_rows, train_rows) if rows]
    numbers = {"args": json.loads((run_dir / "args.json").read_text()), "evaluations": evaluations,
               "steps": max(int(float(row["global_step"])) for row in last),
               "wall_time_h": max(float(row["wall_time_s"]) for row in last) / 3600,
               "cpus": sorted({m["cpu"] for m in json.loads((run_dir / "machine.json").read_text())}),
               "policy": (run_dir / "policy.pt").is_file()}
    if (run_dir / "test.json").is_file():
        test = json.loads((run_dir / "test.json").read_text())
        numbers["test"] = {"episodes": test["episodes"], "velocity": test["velocity_mean"],
                           "early_termination": 100 * test["early_termination_rate"]}
    if short_runs:
        short = comparison.cell_numbers(short_runs)["early_termination"]
        numbers["short"] = {"seeds": len(short_runs), "mean": short["mean"], "std": short["std"],
                            "steps": SCENARIOS["highway"]["rows"][0].steps}
    return numbers


def falls_toward_zero(numbers: dict) -> bool | None:
    """The verdict on the long run: its early termination fell with the longer budget when its test lies
    below the short-budget runs' seed mean minus their std across seeds; None until both are known."""
    if "test" not in numbers or "short" not in numbers:
        return None
    return numbers["test"]["early_termination"] < numbers["short"]["mean"] - numbers["short"]["std"]


def long_run_text(numbers: dict, run_name: str, paper_early: float) -> str:
    """The paragraph below the tables on the long run, from long_run_numbers()."""
    args, evaluations = numbers["args"], numbers["evaluations"]
    total, done = args["total_timesteps"], numbers["steps"] >= args["total_timesteps"]
    velocities = [e["velocity"] for e in evaluations]
    early = [e["early_termination"] for e in evaluations]
    first, latest = evaluations[0], evaluations[-1]
    text = (f"**{args['env'].capitalize()} at the paper's budget.** `{LONG_RUN_COMMAND}` ({total:,} steps, "
            f"seed {args['seed']}), run here once (`bench/results/{run_name}/`): "
            + (f"{numbers['steps']:,} steps" if done else f"so far {numbers['steps']:,} of {total:,} steps")
            + f" in {numbers['wall_time_h']:.1f} h on {', '.join(numbers['cpus'])}. Its {len(evaluations)} "
            f"evaluations ({first['episodes']} greedy episodes every {args['eval_every']:,} steps) drove "
            f"{min(velocities):.2f}-{max(velocities):.2f} m/s and ended early in {min(early):.1f}-{max(early):.1f} "
            f"% of episodes ({first['early_termination']:.1f} % at {first['step']:,} steps, "
            f"{latest['early_termination']:.1f} % at {latest['step']:,}).")
    if "test" in numbers:
        test = numbers["test"]
        text += (f" Test (`python evaluate.py bench/results/{run_name} --episodes {test['episodes']}`): "
                 f"{test['velocity']:.2f} m/s, {test['early_termination']:.1f} % early termination, against ")
        if short := numbers.get("short"):
            text += (f"the preset's {short['mean']:.1f} ± {short['std']:.1f} % after {short['steps']} steps "
                     f"({short['seeds']} seeds) and ")
        text += f"the paper's {paper_early:.0f} %."
    verdict = falls_toward_zero(numbers)
    if verdict is not None:
        answer = "no" if not verdict else ("yes" if numbers["test"]["early_termination"] <= paper_early
                                           else "yes, but not to it")
        text += (f" Does early termination fall toward {paper_early:.0f} % with the paper's budget (the test "
                 f"below that mean minus its std)? **{answer}**.")
    if done and numbers["policy"]:
        text += f" `python evaluate.py bench/results/{run_name} --episodes 20 --video 1` plays its network."
    return text


def plot_long_run(numbers: dict, path: Path, paper: tuple[float, float]) -> Path:
    """curve.png: the long run's evaluation velocity and early termination against steps, its test as a
    point at its last step, the paper's values and the short runs' early termination as lines."""
    plt = evaluate._pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(11.0, 3.6))
    steps = [e["step"] for e in numbers["evaluations"]]
    panels = ((axes[0], "velocity", paper[0], "evaluation velocity [m/s]"),
              (axes[1], "early_termination", paper[1], "evaluation early termination [%]"))
    for axis, key, paper_value, ylabel in panels:
        axis.plot(steps, [e[key] for e in numbers["evaluations"]], marker="o", markersize=3, label="evaluations")
        if "test" in numbers:
            axis.plot([numbers["steps"]], [numbers["test"][key]], marker="*", markersize=10, linestyle="none",
                      color="black", label=f"test ({numbers['test']['episodes']} episodes)")
        axis.axhline(paper_value, color="black", linestyle="--", linewidth=1, label="paper, after 1e6 steps")
        axis.xaxis.set_major_formatter(evaluate.format_steps)
        axis.set_xlabel("training steps")
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
    if short := numbers.get("short"):
        axes[1].axhspan(short["mean"] - short["std"], short["mean"] + short["std"], color="tab:orange", alpha=0.2,
                        label=f"the preset after 1e5 steps ({short['seeds']} seeds, mean ± std)")
    axes[1].legend(fontsize=7)
    args = numbers["args"]
    figure.suptitle(f"{args['env']}, --preset {args['preset']}, seed {args['seed']}, "
                    f"to {args['total_timesteps']:,} steps")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def long_run(cells: dict, run_dir: Path = LONG_RUN) -> tuple[dict | None, str]:
    """(numbers, paragraph) of the long run, set against the highway table's 1e5-step preset row (cells:
    comparison.finished_runs of the grid)."""
    budget = grid.BUDGETS["tables"]
    short_runs, _ = row_runs(SCENARIOS["highway"]["rows"][0], cells, budget)
    numbers = long_run_numbers(run_dir, short_runs) if run_dir.is_dir() else None
    if numbers is None:
        return None, ""
    paper_early = comparison.PAPER["highway"]["decision_perceiver"][4]
    return numbers, long_run_text(numbers, run_dir.name, paper_early)


def readme_block(grid_dir: Path = GRID, floors_path: Path = floors.RESULTS, run_dir: Path = LONG_RUN) -> str:
    """The README's block: the floors' sources, the four tables, the † note where a row needed it, the long
    run's paragraph and curve."""
    budget = grid.BUDGETS["tables"]
    cells = comparison.finished_runs(grid_dir, budget)
    found_floors = [(key, row) for key in SCENARIOS for (env, _), row in
                    floors.read_results(floors_path, dict([table_task(key)])).items()]
    fewer = sorted({(key, row["episodes"]) for key, row in found_floors if row["episodes"] != budget.test_episodes})
    floors_file = floors_path.resolve().relative_to(ROOT).as_posix()
    intro = ("Rows: their runs' test.json under `bench/results/` (grid, study, main command, highway_1e6). "
             f"Floors: fixed policies on the same test seeds (`python bench/floors.py`, `{floors_file}`"
             + "".join(f"; {n} episodes on {env}" for env, n in fewer) + ").")
    tables, dagger = [], False
    for key in SCENARIOS:
        table, stand_in = scenario_table(key, cells, budget, floors_path)
        tables.append(table)
        dagger |= stand_in
    if dagger:
        intro += (f" †: the study's runs until the grid's {len(budget.seeds)} seeds are tested (another CPU "
                  f"rounds differently: Status).")
    intro_lines = textwrap.wrap(intro, 104, break_on_hyphens=False)
    lines = [README_BEGIN, *intro_lines, "", "\n\n".join(tables)]
    _, paragraph = long_run(cells, run_dir)
    if paragraph:
        lines += ["", *textwrap.wrap(paragraph, 104, break_on_hyphens=False)]
        if (run_dir / "curve.png").is_file():
            lines += ["", f"![{run_dir.name}: evaluations against training steps]"
                          f"({(run_dir / 'curve.png').resolve().relative_to(ROOT).as_posix()})"]
    return "\n".join(lines + [README_END])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", action="store_true", help="also rewrite README.md's block")
    args = parser.parse_args(argv)
    if args.readme and (numbers := long_run(comparison.finished_runs(GRID, grid.BUDGETS["tables"]))[0]):
        paper = comparison.PAPER["highway"]["decision_perceiver"]
        plot_long_run(numbers, LONG_RUN / "curve.png", (paper[0], paper[4]))
    block = readme_block()
    if args.readme:
        readme = ROOT / "README.md"
        try:
            text = comparison.replace_readme_block(readme.read_text(), block, README_BEGIN, README_END)
        except ValueError as error:
            parser.error(str(error))
        readme.write_text(text)
    print(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
