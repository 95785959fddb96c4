"""Each network at its own best setting: the candidates, the choice on evaluation episodes, the runs it needs.

    python bench/own_best.py              # the plan: each candidate's state, the grid.py commands still to run
    python bench/own_best.py --select     # choose each network's setting from the finished seed-0 candidates

The `tables` grid gave every network DecisionPerceiver's preset (chosen on DecisionPerceiver alone). Here
every network gets the same candidates, the paper's settings, `short-horizon` and `highway`, at the
`tables` budget with seed 0, on highway-v0 and the intersection, and as a check on the paper's 20 s
roundabout, where the paper's settings are the shared setting of Table III:

  candidates   OUT/<scenario>/<preset>/runs/<run>   (grid.py --budget tables --preset P --seeds 0), except
               the shared setting's, whose seed-0 runs are reused: the `tables` grid's own preset from
               bench/results/tables, the roundabout's paper settings from bench/results/tables_20s
  the rule     a candidate's score is the mean of its last two evaluations' return (eval.csv: greedy
               episodes on seeds + 10000 on, never the test seeds); the highest wins, a tie going to the
               earlier of CANDIDATES. Test episodes are not read.
  then         the chosen setting on seeds 1-4 (seed 0 is the candidate run), in the same folder: five seeds,
               the rule where a run costs 20 minutes or less (one at the `tables` budget takes about 10 here);
               seeds 1-2 of every network first, then seeds 3-4. The tables grid holds only its
               own seeds 0-2, so its preset's seeds 3-4 go to OUT/<scenario>/<preset>

Writes OUT/selection.json with --select (OUT: bench/results/own_best): per scenario and network, each
candidate's score, the chosen preset and the folder its seeds go to.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import checkpoint  # noqa: E402
import grid  # noqa: E402

OUT = ROOT / "bench" / "results" / "own_best"
TABLES = ROOT / "bench" / "results" / "tables"
TABLES_20S = ROOT / "bench" / "results" / "tables_20s"  # Table III: the 20 s roundabout at the paper's settings
CANDIDATES = ("paper", "short-horizon", "highway")  # the order also breaks ties
SCENARIOS = ("highway", "intersection", "roundabout")
JUDGED = ("highway", "intersection")  # whose claims are judged on the own-best rows; the roundabout is a check
LAST_EVALUATIONS = 2
SEEDS = (0, 1, 2, 3, 4)  # of each network's chosen setting; seed 0 is its candidate run
SEED_ROUNDS = ((1, 2), (3, 4))  # the plan's order: every network's seeds 1-2, then its seeds 3-4


def candidate_dir(out: Path, scenario: str, preset: str, tables: Path = TABLES, tables_20s: Path = TABLES_20S) -> Path:
    """The grid folder of one candidate: the shared setting's own grid where it ran already (the tables grid
    for the preset it gave every network; Table III's grid for the roundabout's paper settings, the tables
    grid's roundabout being highway-env's 11 s task)."""
    if scenario == "roundabout":
        return tables_20s if preset == "paper" else out / scenario / preset
    if preset == grid.BUDGETS["tables"].presets[scenario]:
        return tables
    return out / scenario / preset


def candidate_run(folder: Path, scenario: str, model: str, seed: int = 0) -> Path:
    return folder / "runs" / grid.RunSpec(scenario, model, seed=seed).name


def seed_folder(out: Path, scenario: str, preset: str, seed: int, tables: Path = TABLES,
                tables_20s: Path = TABLES_20S) -> Path:
    """The grid folder of one seed of a setting: candidate_dir, except that the tables grid keeps only its own
    seeds, so the further seeds of its preset go to OUT/<scenario>/<preset>."""
    folder = candidate_dir(out, scenario, preset, tables, tables_20s)
    if folder == tables and seed not in grid.BUDGETS["tables"].seeds:
        return out / scenario / preset
    return folder


def score(run_dir: Path, scenario: str) -> float | None:
    """The mean of the last LAST_EVALUATIONS evaluations' return, or None before the run has trained to
    the budget (a run still training is not scored)."""
    rows = checkpoint.read_rows(run_dir / "eval.csv") if (run_dir / "eval.csv").is_file() else []
    if not rows or int(float(rows[-1]["global_step"])) < grid.BUDGETS["tables"].steps[scenario]:
        return None
    last = rows[-LAST_EVALUATIONS:]
    return sum(float(r["return_mean"]) for r in last) / len(last)


def select(out: Path = OUT, tables: Path = TABLES, tables_20s: Path = TABLES_20S) -> dict:
    """{scenario: {model: {"scores": {preset: score or None}, "chosen": preset or None, "runs": folder}}}:
    chosen once every candidate is scored."""
    found = {}
    for scenario in SCENARIOS:
        for model in grid.MODELS:
            scores = {p: score(candidate_run(candidate_dir(out, scenario, p, tables, tables_20s), scenario, model),
                               scenario) for p in CANDIDATES}
            chosen = None
            if all(s is not None for s in scores.values()):
                chosen = max(CANDIDATES, key=lambda p: (scores[p], -CANDIDATES.index(p)))
            found.setdefault(scenario, {})[model] = {
                "scores": scores, "chosen": chosen,
                "runs": _shown(candidate_dir(out, scenario, chosen, tables, tables_20s)) if chosen else None}
    return found


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.resolve().is_relative_to(ROOT) else str(path)


def tested(folder: Path, scenario: str, model: str, seed: int) -> bool:
    """Whether that run is trained and tested to the `tables` budget (a run stopped between its training and
    its test is still due: grid.py tests it)."""
    return grid.tested_in_full(grid.RunSpec(scenario, model, seed=seed), grid.BUDGETS["tables"],
                               candidate_run(folder, scenario, model, seed))


def plan(out: Path = OUT, tables: Path = TABLES, tables_20s: Path = TABLES_20S) -> list[str]:
    """The grid.py commands still to run: on the judged scenarios the missing candidates, then the chosen
    settings' seeds 1-2; the same on the roundabout (a check); then every chosen setting's seeds 3-4."""
    chosen = select(out, tables, tables_20s)

    def command(scenario, models, preset, seeds, folder):
        return shlex.join(["python", "grid.py", "--budget", "tables", "--scenarios", scenario, "--models", *models,
                           "--preset", preset, "--seeds", *map(str, seeds), "--no-ablations", "--out", _shown(folder)])

    def candidates(scenario) -> list[str]:
        commands = []
        for preset in CANDIDATES:
            folder = candidate_dir(out, scenario, preset, tables, tables_20s)
            missing = [m for m in grid.MODELS if not tested(folder, scenario, m, 0)]
            if missing:
                commands.append(command(scenario, missing, preset, [0], folder))
        return commands

    def chosen_seeds(scenario, seeds) -> list[str]:
        commands = []
        for model, row in chosen[scenario].items():
            if row["chosen"] is None:
                continue
            by_folder = {}  # folder -> the seeds still to run there
            for seed in seeds:
                folder = seed_folder(out, scenario, row["chosen"], seed, tables, tables_20s)
                if not tested(folder, scenario, model, seed):
                    by_folder.setdefault(folder, []).append(seed)
            commands += [command(scenario, [model], row["chosen"], missing, folder)
                         for folder, missing in by_folder.items()]
        return commands

    first, then = SEED_ROUNDS
    commands = []
    for scenario in (*JUDGED, "roundabout"):
        commands += candidates(scenario) + chosen_seeds(scenario, first)
    for scenario in SCENARIOS:
        commands += chosen_seeds(scenario, then)
    return commands


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--select", action="store_true", help="write OUT/selection.json from the finished candidates")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    found = select(args.out)
    for scenario, models in found.items():
        for model, row in models.items():
            scores = ", ".join(f"{p} {'-' if s is None else f'{s:.2f}'}" for p, s in row["scores"].items())
            print(f"{scenario:>12} {model:>18}: {scores} -> {row['chosen'] or 'not yet'}")
    if args.select:
        args.out.mkdir(parents=True, exist_ok=True)
        checkpoint.write_atomic(args.out / "selection.json", json.dumps({
            "rule": f"the mean of the last {LAST_EVALUATIONS} evaluations' return (evaluation episodes), highest "
                    f"wins, ties to the earlier of {', '.join(CANDIDATES)}", "selection": found}, indent=2) + "\n")
    for command in plan(args.out):
        print(command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
