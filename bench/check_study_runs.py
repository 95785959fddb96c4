"""Does today's code give the learning study's runs? Each study run of DecisionPerceiver whose resolved
settings equal a `tables` grid run's is compared with that grid run at their first evaluation.

    python bench/check_study_runs.py            # compare the grid's finished first evaluations (no training)
    python bench/check_study_runs.py --retrain  # and retrain, to its first evaluation, each the grid lacks

The learning study (bench/learning_study.py) trained DecisionPerceiver with each preset's settings
before the presets had names: `--gamma 0.8` for `--preset short-horizon`, `--gamma 0.9 --anneal-lr
--env-config '{"position_scale": [100, 10]}'` for `--preset highway`. train.py's runs are
meant to be bit-reproducible, so a study run made by committed code should be the grid run of the same
settings, to the last digit, when both were trained on the same kind of CPU: another CPU's
floating-point kernels round differently (bench/cpu_kernels.py), and the run diverges within a few
updates (bench/results/tables/rerun_intersection_s0.json). A run's machine.json names its CPU; the
study's runs and the grid's before 2026-12-21 have none, and were trained on the earlier Intel Xeon VM.
This script says which of the study's runs the grid's runs repeat.

For each pair of PAIRS, both runs' train.py settings are resolved (the grid's command parsed by
train.py's own parser, presets applied; the study's args.json) and every setting is compared but the
ones that name things (run_dir, resume, preset) or cannot change a trajectory (progress,
checkpoint_minutes); the position scale counts as one setting whether given by flag or by --env-config.
Where all are equal, the grid run's first evaluation (eval.csv's first row) is compared with the study
run's, every column but wall_time_s, as text. A grid run without one yet is, with --retrain, trained by
the grid's own train.py command in a scratch folder and stopped (SIGTERM, which train.py obeys after a
checkpoint) once its first evaluation is written; that evaluation stands in study_checks.json until the
grid's own run replaces it. The outcome of each pair goes to the grid folder's study_checks.json.
Nothing is copied: the grid trains every one of its runs itself.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402
import grid  # noqa: E402
import train  # noqa: E402

STUDY = ROOT / "bench" / "results" / "study"
# grid run -> the study's run of the same resolved settings
PAIRS = {
    **{f"roundabout__decision_perceiver__nine__mdefault__s{s}": f"roundabout-screen/gamma0.8__s{s}" for s in (0, 1, 2)},
    **{f"roundabout__decision_perceiver__nine__mdefault__s{s}__paper": f"roundabout-screen/paper__s{s}" for s in (0, 1, 2)},
    **{f"intersection__decision_perceiver__nine__mdefault__s{s}": f"intersection-screen/gamma0.8__s{s}" for s in (0, 1, 2)},
    **{f"highway__decision_perceiver__nine__mdefault__s{s}": f"highway-confirm/gamma0.9_lanes10_anneal__s{s}"
       for s in (0, 1, 2)},
}
NAMING = {"run_dir", "resume", "preset", "progress", "checkpoint_minutes"}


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


def first_evaluation(eval_csv: Path) -> dict | None:
    """The first data row of an eval.csv as {column: text}, None until one is written in full."""
    try:
        lines = eval_csv.read_text().splitlines(keepends=True)
    except OSError:
        return None
    if len(lines) < 2 or not lines[1].endswith("\n"):
        return None
    return dict(zip(lines[0].strip().split(","), lines[1].strip().split(",")))


def row_differences(ours: dict, theirs: dict, ignore=("wall_time_s",)) -> list[str]:
    """Columns of two eval rows that differ, as text (so a float must match to its last digit)."""
    return [f"{k}: {ours.get(k)} against {theirs.get(k)}" for k in sorted(set(ours) | set(theirs))
            if k not in ignore and ours.get(k) != theirs.get(k)]


def retrain_to_first_evaluation(command: list[str], run_dir: Path, poll_s: float = 5.0) -> dict:
    """Run a train.py command until its run_dir's eval.csv has a first row, then stop it; the row."""
    with open(run_dir.parent / "train.log", "a") as log:
        process = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            while (row := first_evaluation(run_dir / "eval.csv")) is None:
                if process.poll() is not None:
                    raise RuntimeError(f"train.py exited with {process.returncode} before its first evaluation; "
                                       f"see {run_dir.parent / 'train.log'}")
                time.sleep(poll_s)
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                process.wait()
    return row


def cpus(run_dir: Path) -> list[str] | str:
    """The CPUs that trained a run, from its machine.json (train.py writes one per session)."""
    try:
        return list(dict.fromkeys(s["cpu"] for s in json.loads((run_dir / "machine.json").read_text())))
    except (OSError, ValueError, KeyError, TypeError):
        return "not recorded (trained before train.py wrote machine.json)"


def check(grid_dir: Path, study: Path, pairs: dict, scratch: Path | None) -> list[dict]:
    """Compare each pair's first evaluations; retrain a grid run that has none when scratch is given."""
    budget = grid.BUDGETS["tables"]
    specs = {spec.name: spec for spec in grid.build_grid(budget)}
    try:  # a retrained evaluation stands until the grid's own run replaces it
        before = {c["run"]: c for c in json.loads((grid_dir / "study_checks.json").read_text())}
    except (OSError, ValueError):
        before = {}
    checks = []
    for name, source in pairs.items():
        spec, study_dir = specs[name], study / source
        entry = {"run": name, "study": source}
        settings = differences(grid_settings(spec, budget), study_settings(study_dir))
        ours = first_evaluation(grid_dir / "runs" / name / "eval.csv")
        if settings:
            entry.update(outcome="settings differ", differences=settings)
        elif ours is None and before.get(name, {}).get("evaluation from", "").startswith("retrained"):
            entry = before[name]
        elif ours is None and scratch is None:
            entry.update(outcome="no first evaluation yet (--retrain trains one)")
        else:
            origin, trained_by = "the grid's run", grid_dir / "runs" / name
            if ours is None:
                work = scratch / name / "run"
                work.parent.mkdir(parents=True, exist_ok=True)
                command = grid.train_command(spec, budget, work, [])
                origin = ("retrained to its first evaluation: "
                          + " ".join(["python", *command[1:]]).replace(str(work), "RUN_DIR"))
                ours, trained_by = retrain_to_first_evaluation(command, work), work
            study_row = first_evaluation(study_dir / "eval.csv")
            diff = row_differences(ours, study_row)
            entry.update({"evaluation from": origin, "outcome": "differs" if diff else "same first evaluation",
                          "differences": diff, "ours": ours, "study_row": study_row,
                          "cpus": {"ours": cpus(trained_by), "study": cpus(study_dir)}})
        checks.append(entry)
        print(f"{name} <- {source}: {entry['outcome']}" + (": " + "; ".join(entry["differences"])
                                                          if entry.get("differences") else ""), flush=True)
        checkpoint.write_atomic(grid_dir / "study_checks.json", json.dumps(checks, indent=2) + "\n")
    return checks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=Path, default=ROOT / "bench" / "results" / "tables", help="the grid's OUT")
    parser.add_argument("--study", type=Path, default=STUDY, help="the learning study's results folder")
    parser.add_argument("--retrain", action="store_true",
                        help="retrain, to its first evaluation, each grid run that has none yet")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="study_checks_") as scratch:
        checks = check(args.grid, args.study, PAIRS, Path(scratch) if args.retrain else None)
    return 1 if any(c["outcome"] == "settings differ" for c in checks) else 0


if __name__ == "__main__":
    sys.exit(main())
