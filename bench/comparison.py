"""The paper's comparison from a grid's files: Tables I-III beside the paper's values, and Fig. 3 with a
band over seeds.

    python bench/comparison.py                       # bench/results/tables (grid.py --budget tables)
    python bench/comparison.py --grid grid/tables --out report/

Reads every finished run of the `tables` budget (its test.json and eval.csv, no network needed) and
writes to OUT (default: the grid folder):
  comparison.md     one table per scenario in the paper's layout: mean ± std across seeds of each seed's
                    test mean, the best bold and the second underlined (ours ranked among ours), the
                    paper's value beside each; the roundabout also at the paper's settings
  comparison.json   the same numbers, and the claims below
  claims.md         each claim the paper makes about the comparison, its number, ours, and a verdict:
                    confirmed, not confirmed, not testable at this budget (with why), or not testable
                    yet (a cell it needs has fewer seeds than the budget's)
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


# -- the paper's claims about the comparison (§III-B, training; §III-C, test) ---------------------------

PAPER_BUDGET_COMMAND = "python grid.py --budget paper --seeds 0 1 2 --no-ablations"
CONSTANT = 1.0  # [m/s] "nearly constant velocity": the seed-mean evaluation curve stays within this range


def _name(model: str) -> str:
    return evaluate.MODEL_DISPLAY_NAMES[model]


def _best(rows: dict, key: str, better: str, digits: int) -> list[str]:
    """The models in rank order of their rounded seed mean (ties keep the paper's row order)."""
    sign = -1 if better == "higher" else 1
    return sorted(rows, key=lambda m: sign * round(rows[m][key]["mean"], digits))


def _strictly_first(rows: dict, model: str, key: str, better: str, digits: int) -> bool:
    value = round(rows[model][key]["mean"], digits)
    others = [round(rows[m][key]["mean"], digits) for m in rows if m != model]
    return all(value > o if better == "higher" else value < o for o in others)


def curve_range(run_dirs: list[Path]) -> float:
    """max - min over evaluations of the evaluation velocity, averaged over seeds first."""
    curves = [checkpoint.read_eval_rows(d / "eval.csv") for d in run_dirs]
    length = min(len(c) for c in curves)
    mean = np.mean([[float(r["velocity_mean"]) for r in c[:length]] for c in curves], axis=0)
    return float(mean.max() - mean.min())


def claims(numbers: dict, cells: dict, seeds: int) -> list[dict]:
    """Every claim of the paper about the comparison, judged on the cells that have all `seeds` seeds.
    Each: scenario, claim, paper (its number), ours, verdict, why."""
    rows_out = []

    def need(group: str, scenario: str, models) -> tuple[dict | None, str]:
        rows = numbers.get(f"{group}/{scenario}", {})
        missing = [f"{_name(m)} ({rows[m]['seeds'] if m in rows else 0} of {seeds} seeds)"
                   for m in models if m not in rows or rows[m]["seeds"] < seeds]
        return (None if missing else rows), ("waiting for " + ", ".join(missing) if missing else "")

    def add(scenario, claim, paper, group, models, judge):
        rows, waiting = need(group, scenario, models)
        if rows is None:
            rows_out.append(dict(scenario=scenario, claim=claim, paper=paper, ours="",
                                 verdict="not testable yet", why=waiting))
            return
        ours, verdict, why = judge(rows)
        rows_out.append(dict(scenario=scenario, claim=claim, paper=paper, ours=ours, verdict=verdict, why=why))

    dp, ego, ds, lf = "decision_perceiver", "ego_attention", "deepset", "lffds"
    v, r, et = ("velocity", "higher", 2), ("return", "higher", 2), ("early_termination", "lower", 1)

    def first_evaluation(rows):
        mean, std = rows[dp]["velocity"]["mean"], rows[dp]["velocity"]["std"]
        ok = mean + std >= 28.5
        return (f"{mean:.2f} ± {std:.2f} m/s (test after 1e5 steps)", "confirmed" if ok else "not confirmed",
                "28.5 m/s lies within or below our mean + its std across seeds" if ok
                else "28.5 m/s lies above our mean + its std across seeds")
    add("highway", "DecisionPerceiver drives at 28.5 m/s from the first evaluation, at 1e5 steps",
        "28.5 m/s", "main", [dp], first_evaluation)

    def ego_later(rows):
        d, e = rows[dp]["velocity"], rows[ego]["velocity"]
        ours = f"at 1e5 steps: Ego-attention {e['mean']:.2f}, DecisionPerceiver {d['mean']:.2f} m/s"
        if e["mean"] + e["std"] >= d["mean"]:
            return ours, "not confirmed", "Ego-attention matches DecisionPerceiver already at 1e5 steps"
        return (ours, "not testable at this budget",
                f"the runs end at 1e5 steps, where Ego-attention is {d['mean'] - e['mean']:.2f} m/s slower "
                f"(consistent with the claim); whether it matches by 5e5 needs `{PAPER_BUDGET_COMMAND}`")
    add("highway", "Ego-attention needs 5e5 steps to match DecisionPerceiver", "5e5 steps", "main", [dp, ego],
        ego_later)

    def top_two(rows):
        tops = {key: _best(rows, key, better, digits)[:2] for key, better, digits in (v, r, et)}
        ok = all(set(t) == {dp, ego} for t in tops.values())
        ours = "; ".join(f"{key.replace('_', ' ')}: {', '.join(_name(m) for m in t)}" for key, t in tops.items())
        return ours, "confirmed" if ok else "not confirmed", "the first two of each metric, by seed mean"
    add("highway", "DecisionPerceiver and Ego-attention rank first and second on velocity, return and early "
        "termination", "Table I", "main", MODELS, top_two)

    def gains(rows):
        d = rows[dp]
        velocity = {m: 100 * (d["velocity"]["mean"] / rows[m]["velocity"]["mean"] - 1) for m in (ds, lf)}
        ours = (f"velocity {velocity[ds]:+.1f} % against DeepSet, {velocity[lf]:+.1f} % against LFFDS; early "
                f"termination {d['early_termination']['mean']:.1f} against {rows[ds]['early_termination']['mean']:.1f}"
                f" and {rows[lf]['early_termination']['mean']:.1f} %")
        ok = all(velocity[m] > 0 and d["early_termination"]["mean"] < rows[m]["early_termination"]["mean"]
                 for m in (ds, lf))
        return ours, "confirmed" if ok else "not confirmed", \
            "confirmed when DecisionPerceiver is faster than both and terminates early less often than both"
    add("highway", "DecisionPerceiver gains 6.2 % velocity and 24.1 % early termination over DeepSet and LFFDS",
        "+6.2 % (29.25 against 27.53 m/s); 0.0 against 8.8 and 18.0 %", "main", [dp, ds, lf], gains)

    def intersection(rows):
        fastest = _best(rows, *v)
        parts = {"DecisionPerceiver fastest": _strictly_first(rows, dp, *v),
                 "LFFDS second": fastest[1] == lf and _strictly_first({m: rows[m] for m in rows if m != dp}, lf, *v),
                 "Ego-attention lowest early termination": _strictly_first(rows, ego, *et)}
        ours = (f"velocity order {', '.join(_name(m) for m in fastest)}; lowest early termination "
                f"{_name(_best(rows, *et)[0])}")
        failed = [p for p, ok in parts.items() if not ok]
        return ours, "not confirmed" if failed else "confirmed", ("fails: " + "; ".join(failed)) if failed else ""
    add("intersection", "DecisionPerceiver fastest, LFFDS second; Ego-attention lowest early termination",
        "8.24, 7.14 m/s; 27.4 %", "main", MODELS, intersection)

    def roundabout(rows):
        parts = {"DecisionPerceiver lowest early termination": _strictly_first(rows, dp, *et),
                 "DeepSet and LFFDS faster than DecisionPerceiver":
                     all(round(rows[m]["velocity"]["mean"], 2) > round(rows[dp]["velocity"]["mean"], 2)
                         for m in (ds, lf))}
        ours = "; ".join(f"{_name(m)} {rows[m]['velocity']['mean']:.2f} m/s, "
                         f"{rows[m]['early_termination']['mean']:.1f} %" for m in MODELS)
        failed = [p for p, ok in parts.items() if not ok]
        return ours, "not confirmed" if failed else "confirmed", ("fails: " + "; ".join(failed)) if failed else ""
    add("roundabout", "DecisionPerceiver safest (0 % early termination against about 5 %), the set-based "
        "networks slightly faster", "0.0 against 5.4, 5.2 %; 9.95 against 9.77, 10.07 m/s", "main", MODELS,
        roundabout)

    def constant(rows):
        ranges = {m: curve_range(cells[("paper-settings", "roundabout", m)]) for m in (ds, lf)}
        ours = "; ".join(f"{_name(m)} varies by {ranges[m]:.2f} m/s over its evaluations" for m in ranges)
        ok = all(x <= CONSTANT for x in ranges.values())
        return ours, "confirmed" if ok else "not confirmed", \
            f"nearly constant: the seed-mean evaluation velocity stays within {CONSTANT} m/s (over 1e5 steps)"
    add("roundabout", "At the paper's settings DeepSet and LFFDS keep a nearly constant velocity through "
        "training", "Fig. 3 (3e6 steps)", "paper-settings", [ds, lf], constant)
    return rows_out


def claims_table(rows: list[dict]) -> str:
    lines = ["| scenario | the paper's claim | paper | ours | verdict |", "|---|---|---|---|---|"]
    for row in rows:
        verdict = f"**{row['verdict']}**" + (f": {row['why']}" if row["why"] else "")
        lines.append(f"| {row['scenario']} | {row['claim']} | {row['paper']} | {row['ours']} | {verdict} |")
    return "\n".join(lines)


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
    budget = grid.BUDGETS["tables"]
    judged = claims(numbers, cells, seeds=len(budget.seeds))
    (out / "comparison.md").write_text(table + "\n")
    (out / "comparison.json").write_text(json.dumps({**numbers, "claims": judged}, indent=2) + "\n")
    (out / "claims.md").write_text(claims_table(judged) + "\n")
    figure = plot_fig3(cells, out / "fig3_velocity.png")
    print(table)
    print(claims_table(judged))
    print(f"{sum(len(v) for v in cells.values())} finished runs; {out / 'comparison.md'}"
          + (f", {figure}" if figure else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
