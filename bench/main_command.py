"""The README's main job, `python train.py --env roundabout`, from its run's files: how far it got, what
it reached and when, against the paper's 9.95 m/s and the fixed policies.

    python bench/main_command.py RUN_DIR            # copy the run's files here, draw the curve, print
    python bench/main_command.py RUN_DIR --readme   # and rewrite README.md's block from them
    python bench/main_command.py --readme           # the block from the files already committed

The run must be that command's: the roundabout with every setting at train.py's default (the paper's
20 s episode, seed 0, the paper's settings, 3e6 steps, 200 evaluation episodes every 1e5 steps). The
same command's run on highway-env's own 11 s roundabout, from before the episode became 20 s, is kept
in bench/results/main_command_11s/. Any other run is refused, naming
the settings that differ. Its files may come at any point of the run (it takes hours; --resume
continues it), so the block says how far it is. While the run is unfinished its checkpoint.pt is
copied too, so the committed folder continues it exactly on another machine (of the same kind of CPU):
`mkdir -p runs && cp -r bench/results/main_command runs/main && python train.py --resume runs/main`.

Writes to bench/results/main_command/ (--out):
  args.json, eval.csv, train.csv, machine.json, test.json   the run's own (test.json once
                                                            `python evaluate.py RUN_DIR` has run:
                                                            500 greedy episodes, the paper's test)
  checkpoint.pt  the run's, while it has steps to go (removed once training is done)
  policy.pt      the trained network, once training is done (1 MB): `python evaluate.py
                 bench/results/main_command --episodes 20 --video 1` plays it
  curve.png      evaluation velocity and early termination against training steps, with the paper's
                 final values and the fixed policies of bench/results/floors.json as lines
  summary.json   what the README block says, as numbers

Beside its test the block sets the same settings after 1e5 steps on the same task: the roundabout
duration study's seeds at 20 s (bench/results/roundabout_duration/d20/runs/*/test.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import checkpoint  # noqa: E402
import comparison  # noqa: E402  (bench/comparison.py, beside this script: its README block replacer)
import envs  # noqa: E402
import evaluate  # noqa: E402
import floors  # noqa: E402  (bench/floors.py: the fixed policies' results)
import train  # noqa: E402

OUT = ROOT / "bench" / "results" / "main_command"
RUN_FILES = ("args.json", "eval.csv", "train.csv", "machine.json", "test.json")
RESUME_FILE = "checkpoint.pt"  # copied only while it can continue the run
POLICY_FILE = "policy.pt"  # copied only once it is the trained network (training done)
PLAY_COMMAND = "python evaluate.py bench/results/main_command --episodes 20 --video 1"
RESUME_COMMAND = "mkdir -p runs && cp -r bench/results/main_command runs/main && python train.py --resume runs/main"
PAPER = {"velocity": 9.95, "early_termination": 0.0, "steps": 3_000_000}  # Table III, DecisionPerceiver
PAPER_STEADY_STEP = 1_500_000  # paper §III-B: the attention networks reach their steady state at 1.5e6 steps
# settings that only say where and how a run is shown, not what it trains
NOT_SETTINGS = ("run_dir", "resume", "progress")
FLOOR_POLICIES = ("keep lane", "always faster", "stop and wait")
# the same settings on the same task after 1e5 steps: the roundabout duration study's 3 seeds at 20 s
SHORT_RUNS = ROOT / "bench" / "results" / "roundabout_duration" / f"d{envs.DURATION['roundabout']}" / "runs"
README_BEGIN = "<!-- main command: written by `python bench/main_command.py --readme`; not by hand -->"
README_END = "<!-- end of main command -->"


def main_command_args() -> dict:
    """The settings `python train.py --env roundabout` resolves to (args.json's, but for NOT_SETTINGS)."""
    args, _ = train.prepare(train.Args(env="roundabout"))
    return {k: v for k, v in dataclasses.asdict(args).items() if k not in NOT_SETTINGS}


def differences(run_args: dict) -> list[str]:
    """The settings in which a run's args.json differs from the main command's, as 'name value (main
    command: value)'; [] for the main command's run. A run from before the roundabout's 20 s episode
    resolves to 11 s (checkpoint.args_as_trained), so it is not the main command's."""
    expected = main_command_args()
    run_args = checkpoint.args_as_trained(run_args)
    return [f"{k} {run_args.get(k)!r} (the main command: {v!r})" for k, v in expected.items() if run_args.get(k) != v]


def unfinished_checkpoint_step(run_dir: Path) -> int | None:
    """The step of run_dir's checkpoint.pt if it can still continue the run (it stopped short of the
    run's total_timesteps), else None."""
    path = run_dir / RESUME_FILE
    if not path.is_file():
        return None
    saved = checkpoint.load_checkpoint(path)
    return saved["global_step"] if saved["global_step"] < saved["args"]["total_timesteps"] else None


def trained_policy(run_dir: Path) -> bool:
    """Whether run_dir's policy.pt is the finished run's network (trained to total_timesteps)."""
    path = run_dir / POLICY_FILE
    if not path.is_file():
        return False
    _, state = checkpoint.load_policy(path)
    return state["global_step"] >= state["args"]["total_timesteps"]


def copy_run(run_dir: Path, out: Path) -> None:
    """The run's files to out (atomically each): its checkpoint.pt while the run is unfinished, its
    policy.pt once it is done. A file the run lacks (train.csv before its first update, test.json before
    the test, the checkpoint of a finished run, the policy of an unfinished one) is removed from out, so
    out never mixes two runs' states."""
    out.mkdir(parents=True, exist_ok=True)
    wanted = {RESUME_FILE: unfinished_checkpoint_step(run_dir) is not None, POLICY_FILE: trained_policy(run_dir)}
    for name in RUN_FILES + (RESUME_FILE, POLICY_FILE):
        if (run_dir / name).is_file() and wanted.get(name, True):
            checkpoint.write_atomic(out / name, (run_dir / name).read_bytes())
        elif (out / name).exists():
            (out / name).unlink()


def roundabout_floors(path: Path = floors.RESULTS) -> dict:
    """The roundabout's fixed policies on the main command's task (the paper's 20 s episode): name ->
    (velocity [m/s], early termination [%])."""
    return {policy: (row["velocity_mean"], 100 * row["early_termination_rate"])
            for (env, policy), row in floors.read_results(path).items()
            if env == "roundabout" and policy in FLOOR_POLICIES}


def short_result(runs: Path = SHORT_RUNS) -> dict | None:
    """What a thirtieth of the budget gives: the same settings on the same 20 s roundabout after 1e5 steps,
    the duration study's seeds (seed-mean test velocity [m/s] and early termination [%], seeds, steps,
    test episodes per seed), or None without them."""
    tests = [json.loads(p.read_text()) for p in sorted(runs.glob("*/test.json"))] if runs.is_dir() else []
    if not tests:
        return None
    return {"velocity": float(np.mean([t["velocity_mean"] for t in tests])),
            "early_termination": 100 * float(np.mean([t["early_termination_rate"] for t in tests])),
            "seeds": len(tests), "steps": min(t["global_step"] for t in tests), "episodes": tests[0]["episodes"]}


def summarize(out: Path, floor: dict | None = None) -> dict:
    """What the files in out say: steps, evaluations, best and latest (and those faster than floor's keep
    lane), wall time, machine, test."""
    evaluations = checkpoint.read_rows(out / "eval.csv")
    updates = checkpoint.read_rows(out / "train.csv")
    if not evaluations and not updates:
        return {}
    steps = max(int(float(rows[-1]["global_step"])) for rows in (evaluations, updates) if rows)
    wall = max(float(rows[-1]["wall_time_s"]) for rows in (evaluations, updates) if rows)
    summary = {"steps": steps, "total_timesteps": json.loads((out / "args.json").read_text())["total_timesteps"],
               "wall_time_h": wall / 3600, "evaluations": len(evaluations)}
    if evaluations:
        evaluated = [_evaluation(row) for row in evaluations]
        summary["first"], summary["latest"] = evaluated[0], evaluated[-1]
        summary["best"] = evaluated[int(np.argmax([e["velocity"] for e in evaluated]))]
        if floor and "keep lane" in floor and (above := above_keep_lane(evaluated, floor["keep lane"][0])):
            summary["above_keep_lane"] = above
        if steady := [e["velocity"] for e in evaluated if e["step"] >= PAPER_STEADY_STEP]:
            summary["steady"] = {"count": len(steady), "min": min(steady), "max": max(steady),
                                 "mean": float(np.mean(steady))}
    if (resumable := unfinished_checkpoint_step(out)) is not None:
        summary["checkpoint_step"] = resumable
    summary["trained_policy"] = trained_policy(out)
    if (out / "machine.json").is_file():
        summary["cpus"] = sorted({s["cpu"] for s in json.loads((out / "machine.json").read_text())})
    if (out / "test.json").is_file():
        test = json.loads((out / "test.json").read_text())
        summary["test"] = {"episodes": test["episodes"], "velocity": test["velocity_mean"],
                           "early_termination": 100 * test["early_termination_rate"],
                           "return": test["return_mean"], "seeds": test["test_seeds"]}
    return summary


def above_keep_lane(evaluations: list[dict], keep_lane_velocity: float) -> dict | None:
    """How many evaluations were faster than keeping the lane, and the step of the first; None if none."""
    faster = [e["step"] for e in evaluations if e["velocity"] > keep_lane_velocity]
    return {"count": len(faster), "first_step": faster[0]} if faster else None


def _evaluation(row: dict) -> dict:
    return {"step": int(float(row["global_step"])), "velocity": float(row["velocity_mean"]),
            "early_termination": 100 * float(row["early_termination_rate"])}


def plot(out: Path, floor: dict) -> Path | None:
    """curve.png: evaluation velocity and early termination against steps, paper and floors as lines."""
    rows = checkpoint.read_rows(out / "eval.csv")
    if not rows:
        return None
    steps = np.array([float(r["global_step"]) for r in rows])
    plt = evaluate._pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(11.0, 3.8))
    velocity = np.array([float(r["velocity_mean"]) for r in rows])
    spread = np.array([float(r["velocity_std"]) for r in rows])
    axes[0].plot(steps, velocity, marker="o", markersize=3, label="python train.py --env roundabout")
    axes[0].fill_between(steps, velocity - spread, velocity + spread, alpha=0.2)
    axes[1].plot(steps, [100 * float(r["early_termination_rate"]) for r in rows], marker="o", markersize=3)
    for axis, index, paper in ((axes[0], 0, PAPER["velocity"]), (axes[1], 1, PAPER["early_termination"])):
        axis.axhline(paper, color="black", linestyle="--", linewidth=1, label="paper, after 3e6 steps")
        for (policy, values), color in zip(floor.items(), ("tab:gray", "tab:red", "tab:green")):
            axis.axhline(values[index], color=color, linestyle=":", linewidth=1.2, label=f"{policy} (fixed policy)")
        axis.xaxis.set_major_formatter(evaluate.format_steps)
        axis.set_xlabel("training steps")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation velocity [m/s] (± std over episodes)")
    axes[1].set_ylabel("evaluation early termination [%]")
    axes[0].legend(fontsize=7)
    figure.suptitle(f"The main command: roundabout, the paper's settings ({len(rows)} evaluations of "
                    f"{rows[0]['episodes']} episodes)")
    figure.tight_layout()
    figure.savefig(out / "curve.png", dpi=120)
    plt.close(figure)
    return out / "curve.png"


def readme_block(summary: dict, floor: dict, figure: str | None, short: dict | None = None) -> str:
    """The README's paragraph on the main command's run, from summarize(); floor: the fixed policies
    (roundabout_floors()); short: the same settings after 1e5 steps (short_result())."""
    if not summary:
        return "\n".join([README_BEGIN, "Not run to its end here yet.", README_END])
    done = summary["steps"] >= summary["total_timesteps"]
    machine = f" on {', '.join(summary['cpus'])}" if summary.get("cpus") else ""
    if done:  # train.py runs whole updates, so it ends at the first update at or past total_timesteps
        text = f"Run here to its end, {summary['steps']:,} steps"
    else:
        text = f"Running here: {summary['steps']:,} of {summary['total_timesteps']:,} steps"
    text += f", {summary['wall_time_h']:.1f} h of training{machine} (`bench/results/main_command/`)"
    if not done and summary["wall_time_h"] > 0:  # the rate so far, evaluations included
        rate = summary["steps"] / (3600 * summary["wall_time_h"])
        text += (f": {rate:.0f} steps/s so far, about {summary['total_timesteps'] / rate / 3600:.1f} h "
                 f"for all {summary['total_timesteps']:,}")
    text += "."
    if summary["evaluations"]:
        first, best, latest = summary["first"], summary["best"], summary["latest"]
        text += (f" Evaluations (200 greedy episodes each): {first['velocity']:.2f} m/s at {first['step']:,} "
                 f"steps, best {best['velocity']:.2f} m/s ({best['early_termination']:.1f} % early termination) at "
                 f"{best['step']:,}, latest {latest['velocity']:.2f} m/s ({latest['early_termination']:.1f} %) at "
                 f"{latest['step']:,}.")
        if above := summary.get("above_keep_lane"):
            text += (f" {above['count']} of the {summary['evaluations']} were faster than keeping the lane "
                     f"({floor['keep lane'][0]:.2f} m/s), the first at {above['first_step']:,} steps.")
        if steady := summary.get("steady"):
            text += (f" From {PAPER_STEADY_STEP / 1e6:g}e6 steps on, where the paper's attention networks are "
                     f"steady, its {steady['count']} evaluations ranged over {steady['min']:.2f}-"
                     f"{steady['max']:.2f} m/s (mean {steady['mean']:.2f}).")
    if "test" in summary:
        test = summary["test"]
        text += (f" Test ({test['episodes']} greedy episodes, seeds {test['seeds'][0]}-{test['seeds'][1]}): "
                 f"{test['velocity']:.2f} m/s, {test['early_termination']:.1f} % early termination, against the "
                 f"paper's {PAPER['velocity']} m/s and {PAPER['early_termination']:.0f} %.")
        shorter = (f"the same settings after {short['steps']:,} steps ({short['velocity']:.2f} m/s, "
                   f"{short['early_termination']:.1f} %, {short['seeds']} seeds, {short['episodes']} test episodes "
                   f"each)" if short else "")
        if "keep lane" in floor and test["velocity"] < floor["keep lane"][0]:
            text += f" That is slower than keeping the lane ({floor['keep lane'][0]:.2f} m/s)."
        elif short and test["velocity"] < short["velocity"]:
            text += f" It drives, faster than keeping the lane, but slower than {shorter}."
        elif short:
            text += f" That is faster than keeping the lane and at least as fast as {shorter}."
    elif not done:
        text += f" The paper reports {PAPER['velocity']} m/s and {PAPER['early_termination']:.0f} % after 3e6 steps."
    if summary.get("trained_policy"):
        text += f" `{PLAY_COMMAND}` plays its committed network and draws an episode."
    if "checkpoint_step" in summary:
        text += (f" Its checkpoint of {summary['checkpoint_step']:,} steps is committed with it, so the run "
                 f"continues where it stopped (exactly, on the same kind of CPU): `{RESUME_COMMAND}`.")
    lines = [README_BEGIN, *textwrap.wrap(text, 100)]
    if figure:
        lines += ["", f"![The main command's evaluations against training steps]({figure})"]
    return "\n".join(lines + [README_END])


def replace_readme_block(readme: str, block: str) -> str:
    return comparison.replace_readme_block(readme, block, README_BEGIN, README_END)


def report(out: Path = OUT) -> tuple[dict, str]:
    """(summary, README block) from the files in out; draws curve.png and writes summary.json there."""
    floor = roundabout_floors()
    summary = summarize(out, floor)
    figure = plot(out, floor) if summary else None
    if summary:
        checkpoint.write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    shown = figure.resolve().relative_to(ROOT).as_posix() if figure and figure.resolve().is_relative_to(ROOT) else None
    return summary, readme_block(summary, floor, shown, short_result())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, nargs="?", help="the main command's run directory (train.py's)")
    parser.add_argument("--out", type=Path, default=OUT, help="where its files and the curve go")
    parser.add_argument("--readme", action="store_true", help="also rewrite README.md's block")
    args = parser.parse_args(argv)
    if args.run_dir is not None:
        try:
            run_args = json.loads((args.run_dir / "args.json").read_text())
        except (OSError, ValueError) as error:
            parser.error(f"{args.run_dir}: no readable args.json ({error})")
        if wrong := differences(run_args):
            parser.error(f"{args.run_dir} is not `python train.py --env roundabout`'s run: " + "; ".join(wrong))
        copy_run(args.run_dir, args.out)
    if args.readme and not args.out.resolve().is_relative_to(ROOT):
        parser.error(f"--readme: --out {args.out} is outside the repository {ROOT}")
    summary, block = report(args.out)
    if args.readme:
        readme = ROOT / "README.md"
        try:
            readme.write_text(replace_readme_block(readme.read_text(), block))
        except ValueError as error:
            parser.error(str(error))
    print(block)
    return 0


if __name__ == "__main__":
    sys.exit(main())
