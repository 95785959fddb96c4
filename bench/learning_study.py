"""The learning study: train.py on the paper's tasks, one change from the paper's settings at a time.

    python bench/learning_study.py --plan roundabout-screen           # run (or continue) every run of a plan
    python bench/learning_study.py --plan roundabout-screen --seeds 0 # only its seed-0 runs
    python bench/learning_study.py --plan roundabout-screen --list    # what it holds and what is done
    python bench/learning_study.py --plan roundabout-screen --collect # results.csv from finished runs
    python bench/learning_study.py --compare-sb3                      # train.py against SB3: sb3_vs_train.*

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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "study"  # --results moves it (e.g. when running a frozen copy of the code)

# an observation change, not a task change: y and Δy in units of 10 m instead of 100 m, so the highway's
# 4 m lanes lie 0.4 apart in the network's input instead of 0.04 (the runs used --env-config; the same
# observations as --position-scale 100 10)
LANES10 = ["--env-config", '{"position_scale": [100, 10]}']

# variant name -> train.py flags on top of the paper's settings (one change each)
VARIANTS = {
    "paper": [],
    "gamma0.8": ["--gamma", "0.8"],
    "gamma0.9": ["--gamma", "0.9"],
    "gamma0.85": ["--gamma", "0.85"],
    "ent0.01": ["--ent-coef", "0.01"],
    "envs2": ["--n-envs", "2"],
    "lr5e-4": ["--learning-rate", "5e-4"],  # highway-env's own PPO example
    "anneal_lr": ["--anneal-lr"],
    "vf0.5": ["--vf-coef", "0.5"],
    "adv_batch": ["--norm-adv-scope", "batch"],  # advantages normalised once per batch, not per minibatch
    "lanes10": LANES10,
    # two changes, each screened alone first: a shorter horizon's speed with lanes10's safety
    "gamma0.8_lanes10": ["--gamma", "0.8", *LANES10],
    "gamma0.85_lanes10": ["--gamma", "0.85", *LANES10],
    "gamma0.9_lanes10": ["--gamma", "0.9", *LANES10],
    "gamma0.925_lanes10": ["--gamma", "0.925", *LANES10],  # between γ 0.9 + lanes10 (fast) and lanes10 (safe)
    # three changes: γ 0.9 + lanes10's speed, with the annealed learning rate that cut the paper's crashes
    "gamma0.9_lanes10_anneal": ["--gamma", "0.9", *LANES10, "--anneal-lr"],
    # the same with γ 0.925: the highway preset's highway-v0 speed has room to spare, its crashes are its own
    # lane changes, and a longer horizon drove slower and safer on highway-fast (on highway-v0, seed 0: slower
    # and crashier, 26.37 m/s at 16.5 %)
    "gamma0.925_lanes10_anneal": ["--gamma", "0.925", *LANES10, "--anneal-lr"],
    # not train.py: Stable-Baselines3 PPO with the same network and settings (bench/sb3_train.py)
    "sb3": None,
}

# plan -> (env, steps, eval_every, eval_episodes, test_episodes, [(variant, seed), ...]) in run order:
# every variant's first seed before any second seed, so a cut-short plan still screens every variant.
PLANS = {
    "roundabout-screen": ("roundabout", 100_000, 25_000, 50, 200,
                          [(v, s) for s in (0, 1) for v in ("gamma0.8", "paper", "ent0.01")] + [("gamma0.8", 2), ("paper", 2)]),
    "highway-fast-screen": ("highway-fast", 100_000, 25_000, 50, 200,
                            [(v, s) for s in (0, 1) for v in ("gamma0.8", "paper", "ent0.01", "gamma0.9")]
                            + [("gamma0.85", 0), ("gamma0.85", 1)]
                            + [(v, s) for s in (0, 1) for v in ("lr5e-4", "anneal_lr", "vf0.5", "lanes10")]
                            + [(v, 0) for v in ("gamma0.8_lanes10", "gamma0.85_lanes10", "gamma0.9_lanes10")]
                            + [("gamma0.9_lanes10", 1), ("gamma0.925_lanes10", 0), ("adv_batch", 0), ("adv_batch", 1),
                               ("gamma0.925_lanes10", 1), ("gamma0.925_lanes10", 2), ("gamma0.8_lanes10", 1),
                               ("gamma0.85_lanes10", 1), ("gamma0.9_lanes10_anneal", 0), ("gamma0.9_lanes10_anneal", 1),
                               ("gamma0.9_lanes10_anneal", 2), ("gamma0.9_lanes10_anneal", 3), ("envs2", 0),
                               ("envs2", 1)]),
    # highway-v0: the highway preset's seeds (the highway-fast winner), γ 0.925 + lanes10 (the safer side of the
    # highway-fast frontier), a first look at γ 0.9, and the preset with γ 0.925 (slower, to crash less)
    "highway-confirm": ("highway", 100_000, 25_000, 50, 200,
                        [("gamma0.9", 0), ("gamma0.925_lanes10", 0), ("gamma0.9", 1), ("gamma0.9", 2),
                         ("gamma0.925_lanes10", 1), ("gamma0.925_lanes10", 2), ("gamma0.9_lanes10_anneal", 0),
                         ("gamma0.9_lanes10_anneal", 1), ("gamma0.9_lanes10_anneal", 2),
                         ("gamma0.925_lanes10_anneal", 0), ("gamma0.925_lanes10_anneal", 1),
                         ("gamma0.925_lanes10_anneal", 2)]),
    # highway-v0 for twice the budget: do the highway preset's crashes fall with more training? (the
    # paper trained 1e6 steps); its learning rate anneals over the 2e5 steps
    "highway-long": ("highway", 200_000, 25_000, 50, 200, [("gamma0.9_lanes10_anneal", 0)]),
    # the intersection: the short-horizon preset's seeds and one seed of the paper's settings
    "intersection-screen": ("intersection", 200_000, 50_000, 50, 200,
                            [("gamma0.8", 0), ("gamma0.8", 1), ("paper", 0), ("gamma0.8", 2)]),
    "roundabout-sb3": ("roundabout", 100_000, 25_000, 50, 200, [("sb3", 0), ("sb3", 1), ("sb3", 2)]),
    "highway-fast-sb3": ("highway-fast", 100_000, 25_000, 50, 200, [("sb3", 0), ("sb3", 1)]),
}


def run_dir(plan: str, variant: str, seed: int) -> Path:
    return RESULTS / plan / f"{variant}__s{seed}"


def status(directory: Path, steps: int | None = None) -> str:
    """done (tested), trained (its budget reached, not tested yet), started (a checkpoint to resume) or todo."""
    if (directory / "test.json").exists():
        return "done"
    curve = read_eval_csv(directory)
    if steps is not None and curve is not None and curve["global_step"][-1] >= steps:
        return "trained"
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
    state = status(directory, steps)
    if state == "trained":
        command = None
    elif state == "started":
        command = ["train.py", "--resume", str(directory), *common]
    else:
        command = ["train.py", "--env", env, "--seed", str(seed), "--run-dir", str(directory),
                   "--eval-every", str(eval_every), "--eval-episodes", str(eval_episodes),
                   *VARIANTS[variant], *common]
    if command is not None:
        print("$ python", " ".join(command), flush=True)
        subprocess.run([sys.executable, *command], cwd=ROOT, check=True)
    evaluate = ["evaluate.py", str(directory), "--episodes", str(test_episodes),
                "--out", str(RESULTS / plan / "_report")]
    print("$ python", " ".join(evaluate), flush=True)
    subprocess.run([sys.executable, *evaluate], cwd=ROOT, check=True)


PAPER_FINAL = {  # the paper's DecisionPerceiver, 500 test episodes: (velocity m/s, early termination %)
    "highway": (29.25, 0.0), "intersection": (8.24, 43.2), "roundabout": (9.95, 0.0),
}
SEED_STYLES = ("-", "--", ":", (0, (3, 1, 1, 1, 1, 1)))  # seed 0 solid, 1 dashed, 2 dotted, 3 dash-dot-dot
# the variants that train.py's presets name: short-horizon = gamma0.8, highway = gamma0.9_lanes10_anneal
PRESET_VARIANTS = ("gamma0.9_lanes10_anneal", "gamma0.8")
FLOOR_STYLES = {"keep lane": ":", "stop and wait": "--", "always faster": "-."}


def read_eval_csv(directory: Path) -> dict[str, np.ndarray] | None:
    path = directory / "eval.csv"
    if not path.is_file():
        return None
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]} if rows else None


def read_floors(env: str) -> dict[str, dict]:
    path = RESULTS.parent / "floors.json"
    if not path.is_file():
        return {}
    return {row["policy"]: row for row in json.loads(path.read_text())["rows"] if row["env"] == env}


def collect(plan: str) -> Path:
    """results.csv (one row per finished run), results.md (one row per variant, mean over its seeds)
    and curves.png (periodic evaluations of every run, with the floors and the paper's final value)."""
    env, steps, *_ , runs = PLANS[plan]
    rows = []
    for variant, seed in runs:
        directory = run_dir(plan, variant, seed)
        if status(directory) != "done":
            continue
        test = json.loads((directory / "test.json").read_text())
        curve = read_eval_csv(directory)
        rows.append({"variant": variant, "seed": seed,
                     **{k: v for k, v in test.items() if not isinstance(v, (list, dict))},
                     "wall_time_s": None if curve is None else float(curve["wall_time_s"][-1])})
    out = RESULTS / plan / "results.csv"
    if not rows:
        return out
    fields = list(dict.fromkeys(k for row in rows for k in row))
    with open(out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)

    lines = [f"# {plan}: {env}, {steps:.0e} steps per run, test on {rows[0]['episodes']} greedy episodes",
             "", "| variant | seeds | velocity m/s (per seed) | early termination % (per seed) | return | wall min |",
             "|---|---|---|---|---:|---:|"]
    for variant in dict.fromkeys(v for v, _ in runs):
        done = [row for row in rows if row["variant"] == variant]
        if not done:
            continue
        velocity = [row["velocity_mean"] for row in done]
        early = [100 * row["early_termination_rate"] for row in done]
        walls = [row["wall_time_s"] for row in done if row["wall_time_s"] is not None]
        lines.append(f"| {variant} | {', '.join(str(row['seed']) for row in done)} "
                     f"| **{np.mean(velocity):.2f}** ({', '.join(f'{v:.2f}' for v in velocity)}) "
                     f"| **{np.mean(early):.1f}** ({', '.join(f'{e:.1f}' for e in early)}) "
                     f"| {np.mean([row['return_mean'] for row in done]):.2f} "
                     f"| {np.mean(walls) / 60 if walls else float('nan'):.0f} |")
    floors = read_floors(env)
    if floors:
        lines += ["", "Floors (bench/floors.py, same test seeds): " + "; ".join(
            f"{name} {row['velocity_mean']:.2f} m/s, {100 * row['early_termination_rate']:.1f} %"
            for name, row in floors.items())]
    (RESULTS / plan / "results.md").write_text("\n".join(lines) + "\n")
    plot_curves(plan, env, floors)
    return out


def label_axes(speed_axis, early_axis, title: str | None = None, legend: bool = True) -> None:
    """The two panels of every curve figure: velocity and early termination against training steps."""
    from matplotlib.ticker import EngFormatter

    for axis, label in ((speed_axis, "average velocity [m/s]"), (early_axis, "early termination [%]")):
        if title:
            axis.set_title(title, fontsize=9)
        axis.set_xlabel("training steps")
        axis.set_ylabel(label)
        axis.xaxis.set_major_formatter(EngFormatter(sep=""))  # 25k, 50k, not 2500050000
        axis.grid(alpha=0.3)
    if legend:
        speed_axis.legend(fontsize=7)


def plot_curves(plan: str, env: str, floors: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (speed_axis, early_axis) = plt.subplots(1, 2, figsize=(13, 4))
    # One colour per variant of the plan: tab20's strong colours before its light ones, the presets'
    # variants first and drawn thicker; tab20's greys are left to the floors.
    tab20 = plt.get_cmap("tab20").colors  # ten (strong, light) pairs; pair 7 is grey
    palette = [c for k, c in enumerate(tab20[0::2]) if k != 7] + [c for k, c in enumerate(tab20[1::2]) if k != 7]
    in_plan = list(dict.fromkeys(v for v, _ in PLANS[plan][5]))
    ordered = [v for v in PRESET_VARIANTS if v in in_plan] + [v for v in in_plan if v not in PRESET_VARIANTS]
    colours = dict(zip(ordered, palette))
    for variant, seed in PLANS[plan][5]:
        curve = read_eval_csv(run_dir(plan, variant, seed))
        if curve is None:
            continue
        label = variant if seed == min(s for v, s in PLANS[plan][5] if v == variant) else None
        style = dict(color=colours[variant], marker="o", markersize=3, linestyle=SEED_STYLES[seed % len(SEED_STYLES)],
                     linewidth=2.5 if variant in PRESET_VARIANTS else 1.5)
        speed_axis.plot(curve["global_step"], curve["velocity_mean"], label=label, **style)
        early_axis.plot(curve["global_step"], 100 * curve["early_termination_rate"], **style)
    for name, row in floors.items():
        if name in FLOOR_STYLES:
            speed_axis.axhline(row["velocity_mean"], color="grey", linestyle=FLOOR_STYLES[name], linewidth=1,
                               label=f"floor: {name}")
            early_axis.axhline(100 * row["early_termination_rate"], color="grey", linestyle=FLOOR_STYLES[name],
                               linewidth=1)
    if env in PAPER_FINAL:
        speed_axis.axhline(PAPER_FINAL[env][0], color="black", linewidth=1.5, label="paper, final test")
        early_axis.axhline(PAPER_FINAL[env][1], color="black", linewidth=1.5)
    label_axes(speed_axis, early_axis, legend=False)  # beside the panels: a dozen variants would cover the curves
    figure.legend(*speed_axis.get_legend_handles_labels(), loc="center right", fontsize=7)
    figure.suptitle(f"{plan}: greedy evaluations during training (seed 0 solid, 1 dashed, 2 dotted, 3 dash-dot-dot)")
    figure.tight_layout(rect=(0, 0, 0.88, 1))
    figure.savefig(RESULTS / plan / "curves.png", dpi=110)
    plt.close(figure)


SB3_COMPARISON = {"roundabout": ("roundabout-screen", "roundabout-sb3"),
                  "highway-fast": ("highway-fast-screen", "highway-fast-sb3")}
# train.py's paper-settings roundabout runs are the comparison grid's: the study's own (roundabout-screen/
# paper__s*) were trained on the earlier machine's CPU, and a rerun on today's gives other runs
# (bench/results/tables/rerun_paper_s0/README.md), of today's code and of the study's commit alike.
TABLES_RUNS = ROOT / "bench" / "results" / "tables" / "runs"
TRAIN_PY_RUNS = {"roundabout": {seed: TABLES_RUNS / f"roundabout__decision_perceiver__nine__mdefault__s{seed}__paper"
                                for seed in (0, 1, 2)}}


def sb3_comparison_runs(env: str) -> list[tuple[str, str, dict[int, Path]]]:
    """(learner, colour, {seed: run directory}) of train.py and SB3 at the paper's settings on env."""
    train_plan, sb3_plan = SB3_COMPARISON[env]
    study = {learner: {seed: run_dir(plan, variant, seed) for v, seed in PLANS[plan][5] if v == variant}
             for learner, plan, variant in (("train.py", train_plan, "paper"), ("SB3", sb3_plan, "sb3"))}
    return [("train.py", "tab:blue", TRAIN_PY_RUNS.get(env, study["train.py"])), ("SB3", "tab:red", study["SB3"])]


def compare_sb3() -> Path:
    """sb3_vs_train.png and .md: train.py and Stable-Baselines3 PPO with the same network, envs and the
    paper's settings, every finished seed of each, on each scenario of SB3_COMPARISON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(len(SB3_COMPARISON), 2, figsize=(11, 3.6 * len(SB3_COMPARISON)), squeeze=False)
    lines = ["# train.py against Stable-Baselines3 PPO: same network, envs and paper settings, 1e5 steps",
             "", "| scenario | learner | seeds | velocity m/s (per seed) | early termination % (per seed) |",
             "|---|---|---|---|---|"]
    for env, (speed_axis, early_axis) in zip(SB3_COMPARISON, axes):
        for learner, colour, runs in sb3_comparison_runs(env):
            tests = []
            for seed, directory in sorted(runs.items()):
                curve = read_eval_csv(directory)
                if curve is None or status(directory) != "done":
                    continue
                tests.append((seed, json.loads((directory / "test.json").read_text())))
                style = dict(color=colour, marker="o", markersize=3, linestyle=SEED_STYLES[seed % len(SEED_STYLES)])
                label = f"{learner} seed {seed}"
                speed_axis.plot(curve["global_step"], curve["velocity_mean"], label=label, **style)
                early_axis.plot(curve["global_step"], 100 * curve["early_termination_rate"], **style)
            if tests:
                velocity = [t["velocity_mean"] for _, t in tests]
                early = [100 * t["early_termination_rate"] for _, t in tests]
                source = ", the comparison grid's runs" if env in TRAIN_PY_RUNS and learner == "train.py" else ""
                lines.append(f"| {env} | {learner}{source} | {', '.join(str(s) for s, _ in tests)} "
                             f"| **{np.mean(velocity):.2f}** ({', '.join(f'{v:.2f}' for v in velocity)}) "
                             f"| **{np.mean(early):.1f}** ({', '.join(f'{e:.1f}' for e in early)}) |")
        label_axes(speed_axis, early_axis, title=env)
    figure.suptitle("train.py (blue) against SB3 PPO (red), paper settings: greedy evaluations of 50 episodes")
    figure.tight_layout()
    figure.savefig(RESULTS / "sb3_vs_train.png", dpi=110)
    plt.close(figure)
    (RESULTS / "sb3_vs_train.md").write_text("\n".join(lines) + "\n")
    return RESULTS / "sb3_vs_train.md"


def main(argv=None) -> int:
    global RESULTS
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", choices=tuple(PLANS), help="required unless --compare-sb3")
    parser.add_argument("--compare-sb3", action="store_true",
                        help="plot and tabulate train.py's paper-settings runs against the SB3 runs")
    parser.add_argument("--seeds", type=int, nargs="+", help="only the plan's runs of these seeds")
    parser.add_argument("--variants", nargs="+", help="only the plan's runs of these variants")
    parser.add_argument("--list", action="store_true", help="show the plan's runs and their state")
    parser.add_argument("--collect", action="store_true", help="write results.csv from the finished runs")
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder of the plans' run directories")
    args = parser.parse_args(argv)
    RESULTS = args.results.resolve()
    if args.compare_sb3:
        print(compare_sb3())
        return 0
    if args.plan is None:
        parser.error("--plan is required unless --compare-sb3")
    runs = [(v, s) for v, s in PLANS[args.plan][5]
            if (args.seeds is None or s in args.seeds) and (args.variants is None or v in args.variants)]
    if args.list:
        for variant, seed in runs:
            print(f"{status(run_dir(args.plan, variant, seed), PLANS[args.plan][1]):8s} {variant} seed {seed}")
        return 0
    if not args.collect:
        for variant, seed in runs:
            if status(run_dir(args.plan, variant, seed)) != "done":
                run_one(args.plan, variant, seed)
    print(collect(args.plan))
    return 0


if __name__ == "__main__":
    sys.exit(main())
