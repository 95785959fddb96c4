"""The paper's comparison and ablations from a grid's files: Tables I-III beside the paper's values,
Fig. 3 with a band over seeds, Fig. 5 and the input scalability, and a verdict on each of the paper's
claims about them.

    python bench/comparison.py                       # bench/results/tables (grid.py --budget tables)
    python bench/comparison.py --grid grid/tables --out report/
    python bench/comparison.py --readme              # and README.md's results block, from the same numbers

Reads every finished run of the `tables` budget (its test.json and eval.csv, no network needed) and
writes to OUT (default: the grid folder):
  comparison.md     one table per scenario in the paper's layout: mean ± sample std (ddof 1) across seeds of each seed's
                    test mean, the best bold and the second underlined (ours ranked among ours), the
                    paper's value beside each; the roundabout also at the paper's settings; then each
                    network's one run to the paper's budget (1e6 steps on highway-v0, 3e6 on the roundabout)
  comparison.json   the same numbers, the claims below, each scenario's training wall time, and the runs
                    whose test is, episode for episode, a fixed policy's (bench/floors.py --by-seed)
  fig3_velocity.png velocity of the periodic evaluations against training steps, the four networks on
                    one plot per scenario, the line the mean over seeds and the band ± its std
  ablations.md      Fig. 5's nine against five actions and the input scalability (M = 5 ... 20 observed
                    vehicles): test tables, mean ± std across seeds
  fig5_actions.png  nine and five actions against training steps, band over seeds: the training return
                    (train.csv, as the paper's Fig. 5) of the runs that logged it, and the evaluation return
  scalability.png   test velocity and early termination against M, ± std across seeds
  claims.md         each claim the paper makes about the comparison, its number (and where the paper
                    contradicts itself, which reading is judged), ours with each difference's 95 %
                    interval (Welch's t over seeds), and a verdict: confirmed, contradicted,
                    inconclusive, not testable at this budget (with why), or not testable yet (a cell
                    it needs has fewer seeds than the budget's)
With --readme, README.md's block between README_BEGIN and README_END gets the tables, the figures and
the claims (test_all.py checks that the committed README shows what the committed runs give).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import textwrap
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import checkpoint  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import floors  # noqa: E402  (bench/floors.py, beside this script)
import grid  # noqa: E402
import own_best  # noqa: E402  (bench/own_best.py, beside this script)
import claims  # noqa: E402  (bench/claims.py and bench/intervals.py, beside this script)
from claims import _fixed_runs_named, _name, claims_table  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MODELS = grid.MODELS  # the paper's row order

# Paper Tables I-III (500 test episodes; 1e6 steps, roundabout 3e6): velocity mean, std; reward mean,
# std; early termination in %, its std.
PAPER = {
    "highway": {"deepset": (27.53, 2.233, 32.69, 6.012, 8.800, 2.830),
                "lffds": (28.07, 3.231, 32.70, 6.147, 18.02, 4.098),
                "ego_attention": (29.08, 1.538, 36.31, 6.404, 0.000, 0.000),
                "decision_perceiver": (29.25, 1.556, 34.66, 7.769, 0.000, 0.000)},
    "intersection": {"deepset": (7.014, 2.410, 4.196, 1.697, 32.60, 15.95),
                     "lffds": (7.137, 2.384, 4.330, 1.571, 33.20, 17.80),
                     "ego_attention": (6.881, 2.537, 4.547, 1.434, 27.40, 14.60),
                     "decision_perceiver": (8.243, 1.788, 4.238, 1.826, 43.20, 19.50)},
    "roundabout": {"deepset": (9.771, 3.061, 17.90, 2.623, 5.400, 2.260),
                   "lffds": (10.07, 2.814, 17.93, 2.081, 5.200, 2.202),
                   "ego_attention": (9.326, 2.592, 18.28, 1.332, 0.000, 0.000),
                   "decision_perceiver": (9.951, 2.922, 18.05, 1.960, 0.000, 0.000)},
}
# The `tables` grid's runs were trained before the roundabout became the paper's 20 s episode: every one
# of them ran highway-env's own durations, the roundabout's 11 s (envs.HIGHWAY_ENV_DURATION).
TABLES_DURATIONS = envs.HIGHWAY_ENV_DURATION
# Table III on the paper's task: the 20 s roundabout, the paper's settings, 5 seeds per network
# (python grid.py --budget tables --scenarios roundabout --preset paper --seeds 0 1 2 3 4 --no-ablations
# --out bench/results/tables_20s). With it, Table III, Fig. 3's roundabout and the roundabout's claims
# read these runs, and the tables grid's 11 s roundabout runs stay committed as highway-env's own task.
ROUNDABOUT_GRID = ROOT / "bench" / "results" / "tables_20s"
ROUNDABOUT_SEEDS = (0, 1, 2, 3, 4)
# The roundabout to the paper's 3e6 steps, one seed per network (Fig. 3's roundabout at the paper's budget):
# DecisionPerceiver's is the main command's run; the baselines' are `python train.py --env roundabout
# --model MODEL`, committed in bench/results/roundabout_3e6/MODEL once they have run.
# highway-v0 to the paper's 1e6 steps, one seed each (`python train.py --env highway --preset highway
# --model M`): the runs that answer "Ego-attention needs 5e5 steps to match DecisionPerceiver" and "DeepSet and
# LFFDS converge slower than Ego-attention".
LONG_HIGHWAY_RUNS = {"decision_perceiver": ROOT / "bench" / "results" / "highway_1e6",
                     **{m: ROOT / "bench" / "results" / f"highway_1e6_{m}" for m in ("deepset", "lffds", "ego_attention")}}
LONG_ROUNDABOUT_RUNS = {"decision_perceiver": ROOT / "bench" / "results" / "main_command",
                        **{m: ROOT / "bench" / "results" / "roundabout_3e6" / m
                           for m in ("deepset", "lffds", "ego_attention")}}
METRICS = (("velocity", "Velocity [m/s] ↑", "higher", 2, 0), ("return", "Return ↑", "higher", 2, 2),
           ("early_termination", "Early term. [%] ↓", "lower", 1, 4))


def finished_runs(grid_dir: Path, budget: grid.Budget, seeds=None, scenarios=None,
                  ablations: bool = True) -> dict[tuple, list[Path]]:
    """The run directories trained and tested in full, by cell: (group, env, model) for the comparison
    ("main", "paper-settings"), ("actions", env, action set) and ("scalability", env, M). A run that
    several groups share (nine actions at the default M) is in each of their cells. seeds, scenarios,
    ablations: the grid's (grid.build_grid's), where it ran other than the budget's."""
    cells: dict[tuple, list[Path]] = {}
    for spec in grid.build_grid(budget, seeds=seeds, scenarios=scenarios, ablations=ablations):
        run_dir = grid_dir / "runs" / spec.name
        if not grid.tested_in_full(spec, budget, run_dir):
            continue
        for group in spec.groups:
            if group == "actions":
                key = (group, spec.env, spec.actions)
            elif group == "scalability":
                key = (group, spec.env, spec.max_vehicles or envs.DEFAULT_MAX_VEHICLES[spec.env])
            else:
                key = (group, spec.env, spec.model)
            cells.setdefault(key, []).append(run_dir)
    return cells


def roundabout_runs(grid_dir: Path, budget: grid.Budget) -> dict[tuple, list[Path]]:
    """The finished runs of the 20 s roundabout grid (ROUNDABOUT_GRID's command), as the comparison's
    ("main", "roundabout", model) cells: there the paper's settings are the main runs. A run whose
    args.json names another episode length is a clear error, not a silent mix of tasks."""
    paper = dataclasses.replace(budget, presets=dict.fromkeys(budget.presets, "paper"))
    cells = finished_runs(grid_dir, paper, seeds=ROUNDABOUT_SEEDS, scenarios=("roundabout",), ablations=False)
    cells = {key: run_dirs for key, run_dirs in cells.items() if key[0] == "main"}
    for run_dirs in cells.values():
        for run_dir in run_dirs:
            duration = checkpoint.args_as_trained(json.loads((run_dir / "args.json").read_text()))["duration"]
            if duration != envs.DURATION["roundabout"]:
                raise ValueError(f"{run_dir}: a {duration} s roundabout run in the paper's "
                                 f"{envs.DURATION['roundabout']} s grid")
    return cells


def comparison_cells(grid_dir: Path, budget: grid.Budget, roundabout_grid: Path | None = None) -> tuple[dict, dict, dict]:
    """(cells, durations, seeds) of the comparison: the tables grid's runs, and with roundabout_grid (the
    20 s grid) its runs in place of the tables grid's 11 s roundabout. durations: scenario -> the episode
    length [s] its runs had; seeds: scenario -> how many training seeds a full cell has there."""
    cells = finished_runs(grid_dir, budget)
    durations, seeds = dict(TABLES_DURATIONS), dict.fromkeys(envs.SCENARIOS, len(budget.seeds))
    if roundabout_grid is not None and (roundabout_grid / "runs").is_dir():
        cells = {key: run_dirs for key, run_dirs in cells.items()
                 if not (key[0] in ("main", "paper-settings") and key[1] == "roundabout")}
        cells.update(roundabout_runs(roundabout_grid, budget))
        durations["roundabout"], seeds["roundabout"] = envs.DURATION["roundabout"], len(ROUNDABOUT_SEEDS)
    return cells, durations, seeds


def own_best_cells(out: Path, tables: Path, budget: grid.Budget, tables_20s: Path | None = None) -> tuple[dict, dict]:
    """Each network at its own best setting (bench/own_best.py: chosen on evaluation episodes among the same
    candidates for every network) on highway-v0 and the intersection, and with tables_20s (Table III's grid)
    the roundabout's check: ("own-best", scenario, model) cells of the chosen setting's finished runs on
    own_best.SEEDS, and the choices {scenario: {model: preset or None while a candidate is unfinished}}."""
    cells, chosen = {}, {}
    for scenario, models in own_best.select(out, tables, tables_20s or out / "no 20 s grid").items():
        if scenario == "roundabout" and tables_20s is None:
            continue
        for model, row in models.items():
            chosen.setdefault(scenario, {})[model] = preset = row["chosen"]
            if preset is None:
                continue
            runs = [own_best.candidate_run(own_best.seed_folder(out, scenario, preset, seed, tables, tables_20s),
                                           scenario, model, seed) for seed in own_best.SEEDS]
            runs = [d for d, seed in zip(runs, own_best.SEEDS)
                    if grid.tested_in_full(grid.RunSpec(scenario, model, seed=seed), budget, d)]
            if runs:
                cells[("own-best", scenario, model)] = runs
    return cells, chosen


def duration_note(scenario: str, durations: dict) -> str:
    """", highway-env's own 11 s episode (the paper's is 20 s)" where the runs had another episode length
    than the paper's task, else ""."""
    if durations[scenario] == envs.DURATION[scenario]:
        return ""
    return f", highway-env's own {durations[scenario]} s episode (the paper's is {envs.DURATION[scenario]} s)"


def seed_std(values, axis=None):
    """The sample std across seeds (ddof 1), the ± of every table and band here; 0 for a single seed,
    which has no spread to estimate."""
    values = np.asarray(values, dtype=float)
    count = values.shape[0] if axis == 0 else values.size
    return values.std(axis=axis, ddof=1) if count > 1 else np.zeros_like(values.mean(axis=axis))


def cell_numbers(run_dirs: list[Path]) -> dict:
    """Mean and sample std (ddof 1) across seeds of each seed's test mean (early termination in %)."""
    tests = [json.loads((d / "test.json").read_text()) for d in run_dirs]
    numbers = {"seeds": len(tests), "train_seeds": sorted(t["train_seed"] for t in tests)}
    for key, *_ in METRICS:
        scale = 100.0 if key == "early_termination" else 1.0
        per_seed = np.array([np.mean(t["per_episode"][key]) for t in tests], dtype=float) * scale
        numbers[key] = {"mean": float(per_seed.mean()), "std": float(seed_std(per_seed)), "per_seed": per_seed.tolist()}
    return numbers


def _seeds(count: int) -> str:
    return f"{count} seed" if count == 1 else f"{count} seeds"


def _with_std(text: str, row: dict, key: str, digits: int) -> str:
    """`text ± std` across seeds; a cell of one seed has no spread to show, so its mean stands alone
    (a "± 0.00" would read as seeds that agree)."""
    return f"{text} ± {row[key]['std']:.{digits}f}" if row["seeds"] > 1 else text


def _mean_curve(run_dirs: list[Path], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over seeds of one eval.csv column, on the evaluations all seeds have."""
    curves = [checkpoint.read_rows(d / "eval.csv") for d in run_dirs]
    length = min(len(c) for c in curves)
    steps = np.array([float(r["global_step"]) for r in curves[0][:length]])
    values = np.array([[float(r[column]) for r in c[:length]] for c in curves])  # (seeds, evals)
    return steps, values.mean(axis=0), seed_std(values, axis=0)


def training_curve(run_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, return) from a run's train.csv (evaluate.read_train_csv), if it has one from its first
    update on: the seeds' curves are averaged update by update."""
    columns = evaluate.read_train_csv(run_dir, from_first_update=True)
    return None if columns is None else (columns["global_step"], columns["return_mean"])


def mean_training_curve(run_dirs: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """(steps, mean, std, seeds) over the runs that have a training curve, on the updates all of them
    logged; None when none has one."""
    curves = [c for c in map(training_curve, run_dirs) if c is not None]
    if not curves:
        return None
    steps = sorted(set.intersection(*(set(c[0].tolist()) for c in curves)))
    values = np.array([[dict(zip(c[0].tolist(), c[1].tolist()))[step] for step in steps] for c in curves])
    return np.array(steps), values.mean(axis=0), seed_std(values, axis=0), len(curves)  # values: (seeds, updates)


OWN_BEST_TITLE = "each network at its own best setting"


def comparison_tables(cells: dict, durations: dict = TABLES_DURATIONS, chosen: dict | None = None) -> tuple[str, dict]:
    """One table per (group, scenario): the shared preset's ("main"), each network at its own best
    ("own-best", its setting named in the row: chosen[scenario][model]; on the roundabout a check beside
    Table III), the roundabout at the paper's settings; the numbers behind them by "group/scenario"."""
    lines, numbers = [], {}
    for group, scenario in [("main", "highway"), ("own-best", "highway"), ("main", "intersection"),
                            ("own-best", "intersection"), ("main", "roundabout"), ("paper-settings", "roundabout"),
                            ("own-best", "roundabout")]:
        rows = {model: cell_numbers(cells[(group, scenario, model)]) for model in MODELS
                if (group, scenario, model) in cells}
        if not rows:
            continue
        numbers[f"{group}/{scenario}"] = rows
        title = scenario + (" at the paper's settings" if group == "paper-settings" else "")
        if group == "main" and scenario != "roundabout" and any(("own-best", scenario, m) in cells for m in MODELS):
            title += ", every network at the shared preset (DecisionPerceiver's)"
        if group == "own-best":
            title += (f", {OWN_BEST_TITLE} (chosen on evaluation episodes; "
                      + ("a check: Table III and its claims keep the paper's settings)" if scenario == "roundabout"
                         else "the claims' rows)"))
        title += duration_note(scenario, durations)
        if group == "main" and scenario == "roundabout" and durations[scenario] == envs.DURATION[scenario]:
            title += ", the paper's settings"  # the 20 s grid's main runs
        lines += [f"**{title}**", "",
                  "| Model | seeds | " + " | ".join(f"{label} | paper" for _, label, *_ in METRICS) + " |",
                  "|---|---:|" + "---:|---:|" * len(METRICS)]
        marks = {key: evaluate._rank_marks([round(rows[m][key]["mean"], digits) for m in rows], better)
                 for key, _, better, digits, _ in METRICS}
        for index, (model, row) in enumerate(rows.items()):
            cells_text = []
            for key, _, _, digits, paper_index in METRICS:
                text = f"{row[key]['mean']:.{digits}f}"
                mark = marks[key][index]
                text = f"**{text}**" if mark == "best" else f"<u>{text}</u>" if mark == "second" else text
                paper = PAPER[scenario][model]
                cells_text += [_with_std(text, row, key, digits),
                               f"{paper[paper_index]:.{digits}f} ± {paper[paper_index + 1]:.{digits}f}"]
            name = evaluate.MODEL_DISPLAY_NAMES[model]
            if group == "own-best":
                name += f" (`{chosen[scenario][model]}`)"
            lines.append(f"| {name} | {row['seeds']} | " + " | ".join(cells_text) + " |")
        lines.append("")
    return "\n".join(lines), numbers


def long_roundabout_cells(runs: dict = LONG_ROUNDABOUT_RUNS) -> dict:
    """The roundabout's 3e6-step runs that exist (an eval.csv), as ("3e6", "roundabout", model) cells."""
    return {("3e6", "roundabout", model): [run_dir] for model, run_dir in runs.items()
            if (run_dir / "eval.csv").is_file()}


def long_highway_cells(runs: dict = LONG_HIGHWAY_RUNS) -> dict:
    """highway-v0's 1e6-step runs that exist, as ("1e6", "highway", model) cells (claims.py's 5e5-steps claim)."""
    return {("1e6", "highway", model): [run_dir] for model, run_dir in runs.items() if (run_dir / "eval.csv").is_file()}


PAPER_BUDGET_TITLE = "each network at the paper's budget, one seed each"
PAPER_BUDGET_RUNS = {"highway": LONG_HIGHWAY_RUNS, "roundabout": LONG_ROUNDABOUT_RUNS}


def paper_budget_table(runs: dict = PAPER_BUDGET_RUNS) -> tuple[str, dict]:
    """The runs to the paper's budget (highway-v0 1e6 steps, LONG_HIGHWAY_RUNS; the roundabout 3e6,
    LONG_ROUNDABOUT_RUNS), one seed per network: each tested run's test mean ± the sample std (ddof 1) over its
    test episodes (one seed has no spread over seeds to show), the paper's value beside it; below, the networks
    whose run is part-way (its eval.csv's last step) or not committed. runs: {scenario: {model: run_dir}}."""
    lines = [f"**{PAPER_BUDGET_TITLE}** (the paper's tables' budget: 1e6 steps, 3e6 on the roundabout; "
             "± is the sample std over the run's test episodes, not over seeds)", "",
             "| Scenario | Model | setting | steps | test episodes | "
             + " | ".join(f"{label} | paper" for _, label, *_ in METRICS) + " |",
             "|---|---|---|---:|---:|" + "---:|---:|" * len(METRICS)]
    numbers, waiting = {}, []
    for scenario, by_model in runs.items():
        for model in MODELS:
            run_dir = by_model.get(model)
            name = evaluate.MODEL_DISPLAY_NAMES[model]
            if run_dir is None or not (run_dir / "test.json").is_file():
                has_evaluations = run_dir is not None and (run_dir / "eval.csv").is_file()
                evaluations = checkpoint.read_rows(run_dir / "eval.csv") if has_evaluations else []
                last = int(float(evaluations[-1]["global_step"])) if evaluations else None
                where = f"part-way: {last:,} steps in its eval.csv" if last else "no run committed yet"
                waiting.append(f"{scenario} {name} ({where})")
                continue
            test = json.loads((run_dir / "test.json").read_text())
            setting = json.loads((run_dir / "args.json").read_text()).get("preset") or "paper"
            row, cells_text = {"steps": test["global_step"], "episodes": test["episodes"], "setting": setting}, []
            for key, _, _, digits, paper_index in METRICS:
                scale = 100.0 if key == "early_termination" else 1.0
                values = np.array(test["per_episode"][key], dtype=float) * scale
                row[key] = {"mean": float(values.mean()), "std": float(values.std(ddof=1))}
                paper = PAPER[scenario][model]
                ours = f"{row[key]['mean']:.{digits}f}"
                if key != "early_termination":  # (a rate of one run: its spread over 0/1 episodes says nothing more)
                    ours += f" ± {row[key]['std']:.{digits}f}"
                cells_text += [ours, f"{paper[paper_index]:.{digits}f} ± {paper[paper_index + 1]:.{digits}f}"]
            numbers.setdefault(scenario, {})[model] = row
            lines.append(f"| {scenario} | {name} | `{setting}` | {row['steps']:,} | {row['episodes']} | "
                         + " | ".join(cells_text) + " |")
    if waiting:
        lines += ["", "Still to come: " + "; ".join(waiting) + "."]
    return "\n".join(lines) + "\n", numbers


def plot_fig3(cells: dict, path: Path, durations: dict = TABLES_DURATIONS) -> Path | None:
    """Velocity of the periodic evaluations against steps: mean over seeds, band ± std across seeds; a
    last panel with the roundabout's 3e6-step runs where cells hold ("3e6", "roundabout", model)."""
    panels = [(group, s) for group, s in [("main", "highway"), ("main", "intersection"), ("main", "roundabout"),
                                          ("paper-settings", "roundabout"), ("3e6", "roundabout")]
              if any((group, s, m) in cells for m in MODELS)]
    if not panels:
        return None
    plt = evaluate._pyplot()
    figure, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for axis, (group, scenario) in zip(axes[0], panels):
        for model in MODELS:
            run_dirs = cells.get((group, scenario, model))
            if not run_dirs:
                continue
            steps, mean, std = _mean_curve(run_dirs, "velocity_mean")
            color = f"C{MODELS.index(model)}"  # one colour per network in every panel
            axis.plot(steps, mean, marker="o", markersize=3, color=color,
                      label=f"{evaluate.MODEL_DISPLAY_NAMES[model]} ({_seeds(len(run_dirs))})")
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2, color=color)
        long = group == "3e6"  # the main command and the baselines' runs to the paper's budget
        length = envs.DURATION[scenario] if long else durations[scenario]
        seconds = f" ({length} s)" if length != envs.DURATION[scenario] else ""
        axis.set_title(scenario + seconds + (", paper settings" if group == "paper-settings" else "")
                       + (", to 3e6 steps" if long else ""))
        axis.xaxis.set_major_formatter(evaluate.format_steps)
        axis.set_xlabel("training steps")
        axis.set_ylabel("evaluation velocity [m/s]")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle("Fig. 3: velocity during training (mean over seeds, band ± sample std across seeds)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def ablation_tables(cells: dict, budget: grid.Budget) -> tuple[str, dict]:
    """Fig. 5's test table (nine against five actions) and the scalability table (M observed vehicles)."""
    scenario, lines, numbers = budget.ablation_scenario, [], {}
    digits_of = {key: digits for key, _, _, digits, _ in METRICS}

    def cell_text(row, key):
        digits = digits_of[key]
        return _with_std(f"{row[key]['mean']:.{digits}f}", row, key, digits)

    actions = {a: cell_numbers(cells[("actions", scenario, a)]) for a in envs.ACTION_SETS
               if ("actions", scenario, a) in cells}
    if actions:
        numbers["actions"] = actions
        lines += [f"**Fig. 5: nine against five actions** ({scenario}, DecisionPerceiver)", "",
                  "| actions | seeds | " + " | ".join(label for _, label, *_ in METRICS) + " |",
                  "|---|---:|" + "---:|" * len(METRICS)]
        lines += [f"| {a} | {row['seeds']} | " + " | ".join(cell_text(row, key) for key, *_ in METRICS) + " |"
                  for a, row in actions.items()]
        lines.append("")
    scaling = {m: cell_numbers(cells[("scalability", scenario, m)]) for m in budget.max_vehicles_grid
               if ("scalability", scenario, m) in cells}
    if scaling:
        numbers["scalability"] = {str(m): row for m, row in scaling.items()}
        lines += [f"**Input scalability** ({scenario}, DecisionPerceiver, highway-env's traffic for every M)", "",
                  "| M | seeds | Velocity [m/s] ↑ | change against M - 5 | Early term. [%] ↓ |",
                  "|---:|---:|---:|---:|---:|"]
        for m, row in scaling.items():
            before = scaling.get(m - 5)
            change = (f"{100 * (row['velocity']['mean'] / before['velocity']['mean'] - 1):+.1f} %"
                      if before else "")
            lines.append(f"| {m} | {row['seeds']} | {cell_text(row, 'velocity')} | {change} | "
                         f"{cell_text(row, 'early_termination')} |")
        lines.append("")
    return "\n".join(lines), numbers


def plot_ablations(cells: dict, numbers: dict, budget: grid.Budget, out: Path) -> list[Path]:
    """fig5_actions.png (the training return from train.csv where runs have one, as the paper's Fig. 5,
    beside the evaluation return) and scalability.png (test against M, from ablation_tables' numbers)."""
    scenario, written = budget.ablation_scenario, []
    actions = [a for a in envs.ACTION_SETS if ("actions", scenario, a) in cells]
    scaling = [m for m in budget.max_vehicles_grid if ("scalability", scenario, m) in cells]
    plt = evaluate._pyplot() if actions or scaling else None
    if actions:
        training = {a: mean_training_curve(cells[("actions", scenario, a)]) for a in actions}
        with_training = any(curve is not None for curve in training.values())
        figure, axes = plt.subplots(1, 2 if with_training else 1, figsize=(11.0 if with_training else 6.0, 3.8),
                                    squeeze=False)
        panels = [(axes[0][-1], "evaluation return (greedy, episode sum)", "evaluations")]
        if with_training:  # the paper's Fig. 5 is this panel: the reward of the training episodes
            panels.insert(0, (axes[0][0], "training return (episodes ended in each update)", "training"))
        for axis, ylabel, kind in panels:
            for a in actions:
                run_dirs = cells[("actions", scenario, a)]
                if kind == "training":
                    if training[a] is None:
                        continue
                    steps, mean, std, seeds = training[a]
                    label = f"{a} actions (train.csv of {seeds} of {_seeds(len(run_dirs))})"
                else:
                    steps, mean, std = _mean_curve(run_dirs, "return_mean")
                    label = f"{a} actions ({_seeds(len(run_dirs))})"
                axis.plot(steps, mean, marker="o" if kind == "evaluations" else None, markersize=3, label=label)
                axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
            axis.xaxis.set_major_formatter(evaluate.format_steps)
            axis.set(xlabel="training steps", ylabel=ylabel)
            axis.grid(alpha=0.3)
            axis.legend(fontsize=8)
        figure.suptitle(f"Fig. 5: {scenario}, DecisionPerceiver, nine against five actions (mean ± std over seeds)")
        figure.tight_layout()
        figure.savefig(out / "fig5_actions.png", dpi=120)
        plt.close(figure)
        written.append(out / "fig5_actions.png")
    if scaling:
        figure, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
        for axis, key, label in ((axes[0], "velocity", "test velocity [m/s]"),
                                 (axes[1], "early_termination", "test early termination [%]")):
            rows = [numbers["scalability"][str(m)][key] for m in scaling]
            axis.errorbar(scaling, [r["mean"] for r in rows], yerr=[r["std"] for r in rows], marker="o", capsize=3)
            axis.set(xlabel="M, most vehicles observed", ylabel=label, xticks=scaling)
            axis.grid(alpha=0.3)
        figure.suptitle(f"Input scalability: {scenario}, DecisionPerceiver (mean ± std across seeds)")
        figure.tight_layout()
        figure.savefig(out / "scalability.png", dpi=120)
        plt.close(figure)
        written.append(out / "scalability.png")
    return written


README_BEGIN = "<!-- results: written by `python bench/comparison.py --readme` from bench/results/tables; not by hand -->"
README_END = "<!-- end of results -->"


FLOOR_POLICIES = ("keep lane", "always faster")


def floors_sentence(path: Path = floors.RESULTS, durations: dict = None) -> str:
    """For scale beside the tables: the fixed policies' test velocity and early termination per
    scenario, from bench/floors.py's results at the episode lengths the tables' runs had (durations,
    default TABLES_DURATIONS), "" without them. A network that learned nothing more than full throttle
    shows as exactly "always faster"."""
    durations = durations or TABLES_DURATIONS
    rows = floors.read_results(path, durations)
    parts = []
    for scenario in ("highway", "intersection", "roundabout"):
        found = {policy: rows[scenario, policy] for policy in FLOOR_POLICIES if (scenario, policy) in rows}
        scores: dict[str, list[str]] = {}  # "v m/s at e %" -> the policies that score it
        for policy, row in found.items():
            score = f"{row['velocity_mean']:.2f} m/s at {100 * row['early_termination_rate']:.1f} %"
            scores.setdefault(score, []).append(policy)
        if scores:
            label = scenario if durations[scenario] == envs.DURATION[scenario] else f"{scenario} ({durations[scenario]} s)"
            parts.append(f"{label} " + ", ".join(f"{' and '.join(policies)} {score}"
                                                    for score, policies in scores.items()))
    if not parts:
        return ""
    return (f"For scale, fixed policies (`bench/results/floors.json`, test seeds from {evaluate.TEST_SEED_OFFSET}): "
            + "; ".join(parts) + ".")


FLOORS_BY_SEED = ROOT / "bench" / "results" / "floors_by_seed.json"


def fixed_policy_runs(cells: dict, path: Path = FLOORS_BY_SEED, durations: dict = TABLES_DURATIONS) -> dict:
    """The comparison's runs whose test episodes are, episode for episode, a fixed policy's on the same
    test seeds (bench/floors.py --by-seed): {"checked": scenarios the file covers, "seeds": {scenario: the
    training seeds its rows cover}, "runs": [{group, env, model, seed, policies}]}; {} without the file. Such a
    run learned nothing a fixed policy does not do.
    durations: the cells' episode lengths per scenario; a row counts at its own (floors.row_duration)."""
    try:
        rows = json.loads(Path(path).read_text())["rows"]
    except (OSError, ValueError, KeyError):
        return {}
    rows = [r for r in rows if r["env"] in durations and floors.row_duration(r) == durations[r["env"]]]
    found = []
    for (group, env, model), run_dirs in sorted(cells.items()):
        if group not in ("main", "own-best", "paper-settings"):
            continue
        for run_dir in run_dirs:
            test = json.loads((run_dir / "test.json").read_text())
            if test.get("actions", "nine") != "nine":
                continue
            digest = floors.episodes_digest(test["per_episode"])
            policies = [r["policy"] for r in rows
                        if (r["env"], r["train_seed"], r["episodes"], r["digest"]) == (env, test["train_seed"],
                                                                                       test["episodes"], digest)]
            if policies:
                found.append({"group": group, "env": env, "model": model, "seed": test["train_seed"],
                              "policies": policies})
    seeds = {env: sorted({r["train_seed"] for r in rows if r["env"] == env}) for env in sorted({r["env"] for r in rows})}
    return {"checked": sorted(seeds), "seeds": seeds, "runs": found}


def fixed_policy_sentence(found: dict) -> str:
    """One sentence of fixed_policy_runs() for the README ("" without floors_by_seed.json)."""
    if not found:
        return ""
    named = []
    for where in dict.fromkeys(_where(run) for run in found["runs"]):
        named.append(f"{where} " + _fixed_runs_named([run for run in found["runs"] if _where(run) == where]))
    seeds = found.get("seeds", {})
    checked = [env + (f" ({_seeds_named(seeds[env])})" if seeds.get(env) else "") for env in found["checked"]]
    return (f"Runs whose test is a fixed policy's, episode for episode (`bench/results/floors_by_seed.json`, "
            f"checked on {', '.join(checked)}): " + ("; ".join(named) if named else "none") + ".")


def _seeds_named(seeds: list) -> str:
    """"seeds 0-2", "seeds 0, 3", "seed 1": the training seeds a scenario's rows cover."""
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"seeds {seeds[0]}-{seeds[-1]}"
    return "seeds " + ", ".join(map(str, seeds))


def _where(run: dict) -> str:
    return run["env"] + {"paper-settings": " at the paper's settings", "own-best": " at its own best"}.get(run["group"], "")


def own_best_sentence(chosen: dict, cells: dict, budget: grid.Budget) -> str:
    """How far bench/own_best.py is: the settings chosen and the cells with all seeds ("" without it)."""
    if not chosen:
        return ""
    pairs = [(s, m) for s, models in chosen.items() for m in models]
    picked = [(s, m) for s, m in pairs if chosen[s][m] is not None]
    full = [(s, m) for s, m in picked if len(cells.get(("own-best", s, m), [])) == len(own_best.SEEDS)]
    names = "; ".join(f"{s} " + ", ".join(f"{_name(m)} `{chosen[s][m]}`" for m in chosen[s] if chosen[s][m])
                      for s in chosen if any(chosen[s].values()))
    return (f"Each network at its own best (`bench/own_best.py`: the candidates paper, short-horizon and highway "
            f"at seed 0, the best mean return of the last two evaluations, on evaluation episodes): "
            f"{len(picked)} of {len(pairs)} settings chosen" + (f" ({names})" if names else "")
            + f", {len(full)} of them on all {len(own_best.SEEDS)} seeds; the highway and intersection claims are "
            f"judged on these rows" + ("; the roundabout's is a check, Table III keeping the paper's settings."
                                        if "roundabout" in chosen else "."))


def finished_count(cells: dict) -> int:
    """How many runs the cells hold (a run serving several cells counts once)."""
    return len({d for run_dirs in cells.values() for d in run_dirs})


def training_times(cells: dict) -> dict:
    """Per scenario, the training wall time of its finished runs in minutes: the last `wall_time_s` of
    each eval.csv (train.py's clock, summed over a resumed run's sessions, evaluations included, the
    200-episode test not). A run serving several cells counts once."""
    envs_of = {d: env for (_, env, _), run_dirs in cells.items() for d in run_dirs}  # run dir -> scenario
    minutes: dict[str, list[float]] = {}
    for run_dir, env in sorted(envs_of.items()):
        minutes.setdefault(env, []).append(grid.training_minutes(run_dir))
    return {env: {"runs": len(m), "min": min(m), "median": float(np.median(m)), "max": max(m),
                  "total_h": sum(m) / 60} for env, m in sorted(minutes.items())}


def training_times_sentence(times: dict) -> str:
    """One sentence of training_times() for the README ("" before any run has finished)."""
    if not times:
        return ""
    parts = []
    for env, t in times.items():
        runs = f"{t['runs']} run" if t["runs"] == 1 else f"{t['runs']} runs"
        each = f"{t['min']:.0f} min" if round(t["min"]) == round(t["max"]) else \
            f"{t['min']:.0f}-{t['max']:.0f} min (median {t['median']:.0f})"
        parts.append(f"{env} {runs}, {each}, {t['total_h']:.1f} h")
    total = sum(t["total_h"] for t in times.values())
    return ("Training wall time (eval.csv's last `wall_time_s`, evaluations included; one run at a time on 2 "
            "cores, many beside other jobs): " + "; ".join(parts) + f"; {total:.1f} h in all.")


def readme_block(found: dict, budget: grid.Budget, figures: dict[str, str]) -> str:
    """The results section the README shows, from results(): how far the grid is, Tables I-III and Fig. 3,
    the ablations and their figures, the claims. `figures`: file name -> path relative to the README."""
    table, ablations = found["table"], found["ablations"]
    done = finished_count({key: runs for key, runs in found["cells"].items() if key[0] != "own-best"})
    specs = grid.build_grid(budget)
    episodes = "/".join(str(n) for n in sorted({grid.test_episodes_for(spec, budget) for spec in specs}))
    runs = f"the `{budget.name}` budget's {len(specs)} runs"
    if found["durations"]["roundabout"] == envs.DURATION["roundabout"]:  # the roundabout from the 20 s grid
        specs = [s for s in specs if not (s.env == "roundabout" and set(s.groups) <= {"main", "paper-settings"})]
        total = len(specs) + len(MODELS) * len(ROUNDABOUT_SEEDS)
        runs = (f"{total} runs (the `{budget.name}` budget's, with the roundabout on the paper's "
                f"{envs.DURATION['roundabout']} s episode: {len(ROUNDABOUT_SEEDS)} seeds per network at the paper's "
                f"settings)")
    intro = (f"Finished so far: {done} of {runs}. Each row: mean ± sample "
             f"std (ddof 1) across seeds (one seed: its mean alone) of each seed's test mean ({episodes} greedy episodes, "
             f"their env seeds from {evaluate.TEST_SEED_OFFSET} + the training seed on); best bold, second "
             f"underlined, among ours; the paper's value (500 episodes after 1e6 steps, 3e6 on the roundabout) "
             f"beside it. " + floors_sentence(durations=found["durations"]) + " " + fixed_policy_sentence(found["fixed"]))
    intro += " " + own_best_sentence(found.get("chosen", {}), found["cells"], budget) + " " + \
        training_times_sentence(found["times"])
    check = f"**roundabout, {OWN_BEST_TITLE}"
    if check in table:  # the roundabout's own best, a check, is comparison_tables' last table: linked, not shown
        table = table[:table.index(check)]
    lines = [README_BEGIN, "", *textwrap.wrap(intro, 100), "", (table or "No comparison run has finished yet.").strip(), ""]
    linked = []  # comparison.md's tables after those shown here
    if "own-best/roundabout" in found["numbers"]:
        linked.append("the roundabout at each network's own best (a check; Table III keeps the paper's settings)")
    if found.get("paper_budget"):
        tested = sum(len(rows) for rows in found["paper_budget_numbers"].values())
        speeds = "; ".join(  # each scenario's tested runs, fastest first
            f"{'highway-v0' if env == 'highway' else env} " + ", ".join(
                f"{evaluate.MODEL_DISPLAY_NAMES[m]} {row['velocity']['mean']:.2f}"
                for m, row in sorted(rows.items(), key=lambda item: -item[1]["velocity"]["mean"])) + " m/s"
            for env, rows in found["paper_budget_numbers"].items() if rows)
        linked.append(f"each network's one run to the paper's budget ({tested} of "
                      f"{sum(map(len, PAPER_BUDGET_RUNS.values()))} tested; test velocities: {speeds})")
    if linked and "comparison.md" in figures:
        where = figures["comparison.md"]
        lines += [*textwrap.wrap(f"In [{where}]({where}): " + "; and ".join(linked) + ".", 100), ""]

    def figure(name: str, caption: str) -> None:
        if name in figures:
            lines.extend([f"![{caption}]({figures[name]})", ""])

    figure("fig3_velocity.png", "Fig. 3: evaluation velocity against training steps")
    if ablations and "ablations.md" in figures:
        lines.extend([f"The ablations' test tables (Fig. 5's nine against five actions, input scalability): "
                      f"[{figures['ablations.md']}]({figures['ablations.md']}).", ""])
    # the two ablation figures side by side, on one line
    pair = [f"![{caption}]({figures[name]})" for name, caption in (
        ("fig5_actions.png", "Fig. 5: training and evaluation return against training steps, nine and five actions"),
        ("scalability.png", "Input scalability: test velocity and early termination against M")) if name in figures]
    if pair:
        lines.extend([" ".join(pair), ""])
    verdicts = [c["verdict"] for c in found["claims"]]
    counts = ", ".join(f"{verdicts.count(v)} {v}" for v in dict.fromkeys(verdicts))
    where = f"[{figures['claims.md']}]({figures['claims.md']})" if "claims.md" in figures else "claims.md"
    lines += [*textwrap.wrap(f"The paper's claims, each with its 95 % interval and verdict ({counts}): {where}: "
                             "confirmed where the interval of a difference excludes 0 in the paper's direction, "
                             "contradicted where it excludes 0 the other way, inconclusive where it holds 0 "
                             "([how the intervals are made](docs/design.md#how-settings-are-chosen-and-what-is-reported)).",
                             100, break_on_hyphens=False), "", README_END]
    return "\n".join(lines)


def results(grid_dir: Path, budget: grid.Budget, roundabout_grid: Path | None = None,
            own_best_dir: Path | None = None, long_runs: bool = False) -> dict:
    """Everything comparison.py writes, computed from the grid's finished runs; with roundabout_grid (the
    20 s grid, ROUNDABOUT_GRID) the roundabout from its runs, and the 3e6-step roundabout runs beside; with
    own_best_dir (bench/own_best.py's OUT) each network at its own best on highway-v0 and the
    intersection, the rows the claims there are judged on; with long_runs the committed runs to the paper's
    budget (LONG_ROUNDABOUT_RUNS, LONG_HIGHWAY_RUNS) for Fig. 3's last panel and the claims they answer."""
    cells, durations, seeds = comparison_cells(grid_dir, budget, roundabout_grid)
    chosen, judge_on = {}, {}
    if own_best_dir is not None:
        best, chosen = own_best_cells(own_best_dir, grid_dir, budget, roundabout_grid)
        cells.update(best)
        judge_on = dict.fromkeys(own_best.JUDGED, "own-best")
    long = {**long_roundabout_cells(), **long_highway_cells()} if long_runs else {}
    table, numbers = comparison_tables(cells, durations, chosen)
    budget_table, budget_numbers = paper_budget_table() if long_runs else ("", {})
    ablations, ablation_numbers = ablation_tables(cells, budget)
    fixed = fixed_policy_runs(cells, durations=durations)
    judged = claims.claims({**numbers, **ablation_numbers}, {**cells, **long}, budget, fixed, durations, seeds,
                           judge_on, judge_seeds=len(own_best.SEEDS))
    return {"cells": cells, "long": long, "durations": durations, "seeds": seeds, "chosen": chosen, "table": table,
            "numbers": numbers, "ablations": ablations, "ablation_numbers": ablation_numbers, "claims": judged,
            "claims_md": claims_table(judged), "times": training_times(cells), "fixed": fixed,
            "paper_budget": budget_table, "paper_budget_numbers": budget_numbers}


def comparison_md(found: dict) -> str:
    """comparison.md's text: the tables of results(), then the paper's budget table where it was read."""
    return found["table"].rstrip("\n") + "\n" + ("\n" + found["paper_budget"] if found["paper_budget"] else "")


def readme_figures(out: Path) -> dict[str, str]:
    """The figures and linked tables comparison.py wrote to OUT, by name, relative to the README (OUT inside
    the repository)."""
    names = ("fig3_velocity.png", "fig5_actions.png", "scalability.png", "ablations.md", "claims.md", "comparison.md")
    return {name: (out / name).resolve().relative_to(ROOT).as_posix() for name in names if (out / name).is_file()}


def replace_readme_block(readme: str, block: str, begin: str = README_BEGIN, end: str = README_END) -> str:
    """The README text with the block between the marker lines begin and end replaced (the results block by
    default); a clear error where the two are not there once each, in order."""
    if readme.count(begin) != 1 or readme.count(end) != 1 or readme.index(begin) > readme.index(end):
        raise ValueError(f"README.md needs the line {begin!r} and, after it, {end!r}, once each")
    return readme[:readme.index(begin)] + block + readme[readme.index(end) + len(end):]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=Path, default=ROOT / "bench" / "results" / "tables",
                        help="the grid's OUT folder")
    parser.add_argument("--own-best", type=Path, default=None,
                        help="bench/own_best.py's OUT: each network at its own best on highway-v0 and the "
                             "intersection, the claims' rows there (default: own_best/ beside --grid where it "
                             "exists, bench/results/own_best for the committed runs; 'none': the shared preset's rows)")
    parser.add_argument("--roundabout-grid", type=Path, default=None,
                        help="the paper's 20 s roundabout grid, read for Table III in place of --grid's roundabout "
                             "(default: GRID_20s beside --grid where it exists, bench/results/tables_20s for the "
                             "committed runs; 'none': --grid's own)")
    parser.add_argument("--out", type=Path, default=None, help="where to write (default: the grid folder)")
    parser.add_argument("--readme", action="store_true",
                        help="also rewrite README.md's results block (OUT must be inside the repository)")
    args = parser.parse_args(argv)
    if not (args.grid / "runs").is_dir():
        parser.error(f"--grid {args.grid}: no runs/ folder there (run grid.py --budget tables --out {args.grid})")
    out = args.out or args.grid
    if args.readme and not out.resolve().is_relative_to(ROOT):
        parser.error(f"--readme: OUT {out} is outside the repository {ROOT}, so the README cannot show its figures")
    out.mkdir(parents=True, exist_ok=True)
    budget = grid.BUDGETS["tables"]
    # the default companions of a grid folder: its 20 s roundabout grid and own_best/, beside it, where they exist
    twenty, best = args.grid.parent / (args.grid.name + "_20s"), args.grid.parent / "own_best"
    roundabout_grid = args.roundabout_grid or (twenty if (twenty / "runs").is_dir() else Path("none"))
    roundabout_grid = None if str(roundabout_grid) == "none" else roundabout_grid
    if roundabout_grid is not None and not (roundabout_grid / "runs").is_dir():
        parser.error(f"--roundabout-grid {roundabout_grid}: no runs/ folder there (or 'none' for --grid's own)")
    own_best_dir = args.own_best or (best if best.is_dir() else Path("none"))
    own_best_dir = None if str(own_best_dir) == "none" else own_best_dir
    committed = args.grid.resolve() == (ROOT / "bench" / "results" / "tables").resolve()
    found = results(args.grid, budget, roundabout_grid, own_best_dir, long_runs=committed)
    cells, ablation_numbers = found["cells"], found["ablation_numbers"]
    (out / "comparison.md").write_text(comparison_md(found))
    (out / "ablations.md").write_text((found["ablations"] or "No action-set or scalability run has finished yet.")
                                      + "\n")
    (out / "comparison.json").write_text(
        json.dumps({**found["numbers"], **ablation_numbers, "paper_budget": found["paper_budget_numbers"],
                    "claims": found["claims"],
                    "training_minutes": found["times"], "fixed_policy_runs": found["fixed"]}, indent=2) + "\n")
    (out / "claims.md").write_text(found["claims_md"] + "\n")
    plot_ablations(cells, ablation_numbers, budget, out)
    figure = plot_fig3({**cells, **found["long"]}, out / "fig3_velocity.png", found["durations"])
    if args.readme:
        readme = ROOT / "README.md"
        block = readme_block(found, budget, readme_figures(out))
        try:
            text = replace_readme_block(readme.read_text(), block)
        except ValueError as error:
            parser.error(str(error))
        readme.write_text(text)
    print(found["table"])
    print(found["claims_md"])
    print(f"{finished_count(cells)} finished runs; {out / 'comparison.md'}"
          + (f", {figure}" if figure else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
