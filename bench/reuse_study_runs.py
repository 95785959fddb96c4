"""Fill runs of the `tables` grid with the learning study's runs of the same settings, instead of training
them again.

    python bench/reuse_study_runs.py --dry-run   # each pair, whether its settings match, what would be copied
    python bench/reuse_study_runs.py             # copy the matching ones into bench/results/tables/runs/

The learning study (bench/learning_study.py) trained DecisionPerceiver with each preset's settings
before the presets had names: `--gamma 0.8` for `--preset short-horizon`, `--gamma 0.9 --anneal-lr
--env-config '{"position_scale": [100, 10]}'` for `--preset highway`. train.py's runs are
bit-reproducible, so a study run whose resolved settings equal a grid run's is that grid run: the grid's
own reruns of such twins gave the same 200 test episodes, episode for episode (the roundabout's three
seeds, highway-fast's seed 0), and a cell's twins are copied only once the grid's own seed 0 of that cell
has done the same (a cell: scenario, network and preset). Copying saves hours of machine time a run.

For each pair, both runs' train.py settings are resolved (the grid's command parsed by train.py's own
parser, presets applied; the study's args.json) and every setting is compared but the ones that name
things (run_dir, resume, preset) or cannot change a trajectory (progress, checkpoint_minutes); the
position scale counts as one setting whether given by flag or by --env-config. Only when all are equal,
the cell's seed-0 check has passed, and the grid run has no results of its own, are the study run's
args.json, eval.csv and test.json copied into the grid's run folder, with reused_from.json naming the
source. The grid then counts the run as done; bench/comparison.py marks reused runs in its tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import grid  # noqa: E402
import train  # noqa: E402

STUDY = ROOT / "bench" / "results" / "study"
# grid run -> study run, seeds 1 and 2. Seed 0 of each cell is trained by the grid itself: a twin is
# copied only once the grid's seed 0 of its cell has given the study's seed 0's 200 test episodes, episode
# for episode (CHECKS), which shows the twins of that cell are the same runs. The main cells' seed 0 is
# also policies/<scenario>.
PAIRS = {
    "intersection__decision_perceiver__nine__mdefault__s1": "intersection-screen/gamma0.8__s1",
    "intersection__decision_perceiver__nine__mdefault__s2": "intersection-screen/gamma0.8__s2",
    "highway__decision_perceiver__nine__mdefault__s1": "highway-confirm/gamma0.9_lanes10_anneal__s1",
    "highway__decision_perceiver__nine__mdefault__s2": "highway-confirm/gamma0.9_lanes10_anneal__s2",
}
CHECKS = {  # the grid's seed-0 run of a cell -> the study's seed-0 run
    "intersection__decision_perceiver__nine__mdefault__s0": "intersection-screen/gamma0.8__s0",
    "highway__decision_perceiver__nine__mdefault__s0": "highway-confirm/gamma0.9_lanes10_anneal__s0",
}
# Not paired: the study's paper-settings roundabout runs (roundabout-screen/paper__s*). Their resolved
# settings equal the grid's paper-settings DecisionPerceiver runs, but the grid's seeds 0 and 1 there gave
# other evaluations from the first one on (5.59, 5.84 against 3.80, 7.73 m/s at 26,112 steps), so they are
# not the same runs (the study's γ 0.8 runs of the same scenario are).
NAMING = {"run_dir", "resume", "preset", "progress", "checkpoint_minutes"}
COPIED = ("args.json", "eval.csv", "test.json")


def resolved(args: train.Args) -> dict:
    """The settings that shape a run, presets applied, the position scale as part of the env config."""
    args = train.apply_preset(args)
    settings = {f.name: getattr(args, f.name) for f in dataclasses.fields(train.Args) if f.name not in NAMING}
    env_config = dict(settings.pop("env_config") or {})
    scale = settings.pop("position_scale")
    if scale is not None:
        env_config["position_scale"] = list(scale)
    if "position_scale" in env_config:
        env_config["position_scale"] = [float(v) for v in env_config["position_scale"]]
    settings["env_config"] = env_config
    return settings


def grid_settings(spec: grid.RunSpec, budget: grid.Budget) -> dict:
    command = grid.train_command(spec, budget, Path("unused"), [])
    flags = command[command.index("train.py") + 1:]
    return resolved(train.Args(**vars(train.build_parser().parse_args(flags))))


def study_settings(study_dir: Path) -> dict:
    """The study run's resolved settings. A setting train.py has since dropped counts as a difference
    unless it is off (e.g. double_buffer: false, the rollout that remains)."""
    saved = json.loads((study_dir / "args.json").read_text())
    known = {f.name for f in dataclasses.fields(train.Args)}
    settings = resolved(train.Args(**{k: v for k, v in saved.items() if k in known}))
    settings.update({f"dropped setting {k}": v for k, v in saved.items() if k not in known and v not in (False, None)})
    return settings


def differences(a: dict, b: dict) -> list[str]:
    return [f"{k}: {a.get(k)!r} against {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def reproduced(grid_dir: Path, study: Path, check: tuple[str, str] | None) -> str:
    """"" when the grid's own run gave the study twin's test episodes exactly, else why not."""
    if check is None:
        return "no seed-0 check for this cell"
    name, source = check
    try:
        ours = json.loads((grid_dir / "runs" / name / "test.json").read_text())["per_episode"]
    except (OSError, ValueError, KeyError):
        return f"waiting for the grid's {name} to reproduce {source}"
    theirs = json.loads((study / source / "test.json").read_text())["per_episode"]
    return "" if ours == theirs else f"the grid's {name} did not reproduce {source}: not reused"


def reuse(grid_dir: Path, study: Path, pairs: dict, dry_run: bool, checks: dict = CHECKS) -> list[dict]:
    budget = grid.BUDGETS["tables"]
    specs = {spec.name: spec for spec in grid.build_grid(budget)}
    report = []
    for name, source in pairs.items():
        spec, study_dir, run_dir = specs[name], study / source, grid_dir / "runs" / name
        diff = differences(grid_settings(spec, budget), study_settings(study_dir))
        seed_0 = dataclasses.replace(spec, seed=0).name  # the same cell's seed 0
        not_reproduced = reproduced(grid_dir, study, (seed_0, checks[seed_0]) if seed_0 in checks else None)
        if diff:
            action = "settings differ: " + "; ".join(diff)
        elif not_reproduced:
            action = not_reproduced
        elif not grid.tested_in_full(spec, budget, study_dir):
            action = "the study run is not of the grid's steps and test episodes"
        elif any((run_dir / f).exists() for f in COPIED + ("checkpoint.pt",)):
            action = "the grid run has files of its own: left alone"
        else:
            action = "would copy" if dry_run else "copied"
            if not dry_run:
                run_dir.mkdir(parents=True, exist_ok=True)
                for file in COPIED:
                    shutil.copyfile(study_dir / file, run_dir / file)
                (run_dir / "reused_from.json").write_text(json.dumps(
                    {"source": str(study_dir.relative_to(ROOT)) if study_dir.is_relative_to(ROOT) else str(study_dir),
                     "reason": "the learning study's run of the same resolved settings (bench/reuse_study_runs.py)"},
                    indent=2) + "\n")
        report.append({"run": name, "study": source, "action": action})
        print(f"{name} <- {source}: {action}")
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=Path, default=ROOT / "bench" / "results" / "tables", help="the grid's OUT")
    parser.add_argument("--study", type=Path, default=STUDY, help="the learning study's results folder")
    parser.add_argument("--dry-run", action="store_true", help="say what would be copied, copy nothing")
    args = parser.parse_args(argv)
    report = reuse(args.grid, args.study, PAIRS, args.dry_run)
    failed = ("settings differ", "the study run is not", "did not reproduce")
    return 1 if any(any(f in r["action"] for f in failed) for r in report) else 0


if __name__ == "__main__":
    sys.exit(main())
