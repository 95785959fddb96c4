"""The paper's comparison from a grid's files: Tables I-III beside the paper's values, and Fig. 3 with a
band over seeds.

    python bench/comparison.py                       # bench/results/tables (grid.py --budget tables)
    python bench/comparison.py --grid grid/tables --out report/

Reads every finished run of the `tables` budget (its test.json and eval.csv, no network needed) and
writes to OUT (default: the grid folder):
  comparison.md     one table per scenario in the paper's layout: mean ± std across seeds of each seed's
                    test mean, the best bold and the second underlined (ours ranked among ours), the
                    paper's value beside each; the roundabout also at the paper's settings
  comparison.json   the same numbers
  fig3_velocity.png velocity of the periodic evaluations against training steps, the four networks on
                    one plot per scenario, the line the mean over seeds and the band ± its std
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import checkpoint  # noqa: E402
import evaluate  # noqa: E402
import grid  # noqa: E402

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
METRICS = (("velocity", "Velocity [m/s] ↑", "higher", 2, 0), ("return", "Return ↑", "higher", 2, 2),
           ("early_termination", "Early term. [%] ↓", "lower", 1, 4))


def finished_runs(grid_dir: Path, budget: grid.Budget) -> dict[tuple, list[Path]]:
    """(group, env, model) -> the run directories of that cell that are trained and tested in full."""
    cells: dict[tuple, list[Path]] = {}
    for spec in grid.build_grid(budget):
        group = "paper-settings" if "paper-settings" in spec.groups else "main" if "main" in spec.groups else None
        run_dir = grid_dir / "runs" / spec.name
        if group and grid.tested_in_full(spec, budget, run_dir):
            cells.setdefault((group, spec.env, spec.model), []).append(run_dir)
    return cells


def cell_numbers(run_dirs: list[Path]) -> dict:
    """Mean and std across seeds of each seed's test mean (early termination in %)."""
    tests = [json.loads((d / "test.json").read_text()) for d in run_dirs]
    numbers = {"seeds": len(tests), "train_seeds": sorted(t["train_seed"] for t in tests)}
    for key, *_ in METRICS:
        scale = 100.0 if key == "early_termination" else 1.0
        per_seed = np.array([np.mean(t["per_episode"][key]) for t in tests], dtype=float) * scale
        numbers[key] = {"mean": float(per_seed.mean()), "std": float(per_seed.std()), "per_seed": per_seed.tolist()}
    return numbers


def comparison_tables(cells: dict) -> tuple[str, dict]:
    lines, numbers = [], {}
    for group, scenario in [("main", s) for s in ("highway", "intersection", "roundabout")] + \
                           [("paper-settings", "roundabout")]:
        rows = {model: cell_numbers(cells[(group, scenario, model)]) for model in MODELS
                if (group, scenario, model) in cells}
        if not rows:
            continue
        numbers[f"{group}/{scenario}"] = rows
        title = scenario + (" at the paper's settings" if group == "paper-settings" else "")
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
                cells_text += [f"{text} ± {row[key]['std']:.{digits}f}",
                               f"{paper[paper_index]:.{digits}f} ± {paper[paper_index + 1]:.{digits}f}"]
            name = evaluate.MODEL_DISPLAY_NAMES[model]
            lines.append(f"| {name} | {row['seeds']} | " + " | ".join(cells_text) + " |")
        lines.append("")
    return "\n".join(lines), numbers


def plot_fig3(cells: dict, path: Path) -> Path | None:
    """Velocity of the periodic evaluations against steps: mean over seeds, band ± std across seeds."""
    panels = [(group, s) for group, s in [("main", "highway"), ("main", "intersection"), ("main", "roundabout"),
                                          ("paper-settings", "roundabout")]
              if any((group, s, m) in cells for m in MODELS)]
    if not panels:
        return None
    plt = evaluate._pyplot()
    figure, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for axis, (group, scenario) in zip(axes[0], panels):
        for model in MODELS:
            curves = [checkpoint.read_eval_rows(d / "eval.csv") for d in cells.get((group, scenario, model), [])]
            curves = [c for c in curves if c]
            if not curves:
                continue
            length = min(len(c) for c in curves)
            steps = np.array([float(r["global_step"]) for r in curves[0][:length]])
            velocity = np.array([[float(r["velocity_mean"]) for r in c[:length]] for c in curves])  # (seeds, evals)
            mean, std = velocity.mean(axis=0), velocity.std(axis=0)
            axis.plot(steps, mean, marker="o", markersize=3,
                      label=f"{evaluate.MODEL_DISPLAY_NAMES[model]} ({len(curves)} seeds)")
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
        axis.set_title(scenario + (", paper settings" if group == "paper-settings" else ""))
        axis.xaxis.set_major_formatter(evaluate.format_steps)
        axis.set_xlabel("training steps")
        axis.set_ylabel("evaluation velocity [m/s]")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle("Fig. 3: velocity during training (mean over seeds, band ± std across seeds)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Tables I-III and Fig. 3 from a tables-budget grid's files.")
    parser.add_argument("--grid", type=Path, default=ROOT / "bench" / "results" / "tables",
                        help="the grid's OUT folder")
    parser.add_argument("--out", type=Path, default=None, help="where to write (default: the grid folder)")
    args = parser.parse_args(argv)
    if not (args.grid / "runs").is_dir():
        parser.error(f"--grid {args.grid}: no runs/ folder there (run grid.py --budget tables --out {args.grid})")
    out = args.out or args.grid
    out.mkdir(parents=True, exist_ok=True)
    cells = finished_runs(args.grid, grid.BUDGETS["tables"])
    table, numbers = comparison_tables(cells)
    (out / "comparison.md").write_text(table + "\n")
    (out / "comparison.json").write_text(json.dumps(numbers, indent=2) + "\n")
    figure = plot_fig3(cells, out / "fig3_velocity.png")
    print(table)
    print(f"{sum(len(v) for v in cells.values())} finished runs; {out / 'comparison.md'}"
          + (f", {figure}" if figure else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
