"""The paper's experiments as one command: train every run of the grid, test it, write tables and figures.

    python grid.py --budget small                      # sized for 2 cores: an afternoon (1.5-2 h)
    python grid.py --budget tables                     # the paper's comparison and ablations at 1e5 steps (about a day)
    python grid.py --budget paper --seeds 0 1 2        # the paper's budgets (days on one machine)
    python grid.py --budget paper --ray --address auto # the same grid as Ray tasks on a cluster
    python grid.py --budget small --dry-run            # list the runs, their commands and the time left, run nothing
    python grid.py --budget tables --report-only       # tables and curves of the runs finished so far

The grid (paper §III):
  main            4 models x the budget's scenarios (paper: highway, intersection, roundabout)
  paper-settings  the main comparison again with the paper's own PPO settings, on the scenarios where the
                  budget's main runs use a preset (tables: the roundabout)
  actions         DecisionPerceiver, nine vs five actions on the ablation scenario (paper Fig. 5: highway)
  scalability     DecisionPerceiver with at most 5, 10, 15, 20 observed vehicles there (paper Table III;
                  the small budget: 5, 10, 20), highway-env's default traffic (50 vehicles) for every M
Budgets:
  paper   the paper's steps, episodes and PPO settings.
  small   1e5 steps a run, roundabout and highway-fast, each with the train.py preset that learned it best
          in the learning study: short-horizon (γ 0.8) on the roundabout and intersection; highway (γ 0.9,
          lanes resolved in the input, annealed lr) on highway-fast and highway.
  tables  the README's "Reproducing the paper": seeds 0 1 2; roundabout (1e5 steps) and intersection (2e5)
          with short-horizon, highway-v0 (1e5) with highway; the roundabout also at the paper's settings;
          the ablations on highway-v0, scalability with 2 seeds.
--preset sets one preset for every main run (and drops the budget's second comparison at the
paper's settings).
A run shared by two groups (e.g. nine actions with the default M) is trained once.

Every run is an ordinary train.py run directory under OUT/runs/<name>/, so it is independent and
resumable: a finished and tested run is skipped, an interrupted one continues from its last checkpoint
through `train.py --resume`, and `evaluate.py` reads any of them. Ctrl-C or SIGTERM is passed on to the
running train.py (which writes a checkpoint and exits); grid.py then stops with one line, status
130/143. Locally, runs go in parallel up to the machine's cores (each run asks for as many cores as it
has environments, at most all of them). With --ray each run is a Ray task asking for those CPUs; the
project folder travels to the cluster as the job's working_dir and each finished run directory comes
back to OUT, so no shared filesystem is needed.

What it writes under OUT (default grid/<budget>):
  runs/<name>/        train.py's files plus test.json (evaluate.py, the budget's test episodes)
  logs/<name>.log     train.py's and evaluate.py's output for that run
  report/             evaluate.py's combined table (results.md/.json/.csv) and curves
  summary.md, summary.json   mean ± std across seeds and across all episodes, per configuration, of
                      every run of the budget's grid finished so far (also after a call that ran a part)
  grid.json           the budget and the names of its grid's runs
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import io
import json
import os
import shlex
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import baselines
import checkpoint
import envs
import train  # its PRESETS: the grid's runs use train.py's named settings

PROJECT_DIR = Path(__file__).resolve().parent
MODELS = tuple(baselines.MODELS)  # in the paper's table order


# --------------------------------------------------------------------------------------------------
# 1. Budgets and the grid
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Budget:
    """How much each run gets. Everything not named here is train.py's default (the paper's PPO)."""

    name: str
    scenarios: tuple[str, ...]          # of the main comparison, in the order they run
    ablation_scenario: str              # of the action-set and scalability ablations
    steps: dict                         # env -> total_timesteps
    n_envs: int
    eval_every: dict                    # env -> steps between evaluations
    eval_episodes: int
    test_episodes: int
    scalability_test_episodes: int
    max_vehicles_grid: tuple[int, ...] = (5, 10, 15, 20)
    presets: dict = field(default_factory=lambda: dict.fromkeys(envs.SCENARIOS, "paper"))  # env -> --preset
    paper_settings_scenarios: tuple[str, ...] = ()  # the main comparison again with --preset paper there
    seeds: tuple[int, ...] = (0,)       # default of --seeds
    scalability_seeds: int | None = None  # the scalability runs use the first this many seeds (None: all)


def every(steps: int) -> dict:
    return dict.fromkeys(envs.SCENARIOS, steps)


BUDGETS = {
    # Paper §III-A: 24 envs, 1e6 steps (3e6 roundabout), evaluation every 1e5 on 200 episodes, 500 test
    # episodes; the scalability ablation is tested on 200.
    "paper": Budget("paper", scenarios=("highway", "intersection", "roundabout"), ablation_scenario="highway",
                    steps={"highway": 1_000_000, "highway-fast": 1_000_000, "intersection": 1_000_000,
                           "roundabout": 3_000_000},
                    n_envs=24, eval_every=every(100_000), eval_episodes=200, test_episodes=500,
                    scalability_test_episodes=200),
    # Sized for an afternoon on this project's 2-core machine, one run at a time (each uses both cores
    # through its 24 env workers): 11 runs of 1e5 steps, 7-11 min each, 1.5-2 h in all. Each scenario with
    # the preset that learned it best in bench/results/study (1e5 steps; the intersection's runs had 2e5);
    # highway-v0 costs several times a highway-fast step, so the ablations run on highway-fast.
    "small": Budget("small", scenarios=("roundabout", "highway-fast"), ablation_scenario="highway-fast",
                    steps={"highway": 100_000, "highway-fast": 100_000, "intersection": 100_000,
                           "roundabout": 100_000},
                    n_envs=24, eval_every=every(25_000), eval_episodes=50, test_episodes=200,
                    max_vehicles_grid=(5, 20),
                    presets={"roundabout": "short-horizon", "intersection": "short-horizon",
                             "highway": "highway", "highway-fast": "highway"},
                    scalability_test_episodes=100),
    # The paper's comparison (Tables I-III, Fig. 3) and ablations (Fig. 5, input scalability) with the
    # settings that learn on 2 cores, a tenth of the paper's steps or less: each scenario with the preset
    # that learned it for DecisionPerceiver (the same settings for every network, as in the paper), the
    # roundabout also at the paper's settings. 3 seeds (scalability: 2), 50-episode evaluations every
    # 2.5e4 steps (5e4 on the intersection), 200 greedy test episodes. 57 runs, one at a time: 24 on the
    # roundabout at about 7 min, 12 on the intersection at about 27, 21 on highway-v0 at about 38 (the
    # simulator of commit 5bfdff2; fastsim's compiled frames train 3.0x as fast on highway-v0, so about 13
    # min of training steps, and about 1.5x on the intersection, bench/README.md): about 21 h. Measured, per scenario:
    # bench/comparison.py's training_minutes.
    "tables": Budget("tables", scenarios=("roundabout", "intersection", "highway"), ablation_scenario="highway",
                     steps={"highway": 100_000, "highway-fast": 100_000, "intersection": 200_000,
                            "roundabout": 100_000},
                     n_envs=24, eval_every={**every(25_000), "intersection": 50_000}, eval_episodes=50,
                     test_episodes=200, scalability_test_episodes=200,
                     presets={"roundabout": "short-horizon", "intersection": "short-horizon",
                              "highway": "highway", "highway-fast": "highway"},
                     paper_settings_scenarios=("roundabout",), seeds=(0, 1, 2), scalability_seeds=2),
}


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid; `name` is its directory under OUT/runs."""

    env: str
    model: str
    actions: str = "nine"
    max_vehicles: int | None = None  # None: the scenario's default (envs.DEFAULT_MAX_VEHICLES)
    seed: int = 0
    groups: tuple[str, ...] = ()
    preset: str | None = None  # None: the budget's preset for env

    @property
    def name(self) -> str:
        vehicles = "mdefault" if self.max_vehicles is None else f"m{self.max_vehicles}"
        name = f"{self.env}__{self.model}__{self.actions}__{vehicles}__s{self.seed}"
        return name if self.preset is None else f"{name}__{self.preset}"


def preset_of(spec: RunSpec, budget: Budget) -> str:
    return spec.preset or budget.presets[spec.env]


def build_grid(budget: Budget, seeds=None, scenarios=None, models=MODELS, ablations: bool = True) -> list[RunSpec]:
    """The grid's runs, each once, in the order they run (scenario by scenario, then the ablations): a run
    that two groups share carries both group names."""
    runs: dict[tuple, RunSpec] = {}
    seeds = tuple(budget.seeds if seeds is None else seeds)

    def add(group, env, model, actions="nine", max_vehicles=None, seed=0, preset=None):
        if max_vehicles == envs.DEFAULT_MAX_VEHICLES[env]:
            max_vehicles = None  # the same run as the default one
        if preset == budget.presets[env]:
            preset = None
        key = (env, model, actions, max_vehicles, seed, preset)
        previous = runs.get(key)
        runs[key] = RunSpec(env, model, actions, max_vehicles, seed,
                            (previous.groups if previous else ()) + (group,), preset)

    for env in scenarios or budget.scenarios:
        for seed in seeds:
            for model in models:
                add("main", env, model, seed=seed)
        if env in budget.paper_settings_scenarios:
            for seed in seeds:
                for model in models:
                    add("paper-settings", env, model, seed=seed, preset="paper")
    if ablations:
        for seed in seeds:
            for actions in envs.ACTION_SETS:
                add("actions", budget.ablation_scenario, "decision_perceiver", actions=actions, seed=seed)
        for seed in seeds[:budget.scalability_seeds]:
            for max_vehicles in budget.max_vehicles_grid:
                add("scalability", budget.ablation_scenario, "decision_perceiver", max_vehicles=max_vehicles,
                    seed=seed)
    return list(runs.values())


def test_episodes_for(spec: RunSpec, budget: Budget) -> int:
    only_scalability = spec.groups == ("scalability",)
    return budget.scalability_test_episodes if only_scalability else budget.test_episodes


def train_command(spec: RunSpec, budget: Budget, run_dir: Path, extra_train_args=(), resume: bool = False) -> list[str]:
    steps = budget.steps[spec.env]
    if resume:  # the run's own settings come back from its checkpoint
        return [sys.executable, "train.py", "--resume", str(run_dir), "--total-timesteps", str(steps), "--no-progress"]
    command = [sys.executable, "train.py", "--env", spec.env, "--model", spec.model, "--actions", spec.actions,
               "--seed", str(spec.seed), "--total-timesteps", str(steps), "--n-envs", str(budget.n_envs),
               "--eval-every", str(budget.eval_every[spec.env]), "--eval-episodes", str(budget.eval_episodes),
               "--preset", preset_of(spec, budget), "--run-dir", str(run_dir), "--no-progress"]
    if spec.max_vehicles is not None:
        command += ["--max-vehicles", str(spec.max_vehicles)]
    return command + list(extra_train_args)


def test_command(spec: RunSpec, budget: Budget, run_dir: Path, n_envs: int) -> list[str]:
    return [sys.executable, "evaluate.py", str(run_dir), "--episodes", str(test_episodes_for(spec, budget)),
            "--n-envs", str(n_envs), "--out", str(run_dir / "report")]


# --------------------------------------------------------------------------------------------------
# 2. One run: train (or resume, or skip), then test
# --------------------------------------------------------------------------------------------------


def run_state(spec: RunSpec, budget: Budget, run_dir: Path) -> str:
    """"done" (trained to budget and tested: its test.json says so, with or without the checkpoint, which
    a results folder leaves out), "untested", "interrupted" (a checkpoint short of the budget) or "new"."""
    if tested_in_full(spec, budget, run_dir):
        return "done"
    steps = budget.steps[spec.env]
    checkpoint_path = run_dir / "checkpoint.pt"
    if not checkpoint_path.is_file():
        return "new"
    try:
        step = checkpoint.load_checkpoint(checkpoint_path)["global_step"]
    except ValueError:
        return "interrupted"  # unreadable: train.py --resume will say why
    return "untested" if step >= steps else "interrupted"


def tested_in_full(spec: RunSpec, budget: Budget, run_dir: Path) -> bool:
    """Whether the run's test.json is of the budget's steps and test episodes (a broken one is not)."""
    try:
        test = json.loads((run_dir / "test.json").read_text())
    except (OSError, ValueError):
        return False
    return (test.get("global_step", 0) >= budget.steps[spec.env]
            and test.get("episodes") == test_episodes_for(spec, budget))


def other_task_runs(specs, out_dir: Path, extra_train_args=()) -> list[str]:
    """The runs already in OUT whose episodes are not as long as those this call's new runs would train
    on (train.py's resolved --duration, with the grid's extra flags): a grid of both would mix two tasks.
    One line each; [] when every run there matches."""
    found = []
    for env in sorted({spec.env for spec in specs}):
        given = vars(train.build_parser().parse_args(["--env", env, *extra_train_args]))
        expected = train.prepare(train.Args(**{**given, "run_dir": str(out_dir / "unused")}))[0].duration
        for spec in (s for s in specs if s.env == env):
            path = out_dir / "runs" / spec.name / "args.json"
            if path.is_file():
                had = checkpoint.args_as_trained(json.loads(path.read_text()))["duration"]
                if had != expected:
                    found.append(f"{spec.name} has {had} s episodes, a new run {expected} s")
    return found


def trained_steps(run_dir: Path) -> int:
    """How far a run's checkpoint got (0 without a readable one)."""
    try:
        return checkpoint.load_checkpoint(run_dir / "checkpoint.pt")["global_step"]
    except (OSError, ValueError):
        return 0


def training_minutes(run_dir: Path) -> float | None:
    """A run's training wall time: the last `wall_time_s` of its eval.csv (train.py's clock, summed over a
    resumed run's sessions, evaluations included, the test not), in minutes; None without one."""
    rows = checkpoint.read_rows(run_dir / "eval.csv")
    try:
        return float(rows[-1]["wall_time_s"]) / 60
    except (IndexError, KeyError, TypeError, ValueError):
        return None


def time_left(specs, budget: Budget, out_dir: Path, states: dict) -> str:
    """The dry run's estimate of the training still to do, one run at a time, at this grid's own pace:
    per scenario the median training minutes of its runs trained to the budget, times the runs' worth of
    steps left (an interrupted run counts for the share of its steps it lacks). Tests not included."""
    minutes, runs_left = {}, {}
    for spec in specs:
        run_dir, state = out_dir / "runs" / spec.name, states[spec.name]
        if state in ("done", "untested"):
            if (m := training_minutes(run_dir)) is not None:
                minutes.setdefault(spec.env, []).append(m)
        else:
            steps = budget.steps[spec.env]
            share = 1.0 if state == "new" else max(0.0, 1.0 - trained_steps(run_dir) / steps)
            runs_left[spec.env] = runs_left.get(spec.env, 0.0) + share
    head = ("training time left (one run at a time, at the median pace of this grid's finished runs, "
            "tests not included)")
    if not runs_left:
        return f"{head}: none"
    timed = {env: (share, float(np.median(minutes[env]))) for env, share in runs_left.items() if env in minutes}
    untimed = {env: share for env, share in runs_left.items() if env not in minutes}
    parts = []
    if timed:
        hours = {env: share * median / 60 for env, (share, median) in timed.items()}
        parts.append(f"about {sum(hours.values()):.1f} h: " + ", ".join(
            f"{env} {hours[env]:.1f} h ({share:.1f} runs' worth of steps at {median:.0f} min a run)"
            for env, (share, median) in timed.items()))
    if untimed:
        parts.append("not timed (no finished run of the scenario yet): " + ", ".join(
            f"{env} {share:.1f} runs' worth of steps" for env, share in untimed.items()))
    return f"{head}: " + "; ".join(parts)


def execute_run(spec: RunSpec, budget: Budget, run_dir: Path, log_path: Path, cores: int,
                extra_train_args=()) -> dict:
    """Bring one run to "done"; returns what happened. Commands run in the project folder."""
    state = run_state(spec, budget, run_dir)
    result = {"name": spec.name, "before": state, "status": "skipped" if state == "done" else "ran"}
    if state == "done":
        return result
    if _stop_signal is not None:  # the grid is stopping: start nothing new
        return {**result, "status": "stopped"}
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    commands = []
    if state in ("new", "interrupted"):
        commands.append(train_command(spec, budget, run_dir, extra_train_args, resume=state == "interrupted"))
    commands.append(test_command(spec, budget, run_dir, n_envs=max(1, cores)))
    started = time.time()
    with open(log_path, "a") as log:
        for command in commands:
            log.write(f"$ {shlex.join(command)}\n")
            log.flush()
            returncode = run_command(command, log)
            if _stop_signal is not None:
                result["status"] = "stopped"
                break
            if returncode != 0:
                result.update(status="failed", error=f"{Path(command[1]).name} exited with {returncode}; "
                                                     f"see {log_path}")
                break
    result["wall_time_s"] = round(time.time() - started, 1)
    return result


# Stopping: SIGINT (Ctrl-C) or SIGTERM to grid.py is passed on to the train.py and evaluate.py processes
# running (train.py then writes a checkpoint and exits), and no new command starts. Each command runs in
# its own session, so a Ctrl-C in the terminal reaches grid.py alone, which passes it on once.
_stop_signal: int | None = None
_running: set = set()  # the commands' processes now running


def run_command(command: list[str], log) -> int:
    """Run one command in the project folder, its output to `log`; returns its exit code."""
    process = subprocess.Popen(command, cwd=PROJECT_DIR, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    _running.add(process)
    try:
        if _stop_signal is not None:  # the stop came while it started
            process.send_signal(_stop_signal)
        return process.wait()
    except BaseException:  # this task itself was cancelled (Ray): the command must not outlive it
        process.send_signal(signal.SIGTERM)
        process.wait()
        raise
    finally:
        _running.discard(process)


def _pass_stop_on(signum, frame) -> None:
    global _stop_signal
    _stop_signal = signum  # a second one is passed on again: train.py then stops at once
    for process in list(_running):
        process.send_signal(signum)


# --------------------------------------------------------------------------------------------------
# 3. Running the grid: local processes or Ray tasks
# --------------------------------------------------------------------------------------------------


def cores_per_run(budget: Budget, available: int) -> int:
    return max(1, min(budget.n_envs, available))


def run_local(specs, budget: Budget, out_dir: Path, jobs: int | None, extra_train_args=(), progress=True) -> list[dict]:
    """Runs in parallel, as many at a time as the machine's cores allow (or --jobs)."""
    available = os.cpu_count() or 1
    cores = cores_per_run(budget, available)
    jobs = jobs or max(1, available // cores)
    results = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(execute_run, spec, budget, out_dir / "runs" / spec.name,
                               out_dir / "logs" / f"{spec.name}.log", cores, extra_train_args): spec
                   for spec in specs}
        for future in _as_completed(futures, len(specs), progress):
            results.append(future.result())
            if results[-1]["status"] != "stopped":
                _report(results[-1])
    return results


def _as_completed(futures, total, progress):
    iterator = concurrent.futures.as_completed(futures)
    if not progress:
        return iterator
    from tqdm import tqdm

    return tqdm(iterator, total=total, desc="grid runs", unit="run")


def _report(result: dict) -> None:
    line = f"{result['name']}: {result['status']}"
    if result["status"] == "ran":
        line += f" ({result['before']}, {result.get('wall_time_s', 0):.0f} s)"
    if "error" in result:
        line += f" - {result['error']}"
    print(line, file=sys.stderr)


def pack_directory(directory: Path) -> bytes | None:
    """A run directory as tar.gz bytes (None if it doesn't exist): how runs travel to and from Ray workers."""
    if not directory.is_dir():
        return None
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        archive.add(directory, arcname=".")
    return buffer.getvalue()


def unpack_directory(data: bytes, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
        archive.extractall(directory, filter="data")


def ray_task(spec_dict: dict, budget_dict: dict, packed_run: bytes | None, cores: int, extra_train_args) -> dict:
    """What one Ray task does on whichever node it lands: unpack the run as it was (to resume it), bring
    it to "done" in a scratch folder, and send the run directory and its log back."""
    spec, budget = RunSpec(**spec_dict), Budget(**budget_dict)
    with tempfile.TemporaryDirectory(prefix="grid-run-") as scratch:
        run_dir, log_path = Path(scratch) / spec.name, Path(scratch) / "run.log"
        if packed_run is not None:
            unpack_directory(packed_run, run_dir)
        result = execute_run(spec, budget, run_dir, log_path, cores, extra_train_args)
        result["run"] = pack_directory(run_dir) if result["status"] != "skipped" else None
        result["log"] = log_path.read_text() if log_path.exists() else ""
        result["node"] = os.uname().nodename
    return result


def run_ray(specs, budget: Budget, out_dir: Path, address: str, extra_train_args=(), progress=True,
            num_cpus: int | None = None) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise SystemExit("grid.py: error: --ray needs Ray: pip install -r requirements-ray.txt") from None

    # The project folder is the job's working_dir, so every node runs this very train.py/evaluate.py.
    excludes = [".git", ".venv", ".ci-venv", "runs", "grid", "__pycache__", ".wip", "*.pt", "*.gif"]
    runtime_env = {"working_dir": str(PROJECT_DIR), "excludes": excludes}
    if address == "local":  # a fresh single-machine cluster, e.g. for tests
        ray.init(num_cpus=num_cpus or os.cpu_count(), runtime_env=runtime_env, include_dashboard=False,
                 log_to_driver=False)
    else:
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False)
    try:
        cluster_cpus = int(ray.cluster_resources().get("CPU", 1))
        cores = cores_per_run(budget, cluster_cpus)
        remote = ray.remote(num_cpus=cores)(ray_task)
        pending = {}
        for spec in specs:
            run_dir = out_dir / "runs" / spec.name
            if run_state(spec, budget, run_dir) == "done":  # no need to ship a finished run anywhere
                result = {"name": spec.name, "before": "done", "status": "skipped"}
                _report(result)
                pending[ray.put(result)] = spec
                continue
            pending[remote.remote(asdict(spec), asdict(budget), pack_directory(run_dir), cores,
                                  list(extra_train_args))] = spec
        results = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(specs), desc="grid runs (ray)", unit="run")
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            if _stop_signal is not None:  # what the unfinished tasks did since they started is lost
                for ref in pending:
                    ray.cancel(ref)
                break
            if not ready:
                continue
            spec = pending.pop(ready[0])
            result = ray.get(ready[0])
            if result.get("run") is not None:  # gather the run where the user asked
                unpack_directory(result.pop("run"), out_dir / "runs" / spec.name)
            log = result.pop("log", "")
            if log:
                (out_dir / "logs").mkdir(parents=True, exist_ok=True)
                with open(out_dir / "logs" / f"{spec.name}.log", "a") as handle:
                    handle.write(log)
            results.append(result)
            _report(result)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return results
    finally:
        ray.shutdown()


# --------------------------------------------------------------------------------------------------
# 4. Summary across seeds
# --------------------------------------------------------------------------------------------------

SUMMARY_METRICS = (("velocity", "velocity [m/s]"), ("return", "return"), ("early_termination", "early term. %"))


def summarize_grid(done, budget: Budget, out_dir: Path) -> tuple[str, list[dict]]:
    """Mean ± std across seeds (of each seed's test mean) and across all test episodes, per configuration,
    over the `done` runs (trained to the budget and tested in full)."""
    configs: dict[tuple, list[dict]] = {}
    for spec in done:
        test = json.loads((out_dir / "runs" / spec.name / "test.json").read_text())
        key = (spec.groups, spec.env, spec.model, preset_of(spec, budget), spec.actions, spec.max_vehicles)
        configs.setdefault(key, []).append(test)
    rows = []
    for (groups, env, model, preset, actions, max_vehicles), tests in configs.items():
        row = {"groups": "+".join(groups), "env": env, "model": model, "preset": preset, "actions": actions,
               "max_vehicles": max_vehicles, "seeds": len(tests), "global_step": min(t["global_step"] for t in tests),
               "episodes": sum(t["episodes"] for t in tests)}
        for key, _ in SUMMARY_METRICS:
            scale = 100.0 if key == "early_termination" else 1.0
            per_seed = np.array([np.mean(t["per_episode"][key]) for t in tests], dtype=float) * scale
            pooled = np.concatenate([np.asarray(t["per_episode"][key], dtype=float) for t in tests]) * scale
            row[f"{key}_seed_mean"], row[f"{key}_seed_std"] = float(per_seed.mean()), float(per_seed.std())
            row[f"{key}_episode_std"] = float(pooled.std())
        rows.append(row)
    rows.sort(key=lambda r: (r["env"], r["groups"], r["preset"], r["actions"], r["max_vehicles"] or 0, MODELS.index(r["model"])
                             if r["model"] in MODELS else 99))
    header = ("| scenario | groups | model | preset | actions | M | seeds | steps | "
              + " | ".join(label for _, label in SUMMARY_METRICS) + " |")
    lines = [header, "|" + "---|" * (8 + len(SUMMARY_METRICS))]
    for r in rows:
        # one seed has no spread across seeds to show: its mean and the episodes' std only
        cells = [f"{r[f'{key}_seed_mean']:.2f}" + (f" ± {r[f'{key}_seed_std']:.2f}" if r["seeds"] > 1 else "")
                 + f" (ep. ± {r[f'{key}_episode_std']:.2f})" for key, _ in SUMMARY_METRICS]
        lines.append(f"| {r['env']} | {r['groups']} | {r['model']} | {r['preset']} | {r['actions']} | "
                     f"{r['max_vehicles'] or 'default'} | {r['seeds']} | {r['global_step']:,} | " + " | ".join(cells) + " |")
    note = ("\nEach cell: mean over seeds of the per-seed test mean ± its std across seeds (none for one seed) "
            "(ep.: the std across all test episodes of all seeds). Early termination in %.\n")
    return "\n".join(lines) + "\n" + note, rows


def write_reports(specs, budget: Budget, out_dir: Path) -> Path | None:
    out_dir.mkdir(parents=True, exist_ok=True)
    done = [spec for spec in specs if tested_in_full(spec, budget, out_dir / "runs" / spec.name)]
    table, rows = summarize_grid(done, budget, out_dir)
    (out_dir / "summary.md").write_text(table)
    (out_dir / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    tested = [str(out_dir / "runs" / spec.name) for spec in done]
    if tested:  # evaluate.py's paper-layout table and curves, from the files alone
        subprocess.run([sys.executable, "evaluate.py", *tested, "--plots-only", "--out", str(out_dir / "report")],
                       cwd=PROJECT_DIR, check=False, stdout=subprocess.DEVNULL)
    return out_dir / "summary.md"


# --------------------------------------------------------------------------------------------------
# 5. Command line
# --------------------------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    parser = train.OneLineErrorParser(prog="grid.py",
                                      description="Run the paper's experiment grid (train, test, tables, figures).")
    parser.add_argument("--budget", choices=tuple(BUDGETS), default="small", help="steps and episodes per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="training seeds (default: the budget's: 0; tables: 0 1 2)")
    parser.add_argument("--scenarios", nargs="+", choices=envs.SCENARIOS, default=None,
                        help="scenarios of the main comparison (default: the budget's)")
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="networks to compare")
    parser.add_argument("--no-ablations", dest="ablations", action="store_false",
                        help="only the main comparison, no action-set or scalability runs")
    parser.add_argument("--total-timesteps", type=int, default=None, help="override the budget's steps for every run")
    parser.add_argument("--test-episodes", type=int, default=None, help="override the budget's test episodes")
    parser.add_argument("--n-envs", type=int, default=None, help="override the budget's environments per run")
    parser.add_argument("--eval-every", type=int, default=None, help="override the budget's evaluation interval")
    parser.add_argument("--eval-episodes", type=int, default=None, help="override the budget's evaluation episodes")
    parser.add_argument("--preset", choices=tuple(train.PRESETS), default=None,
                        help="one train.py preset for every main run, instead of the budget's (paper: paper; "
                             "small and tables: short-horizon on roundabout and intersection, highway on highway "
                             "and highway-fast), and no second comparison at the paper's settings")
    parser.add_argument("--train-args", default="", help="extra train.py flags for every new run, e.g. '--hidden 64'")
    parser.add_argument("--simulator", choices=envs.SIMULATORS, default=None,
                        help="train.py --simulator for every new run (default: train.py's, fast; the same "
                             "trajectories as stock highway-env)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default grid/<budget>)")
    parser.add_argument("--jobs", type=int, default=None, help="local runs at a time (default: cores / cores per run)")
    parser.add_argument("--ray", action="store_true", help="run each training run as a Ray task")
    parser.add_argument("--address", default="auto",
                        help="with --ray: 'auto' (the cluster this machine belongs to), 'local' (start one "
                             "here), or ray://HOST:10001 / HOST:6379")
    parser.add_argument("--dry-run", action="store_true",
                        help="list the runs and their commands, estimate the training time left, run nothing")
    parser.add_argument("--report-only", action="store_true",
                        help="write summary.md/.json and the report from the runs tested so far, run nothing")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    args = parser.parse_args(argv)
    for name in ("total_timesteps", "test_episodes", "n_envs", "eval_every", "jobs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be a positive integer, got {value}")
    if args.eval_episodes is not None and args.eval_episodes < 0:
        parser.error(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    if args.ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error("--ray needs Ray: pip install -r requirements-ray.txt")
    return args


def budget_from_args(args) -> Budget:
    budget = BUDGETS[args.budget]
    changes = {}
    if args.total_timesteps is not None:
        changes["steps"] = {env: args.total_timesteps for env in budget.steps}
    if args.test_episodes is not None:
        changes["test_episodes"] = changes["scalability_test_episodes"] = args.test_episodes
    for name in ("n_envs", "eval_episodes"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.eval_every is not None:
        changes["eval_every"] = every(args.eval_every)
    if args.preset is not None:  # one setting for every run: no second comparison at the paper's settings
        changes["presets"] = dict.fromkeys(budget.presets, args.preset)
        changes["paper_settings_scenarios"] = ()
    return Budget(**{**asdict(budget), **changes})


def main(argv=None) -> int:
    global _stop_signal
    args = parse_args(argv)
    _stop_signal = None
    previous = {signum: signal.signal(signum, _pass_stop_on) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        return run_grid(args)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def run_grid(args) -> int:
    budget = budget_from_args(args)
    out_dir = (args.out or Path("grid") / budget.name).resolve()
    specs = build_grid(budget, seeds=args.seeds, scenarios=args.scenarios, models=args.models, ablations=args.ablations)
    extra = shlex.split(args.train_args) + (["--simulator", args.simulator] if args.simulator else [])
    if args.dry_run:
        states = {}  # run name -> state
        for spec in specs:
            run_dir = out_dir / "runs" / spec.name
            states[spec.name] = state = run_state(spec, budget, run_dir)
            print(f"# {spec.name} [{'+'.join(spec.groups)}]: {state}")
            print(shlex.join(train_command(spec, budget, run_dir, extra)))
        tally = collections.Counter(states.values())
        counts = ", ".join(f"{tally[s]} {s}" for s in ("done", "untested", "interrupted", "new") if tally[s])
        print(f"{len(specs)} runs of budget {budget.name!r} in {out_dir}: {counts}", file=sys.stderr)
        print(time_left(specs, budget, out_dir, states), file=sys.stderr)
        return 0
    if args.report_only:
        done = sum(tested_in_full(spec, budget, out_dir / "runs" / spec.name) for spec in specs)
        print(f"{done} of {len(specs)} runs done; summary: {write_reports(specs, budget, out_dir)}", file=sys.stderr)
        return 0
    if mixed := other_task_runs(specs, out_dir, extra):
        print(f"grid.py: error: {out_dir} holds runs of another episode length, and one grid of both would mix "
              f"two tasks ({'; '.join(mixed[:3])}{'; ...' if len(mixed) > 3 else ''}): give another --out, or "
              f"--train-args '--duration N' to continue theirs", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    # The folder holds the budget's whole grid, of which this call may run a part (--scenarios, --models,
    # --seeds, --no-ablations): grid.json and the summary cover the whole, so that a part run last does
    # not replace what the others wrote.
    seeds = sorted(set(budget.seeds) | set(args.seeds or ()))
    whole = build_grid(budget, seeds=seeds)
    (out_dir / "grid.json").write_text(json.dumps({"budget": asdict(budget), "seeds": seeds,
                                                   "runs": [spec.name for spec in whole]}, indent=2) + "\n")
    print(f"{len(specs)} runs, budget {budget.name!r}, output {out_dir}", file=sys.stderr)
    if args.ray:
        results = run_ray(specs, budget, out_dir, args.address, extra, args.progress)
    else:
        results = run_local(specs, budget, out_dir, args.jobs, extra, args.progress)
    if _stop_signal is not None:
        print(f"grid.py: stopped by {signal.Signals(_stop_signal).name}; the runs keep their last checkpoints, "
              f"and the same command continues the grid", file=sys.stderr)
        return 128 + _stop_signal
    summary = write_reports(whole, budget, out_dir)
    failed = [r for r in results if r["status"] == "failed"]
    print(f"summary: {summary}", file=sys.stderr)
    if failed:
        print(f"grid.py: {len(failed)} of {len(results)} runs failed: " + ", ".join(r["name"] for r in failed),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
