"""The README's "Results at a glance": DecisionPerceiver's headline rows, from the committed results files.

    python bench/glance.py            # print the tables
    python bench/glance.py --readme   # and rewrite README.md's block between README_BEGIN and README_END

Every number comes from a results file of the repository, never from a hand-typed copy:
  grid runs     bench/results/tables/runs/<run>/test.json (grid.py --budget tables), a cell once it has
                all of the budget's seeds
  study runs    bench/results/study/<plan>/<variant>__s<seed>/test.json (bench/learning_study.py), where
                the grid has no such cell, or (marked †) until the grid's cell has all its seeds
  main command  bench/results/main_command/test.json (python train.py --env roundabout, 3e6 steps)
  floors        bench/results/floors.json (bench/floors.py: fixed policies on the same test seeds)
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
import grid  # noqa: E402
import comparison  # noqa: E402  (bench/comparison.py and bench/floors.py, beside this script)
import floors  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
GRID = RESULTS / "tables"
MAIN_COMMAND = RESULTS / "main_command"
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
SCENARIOS = {
    "roundabout": {
        "heading": "**Roundabout** (roundabout-v0: 11 s, target speeds 0-16 m/s)",
        "rows": (Row("**`--preset short-horizon`**", "1e5", grid=("main", "roundabout", "decision_perceiver"),
                     headline=True),
                 Row("paper settings (this project, the `tables` grid's runs)", "1e5",
                     grid=("paper-settings", "roundabout", "decision_perceiver")),
                 Row("paper settings, the main command (seed 0, 500 test episodes)", "3e6", runs=("main_command",),
                     count_seeds=False)),
        "paper": ("3e6", "(other reward scale)"),
        "floors": ("stop and wait", "keep lane", "always faster", "random"),
    },
    "highway": {
        "heading": "**Highway** (highway-v0, the paper's Highway: 40 s, 4 lanes, 50 vehicles, target speeds 20-30 m/s)",
        "rows": (Row("**`--preset highway`**", "1e5", grid=("main", "highway", "decision_perceiver"),
                     runs=tuple(f"study/highway-confirm/gamma0.9_lanes10_anneal__s{s}" for s in (0, 1, 2)),
                     headline=True),),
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


def scenario_table(env: str, cells: dict, budget: grid.Budget, found_floors: dict) -> tuple[str, bool]:
    """One scenario's markdown table, and whether a row used the study's seeds for the grid's (†)."""
    spec = SCENARIOS[env]
    arrival = env == "intersection"
    columns = ["policy", "steps", "velocity [m/s]", "early termination [%]"] + (["arrived [%]"] if arrival else [])
    lines = [spec["heading"], "", "| " + " | ".join(columns + ["return"]) + " |",
             "|---|---|" + "---:|" * (len(columns) - 1)]
    dagger = False
    for row in spec["rows"]:
        run_dirs, stand_in = row_runs(row, cells, budget)
        if not run_dirs:
            continue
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


def readme_block(grid_dir: Path = GRID, floors_path: Path = floors.RESULTS) -> str:
    """The README's block: the floors' sources, the four tables, the † note where a row needed it."""
    budget = grid.BUDGETS["tables"]
    cells = comparison.finished_runs(grid_dir, budget)
    found_floors = floors.read_results(floors_path)
    fewer = sorted({(env, row["episodes"]) for (env, _), row in found_floors.items()
                    if row["episodes"] != budget.test_episodes})
    floors_file = floors_path.resolve().relative_to(ROOT).as_posix()
    intro = ("Rows: their runs' test.json under `bench/results/` (grid, study, main command). Floors: fixed "
             f"policies on the same test seeds (`python bench/floors.py`, `{floors_file}`"
             + "".join(f"; {n} episodes on {env}" for env, n in fewer) + ").")
    tables, dagger = [], False
    for env in SCENARIOS:
        table, stand_in = scenario_table(env, cells, budget, found_floors)
        tables.append(table)
        dagger |= stand_in
    if dagger:
        intro += (f" †: the study's runs until the grid's {len(budget.seeds)} seeds are tested (another CPU "
                  f"rounds differently: Status).")
    intro_lines = textwrap.wrap(intro, 104, break_on_hyphens=False)
    return "\n".join([README_BEGIN, *intro_lines, "", "\n\n".join(tables), README_END])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", action="store_true", help="also rewrite README.md's block")
    args = parser.parse_args(argv)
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
