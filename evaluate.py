"""Test trained runs the way the paper does: tables, training curves, videos with attention lines.

    python evaluate.py runs/highway__decision_perceiver__0__*/ runs/highway__deepset__0__*/ --out report/
    python evaluate.py RUN_DIR --episodes 0 --video 3          # only record three episodes
    python evaluate.py RUN_DIR ... --plots-only --out report/  # curves and tables from files, no episodes

Each run is rebuilt from its `checkpoint.pt` alone (the network and the env settings are in the
checkpoint's args; checkpoint.py reads it). Test episodes use the seeds `seed + 20_000` onwards: training uses `seed ..
seed + n_envs - 1` and train.py's periodic evaluation `seed + 10_000` onwards, so the test set is
disjoint from both.

What it writes:
  RUN_DIR/test.json           summary metrics, settings, and every test episode's values
  RUN_DIR/test.csv            the summary as one CSV row
  RUN_DIR/test_episodes.csv   one row per test episode
  RUN_DIR/videos/*.gif        with --video N (MP4 with --video-format mp4 when imageio-ffmpeg is installed)
  OUT/results.md|json|csv     the combined table of all runs (OUT: --out, default <runs' parent>/report)
  OUT/velocity_curves.png     average velocity against training steps per scenario (paper Fig. 3)
  OUT/action_ablation_return.png   training return, nine vs five actions (paper Fig. 5), when runs differ in actions
  OUT/scalability_velocity.png     test velocity against max observed vehicles, when runs differ in it

Contents, top-down:
  1. evaluate_policy / summarize: the episode loop train.py also uses for its periodic evaluation
  2. runs: load a run directory, test it, save its results
  3. the Markdown table in the paper's layout (best bold, second underlined)
  4. plots
  5. videos with attention lines (paper Fig. 1)
  6. command line
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

import baselines
import checkpoint
import envs
import perceiver
from perceiver import model_inputs

# Seed offsets: training envs use seed + i, periodic evaluation seed + 10_000 + k,
# the final test here seed + 20_000 + k. 10_000 apart, so no test episode repeats an earlier one.
TEST_SEED_OFFSET = 20_000

# --------------------------------------------------------------------------------------------------
# 1. Evaluating a policy
# --------------------------------------------------------------------------------------------------


def _per_env_info(info: dict, i: int, ended: bool) -> dict:
    """The step info of sub-env i, as a plain dict.

    In SAME_STEP autoreset mode the vector env has already reset an env whose episode just ended: the
    top-level info then describes the *new* episode's first state, and the last step's info is in
    info["final_info"]. Reading the top level there would lose every crash.
    """
    source = info["final_info"] if ended else info
    return {key: source[key][i] for key in ("speed", "crashed", "early_termination", "arrived")
            if key in source and source[f"_{key}"][i]}


# The signal that stopped the command line, if any. A signal handler's exception is raised wherever the
# main thread happens to be; inside a weakref callback or a __del__ Python prints "Exception ignored"
# and carries on, so the evaluation loop also checks this at every step.
_stop_signal: int | None = None


def stop_on_signal(signum, frame) -> None:
    """evaluate.py's SIGINT and SIGTERM handler: KeyboardInterrupt(signum), now and at the next step."""
    global _stop_signal
    _stop_signal = signum
    raise KeyboardInterrupt(signum)


def raise_if_stopped() -> None:
    if _stop_signal is not None:
        raise KeyboardInterrupt(_stop_signal)


@torch.no_grad()
def evaluate_policy(model, env_name, actions="nine", max_vehicles=None, episodes=10, seed=0,
                    n_envs=2, greedy=True, device="cpu", env_config=None, progress=False,
                    position_scale=None) -> dict:
    """Run `episodes` episodes of a policy and return each episode's metrics as numpy arrays.

    Episode k is played from `env.reset(seed=seed + k)`, whichever worker plays it: a worker whose
    episode ends is reset with the next unplayed episode's seed, and only the first `episodes`
    episodes started are counted. Results therefore do not depend on `n_envs` (greedy or sampled:
    sampling draws from a generator seeded per episode).

    model: model(ego, others, mask) -> (logits, value). greedy: argmax of the logits, else sample.
    Returns {"velocity": mean speed over the episode's steps [m/s], "return": undiscounted sum of
    rewards, "length": steps, "early_termination", "crashed", "arrived" (intersection; else False)}.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    n_envs = max(1, min(int(n_envs), int(episodes)))  # more workers than episodes would idle
    vec_env = envs.make_vec_env(env_name, n_envs, seed=seed, asynchronous=n_envs > 1,
                                actions=actions, max_vehicles=max_vehicles, position_scale=position_scale,
                                config=env_config)
    speed_sum = np.zeros(episodes)
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    early_termination = np.zeros(episodes, dtype=bool)
    crashed = np.zeros(episodes, dtype=bool)
    arrived = np.zeros(episodes, dtype=bool)

    def sampler(k: int) -> torch.Generator | None:
        return None if greedy else torch.Generator().manual_seed(seed + k)

    # episode_of_env[i]: the episode sub-env i is playing, or -1 once no unplayed episode is left
    # (the vector env steps every sub-env, so an idle one keeps running, uncounted).
    episode_of_env = np.arange(n_envs)
    generators = [sampler(k) for k in range(n_envs)]
    next_episode = n_envs
    finished = 0
    with envs.closing(vec_env), _eval_mode(model), _progress_bar(episodes, env_name, progress) as bar:
        obs, _ = vec_env.reset(seed=[seed + k for k in range(n_envs)])
        while finished < episodes:
            raise_if_stopped()
            logits, _value = model(*model_inputs(obs, device))
            if greedy:
                action = logits.argmax(dim=-1)
            else:
                probs = torch.softmax(logits.float(), dim=-1).cpu()
                action = torch.stack([torch.multinomial(probs[i], 1, generator=generators[i])[0]
                                      for i in range(n_envs)])
            obs, reward, terminated, truncated, info = vec_env.step(action.cpu().numpy())
            ended = terminated | truncated

            reseed = np.zeros(n_envs, dtype=bool)
            reset_seeds: list[int | None] = [None] * n_envs
            for i in range(n_envs):
                k = episode_of_env[i]
                if k < 0:
                    continue
                step_info = _per_env_info(info, i, bool(ended[i]))
                returns[k] += reward[i]
                lengths[k] += 1
                speed_sum[k] += step_info["speed"]
                if not ended[i]:
                    continue
                early_termination[k] = step_info["early_termination"]
                crashed[k] = step_info["crashed"]
                arrived[k] = step_info.get("arrived", False)
                finished += 1
                bar.update(1)
                if next_episode < episodes:
                    episode_of_env[i] = next_episode
                    generators[i] = sampler(next_episode)
                    reseed[i], reset_seeds[i] = True, seed + next_episode
                    next_episode += 1
                else:
                    episode_of_env[i] = -1
            if reseed.any():
                # The autoreset already started an unseeded episode: replace it by the seeded one.
                obs, _ = vec_env.reset(seed=reset_seeds, options={"reset_mask": reseed})

    return {
        "velocity": speed_sum / lengths,
        "return": returns,
        "length": lengths,
        "early_termination": early_termination,
        "crashed": crashed,
        "arrived": arrived,
    }


def summarize(episodes_dict: dict) -> dict:
    """Per-episode arrays -> means, standard deviations (over episodes, ddof 0) and rates in [0, 1]."""
    def mean(key):
        return float(np.mean(episodes_dict[key]))

    def std(key):
        return float(np.std(episodes_dict[key]))

    return {
        "velocity_mean": mean("velocity"), "velocity_std": std("velocity"),
        "return_mean": mean("return"), "return_std": std("return"),
        "early_termination_rate": mean("early_termination"),
        "crash_rate": mean("crashed"),
        "length_mean": mean("length"), "length_std": std("length"),
        "arrival_rate": mean("arrived"),
    }


@contextlib.contextmanager
def _eval_mode(model):
    """model.eval() for the block, then back to the mode it was in."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def _progress_bar(total: int, description: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="episode", disable=not enabled, leave=False)


# --------------------------------------------------------------------------------------------------
# 2. Runs: load, test, save
# --------------------------------------------------------------------------------------------------

MODEL_DISPLAY_NAMES = {  # and the paper's row order
    "deepset": "DeepSet",
    "lffds": "LFFDS",
    "ego_attention": "Ego-attention",
    "decision_perceiver": "DecisionPerceiver",
}


class RunError(Exception):
    """A run directory that cannot be used; the command line prints it as one line, exit code 2."""


class NotARunError(RunError):
    """A directory that holds no trained network (a run stopped before its first checkpoint, a report
    folder, any other folder): among several directories it is skipped with a note."""


@dataclass
class Run:
    """One training run: where it is, the args it was trained with, and (when loaded) its network."""

    directory: Path
    args: dict
    model: torch.nn.Module | None = None
    global_step: int | None = None
    test: dict | None = None         # the test record (what test.json holds), once tested or read back
    label: str = ""                  # its row name in tables and legends, set by label_runs

    @property
    def scenario(self) -> str:
        return self.args["env"]

    @property
    def max_vehicles(self) -> int:
        """Observed vehicles M; None in the args means the scenario's default (envs.DEFAULT_MAX_VEHICLES)."""
        return self.args.get("max_vehicles") or envs.DEFAULT_MAX_VEHICLES[self.scenario]

    def env_kwargs(self) -> dict:
        """What make_env needs, from the training args alone."""
        return {**checkpoint.env_kwargs_from_args(self.args), "max_vehicles": self.max_vehicles}


def load_run(directory, with_model: bool = True) -> Run:
    """Read a run directory; with_model rebuilds its network from policy.pt (or from checkpoint.pt,
    which holds the same, for runs without policy.pt). Without the model (plots only), args.json is
    enough. Raises RunError with a one-line reason, NotARunError where the directory holds no network.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise RunError(f"{directory}: no such run directory")
    weights = next((directory / name for name in ("policy.pt", "checkpoint.pt") if (directory / name).is_file()), None)
    has_args = (directory / "args.json").is_file()
    if with_model or not has_args:
        if weights is None:
            raise NotARunError(f"{directory}: {_why_not_a_run(directory, has_args)}")
        try:
            model, saved = checkpoint.load_policy(weights)
        except ValueError as error:
            raise RunError(f"{weights}: {error}") from None
        args = saved["args"]
        run = Run(directory, args, model=model if with_model else None, global_step=saved.get("global_step"))
    else:
        try:
            args = json.loads((directory / "args.json").read_text())
        except (OSError, ValueError) as error:
            raise RunError(f"{directory / 'args.json'}: unreadable ({error})") from None
        if isinstance(args, dict):
            args = checkpoint.args_as_trained(args)
        run = Run(directory, args)
    _check_run_args(args, directory, with_model)
    test_path = directory / "test.json"
    if test_path.is_file():
        try:
            run.test = json.loads(test_path.read_text())
        except ValueError:
            run.test = None  # a broken earlier result is simply recomputed or left out
    return run


def _why_not_a_run(directory: Path, has_args: bool) -> str:
    if has_args:  # train.py wrote its settings, then stopped
        return "the run stopped before its first checkpoint (no policy.pt or checkpoint.pt yet)"
    if any((directory / name).is_file() for name in ("results.md", "velocity_curves.png")):
        return "a report folder of evaluate.py, not a run"
    return "not a run directory of train.py (no policy.pt, checkpoint.pt or args.json)"


def _check_run_args(args, where, with_model: bool = False) -> None:
    """The settings evaluate.py reads from a run's args, checked so a bad run fails with one line."""
    if not isinstance(args, dict):
        raise RunError(f"{where}: its args are not a dict")
    if args.get("env") not in envs.SCENARIOS:
        raise RunError(f"{where}: unknown scenario {args.get('env')!r} in its args")
    if args.get("actions", "nine") not in envs.ACTION_SETS:
        raise RunError(f"{where}: unknown action set {args.get('actions')!r} in its args")
    if with_model and args.get("model") not in baselines.MODELS:
        raise RunError(f"{where}: unknown model {args.get('model')!r} in its args")


def run_test_episodes(run: Run, episodes: int, n_envs: int, greedy: bool = True, device="cpu", progress=True) -> dict:
    """Run the test episodes of a loaded run, save them beside the run, and return the record.

    A test.json already there that holds more episodes of the same test (same network, seeds, greedy or
    not) is kept rather than replaced by the shorter one: the new episodes are compared with its first
    ones, and a line on stderr says whether they are the same (as they are for an unchanged simulator,
    the test episodes being seeded)."""
    earlier = run.test
    test_seed = int(run.args.get("seed", 0)) + TEST_SEED_OFFSET
    kwargs = run.env_kwargs()
    per_episode = evaluate_policy(run.model.to(device), run.scenario, actions=kwargs["actions"],
                                  max_vehicles=kwargs["max_vehicles"], env_config=kwargs["config"],
                                  position_scale=kwargs["position_scale"], episodes=episodes, seed=test_seed,
                                  n_envs=n_envs, greedy=greedy, device=device, progress=progress)
    run.test = {
        "env": run.scenario,
        "model": run.args.get("model"),
        "actions": kwargs["actions"],
        "max_vehicles": kwargs["max_vehicles"],
        "train_seed": run.args.get("seed"),
        "global_step": run.global_step,
        "episodes": episodes,
        "test_seeds": [test_seed, test_seed + episodes - 1],
        "greedy": greedy,
        **summarize(per_episode),
        "per_episode": {key: value.tolist() for key, value in per_episode.items()},
    }
    if covers(earlier, run.test):
        same = all(earlier["per_episode"][key][:episodes] == values for key, values in run.test["per_episode"].items())
        verdict = "the same as" if same else "DIFFERENT from"
        print(f"{run.directory}: these {episodes} test episodes are {verdict} the first {episodes} of its "
              f"test.json ({earlier['episodes']} episodes), which is kept", file=sys.stderr)
    else:
        save_test(run)
    return run.test


def covers(earlier: dict | None, new: dict) -> bool:
    """Whether an earlier test record holds more episodes of the same test as `new` (a longer prefix of
    the same seeds, the same network step, greedy or not)."""
    if not isinstance(earlier, dict) or not isinstance(earlier.get("per_episode"), dict):
        return False
    same_test = all(earlier.get(key) == new[key] for key in ("env", "model", "actions", "max_vehicles",
                                                             "global_step", "greedy"))
    return (same_test and earlier.get("test_seeds", [None])[0] == new["test_seeds"][0]
            and earlier.get("episodes", 0) > new["episodes"]
            and set(new["per_episode"]) <= set(earlier["per_episode"]))


SUMMARY_FIELDS = ("env", "model", "actions", "max_vehicles", "train_seed", "global_step", "episodes",
                  "greedy", "velocity_mean", "velocity_std", "return_mean", "return_std",
                  "early_termination_rate", "crash_rate", "length_mean", "length_std", "arrival_rate")


def save_test(run: Run) -> None:
    """test.json (everything), test.csv (the summary row), test_episodes.csv (one row per episode)."""
    checkpoint.write_atomic(run.directory / "test.json", json.dumps(run.test, indent=2) + "\n")
    _write_csv(run.directory / "test.csv", [{k: run.test.get(k) for k in SUMMARY_FIELDS}], SUMMARY_FIELDS)
    per_episode = run.test["per_episode"]
    first_seed = run.test["test_seeds"][0]
    rows = [{"episode": k, "seed": first_seed + k, **{key: values[k] for key, values in per_episode.items()}}
            for k in range(run.test["episodes"])]
    _write_csv(run.directory / "test_episodes.csv", rows, ["episode", "seed", *per_episode])


def _write_csv(path: Path, rows: list[dict], fieldnames) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        writer.writeheader()
        writer.writerows(rows)


def label_runs(runs: list[Run]) -> None:
    """Name each run by its model, plus whatever tells it apart from other runs of that model and
    scenario (action set, observed vehicles, seed; the directory name as a last resort)."""
    for run in runs:
        peers = [r for r in runs if r.scenario == run.scenario and r.args.get("model") == run.args.get("model")]
        details = []
        settings = {"actions": (lambda r: r.args.get("actions", "nine"), "{} actions"),
                    "max_vehicles": (lambda r: r.max_vehicles, "M={}"),
                    "seed": (lambda r: r.args.get("seed"), "seed {}")}
        for read, text in settings.values():
            if len({str(read(r)) for r in peers}) > 1:
                details.append(text.format(read(run)))
        label = MODEL_DISPLAY_NAMES.get(run.args.get("model"), str(run.args.get("model")))
        run.label = f"{label} ({', '.join(details)})" if details else label
    for run in runs:  # still ambiguous: identical settings, different directories
        if sum(r.label == run.label and r.scenario == run.scenario for r in runs) > 1:
            run.label = f"{run.label} [{run.directory.name}]"


def sort_runs(runs: list[Run]) -> list[Run]:
    """Scenario order of envs.SCENARIOS, then the paper's model order, then the settings."""
    model_order = list(MODEL_DISPLAY_NAMES)

    def key(run):
        model = run.args.get("model")
        return (envs.SCENARIOS.index(run.scenario),
                model_order.index(model) if model in model_order else len(model_order),
                str(run.args.get("actions", "nine")) != "nine", run.max_vehicles,
                int(run.args.get("seed") or 0), run.label)

    return sorted(runs, key=key)


# --------------------------------------------------------------------------------------------------
# 3. The table
# --------------------------------------------------------------------------------------------------

@dataclass
class Column:
    """One metric column: how to read its mean and std from a test record, how to print it, which way is better."""

    title: str
    mean: Callable[[dict], float]
    std: Callable[[dict], float]
    digits: int
    better: str | None  # "higher", "lower", or None (not ranked)
    only_for: tuple = field(default_factory=tuple)  # scenarios where it applies; () = all


def _rate_percent(key):
    return lambda t: 100.0 * t[key]


def _bernoulli_std_percent(key):
    # The std over episodes of a 0/1 outcome with rate p is sqrt(p (1 - p)).
    return lambda t: 100.0 * math.sqrt(max(t[key] * (1.0 - t[key]), 0.0))


COLUMNS = (
    Column("Velocity [m/s] ↑", lambda t: t["velocity_mean"], lambda t: t["velocity_std"], 2, "higher"),
    Column("Return ↑", lambda t: t["return_mean"], lambda t: t["return_std"], 2, "higher"),
    Column("Early term. [%] ↓", _rate_percent("early_termination_rate"),
           _bernoulli_std_percent("early_termination_rate"), 1, "lower"),
    Column("Crash [%] ↓", _rate_percent("crash_rate"), _bernoulli_std_percent("crash_rate"), 1, "lower"),
    # Length is not ranked: longer is better on highway (survival), shorter on intersection (arrival).
    Column("Length [steps]", lambda t: t["length_mean"], lambda t: t["length_std"], 1, None),
    Column("Arrival [%] ↑", _rate_percent("arrival_rate"), _bernoulli_std_percent("arrival_rate"), 1,
           "higher", only_for=("intersection",)),
)


def _rank_marks(values: list[float], better: str | None) -> list[str]:
    """'best' / 'second' / '' per value, ranked on the printed values so visible ties share a rank
    (as in the paper, where two 0.000 early-termination rates are both bold and the next is underlined)."""
    if better is None or len(values) < 2:
        return [""] * len(values)
    distinct = sorted(set(values), reverse=(better == "higher"))
    best, second = distinct[0], (distinct[1] if len(distinct) > 1 else None)
    return ["best" if v == best else "second" if v == second else "" for v in values]


def markdown_table(runs: list[Run]) -> str:
    """One Markdown table, rows grouped per scenario (scenario named on its first row), one row per
    run; per scenario and column the best mean in bold, the second underlined."""
    tested = [run for run in runs if run.test is not None]
    scenarios = [s for s in envs.SCENARIOS if any(run.scenario == s for run in tested)]
    columns = [c for c in COLUMNS if not c.only_for or any(s in c.only_for for s in scenarios)]
    lines = ["| Scenario | Model | Episodes | " + " | ".join(c.title for c in columns) + " |",
             "|---|---|---:|" + "---:|" * len(columns)]
    for scenario in scenarios:
        group = [run for run in tested if run.scenario == scenario]
        cells = [[] for _ in group]
        for column in columns:
            applies = not column.only_for or scenario in column.only_for
            means = [round(column.mean(run.test), column.digits) for run in group]
            marks = _rank_marks(means, column.better) if applies else [""] * len(group)
            for row, run, mean, mark in zip(cells, group, means, marks):
                if not applies:
                    row.append("–")
                    continue
                text = f"{mean:.{column.digits}f}"
                text = f"**{text}**" if mark == "best" else f"<u>{text}</u>" if mark == "second" else text
                row.append(f"{text} ± {column.std(run.test):.{column.digits}f}")
        for index, (run, row) in enumerate(zip(group, cells)):
            name = scenario if index == 0 else ""
            lines.append(f"| {name} | {run.label} | {run.test['episodes']} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def save_combined(runs: list[Run], out_dir: Path, table: str) -> None:
    """results.md (the table), results.json and results.csv (one summary row per run)."""
    tested = [run for run in runs if run.test is not None]
    rows = [{"run": str(run.directory), "label": run.label, **{k: run.test.get(k) for k in SUMMARY_FIELDS}}
            for run in tested]
    (out_dir / "results.md").write_text(table)
    (out_dir / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    _write_csv(out_dir / "results.csv", rows, ["run", "label", *SUMMARY_FIELDS])


# --------------------------------------------------------------------------------------------------
# 4. Plots
# --------------------------------------------------------------------------------------------------


def read_eval_csv(run: Run) -> dict[str, np.ndarray] | None:
    """A run's periodic evaluations (train.py's eval.csv) as columns, or None when it has none."""
    rows = checkpoint.read_rows(run.directory / "eval.csv")
    if not rows:
        return None
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0] if key}


def read_train_csv(run_dir: Path, from_first_update: bool = False) -> dict[str, np.ndarray] | None:
    """A run's training curve (train.py's train.csv: per update, the mean return, length and early
    termination of the training episodes its rollout ended) as columns, the updates that ended none left
    out; None when it has none, or, with from_first_update, when the file starts later (a run trained
    before train.py wrote one and resumed into the code that does). return_std is 0: the file keeps
    the mean only."""
    rows = checkpoint.read_rows(run_dir / "train.csv")
    if from_first_update and (not rows or rows[0]["update"] != "1"):
        return None
    rows = [row for row in rows if row.get("return_mean")]
    if not rows:
        return None
    columns = {key: np.array([float(row[key]) for row in rows])
               for key in ("global_step", "return_mean", "length_mean", "early_termination_rate")}
    return {**columns, "return_std": np.zeros(len(rows))}


def format_steps(steps: float, _position=None) -> str:
    """A compact step count for axis labels, which plain integers would run into each other:
    0, 500, 20k, 1.5M (a matplotlib tick formatter)."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(steps) >= scale:
            return f"{steps / scale:g}{suffix}"
    return f"{steps:g}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; no display here
    import matplotlib.pyplot as plt

    return plt


def _plot_curves(panels: dict[str, list[tuple[str, dict]]], metric: str, ylabel: str, title: str, path: Path) -> None:
    """One panel per scenario; each (label, eval columns) a line of `metric`_mean with ± std shaded."""
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for axis, (scenario, lines) in zip(axes[0], panels.items()):
        for label, columns in lines:
            steps, mean, std = columns["global_step"], columns[f"{metric}_mean"], columns[f"{metric}_std"]
            axis.plot(steps, mean, marker="o" if len(steps) <= 40 else None, markersize=3, label=label)
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2)
        axis.set_title(scenario)
        axis.xaxis.set_major_formatter(format_steps)  # matplotlib wraps a function in a FuncFormatter
        axis.set_xlabel("training steps")
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_velocity_curves(runs: list[Run], out_dir: Path) -> Path | None:
    """Paper Fig. 3: average velocity of the periodic evaluations against steps, per scenario."""
    panels: dict[str, list] = {}
    for run in runs:
        columns = read_eval_csv(run)
        if columns is not None:
            panels.setdefault(run.scenario, []).append((run.label, columns))
    if not panels:
        return None
    path = out_dir / "velocity_curves.png"
    _plot_curves(panels, "velocity", "average velocity [m/s]", "Average velocity during training (± std)", path)
    return path


def action_ablation_panels(runs: list[Run]) -> dict[str, list[tuple[str, dict]]]:
    """Paper Fig. 5's lines, per scenario: the return during training of nine- against five-action runs,
    for the models trained with both action sets (a model trained with one set is no part of the
    ablation). A run's line is its training return (train.csv), as in the paper, or, for a run without
    one, its evaluations' return (eval.csv), labelled so."""
    action_set_names = {"nine": "A_new: nine actions", "five": "A: five actions"}  # the paper's names
    panels: dict[str, list] = {}
    for scenario in envs.SCENARIOS:
        group = [run for run in runs if run.scenario == scenario and read_eval_csv(run) is not None]
        models = [m for m in MODEL_DISPLAY_NAMES
                  if len({run.args.get("actions", "nine") for run in group if run.args.get("model") == m}) > 1]
        for run in group:
            if run.args.get("model") not in models:
                continue
            actions = run.args.get("actions", "nine")
            label = run.label.replace(f"{actions} actions", action_set_names.get(actions, f"{actions} actions"))
            training = read_train_csv(run.directory)
            if training is None:
                panels.setdefault(scenario, []).append((f"{label} (evaluations)", read_eval_csv(run)))
            else:
                panels.setdefault(scenario, []).append((label, training))
    return panels


def plot_action_ablation(runs: list[Run], out_dir: Path) -> Path | None:
    """Paper Fig. 5: action_ablation_panels() drawn, one panel per scenario."""
    panels = action_ablation_panels(runs)
    if not panels:
        return None
    path = out_dir / "action_ablation_return.png"
    _plot_curves(panels, "return", "return", "Training return with and without the finer action set", path)
    return path


def plot_scalability(runs: list[Run], out_dir: Path) -> Path | None:
    """The input-scalability ablation: test velocity against the maximum number of observed vehicles."""
    tested = [run for run in runs if run.test is not None]
    panels = {}
    for scenario in envs.SCENARIOS:
        group = [run for run in tested if run.scenario == scenario]
        if len({run.test["max_vehicles"] for run in group}) >= 2:
            panels[scenario] = group
    if not panels:
        return None
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.6), squeeze=False)
    for axis, (scenario, group) in zip(axes[0], panels.items()):
        by_model: dict[str, list[Run]] = {}
        for run in group:
            by_model.setdefault(run.test["model"], []).append(run)
        for model, model_runs in by_model.items():
            model_runs.sort(key=lambda r: r.test["max_vehicles"])
            axis.errorbar([r.test["max_vehicles"] for r in model_runs], [r.test["velocity_mean"] for r in model_runs],
                          yerr=[r.test["velocity_std"] for r in model_runs], marker="o", capsize=3,
                          label=MODEL_DISPLAY_NAMES.get(model, model))
        axis.set_title(scenario)
        axis.set_xlabel("max observed vehicles M")
        axis.set_ylabel("test velocity [m/s]")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.tight_layout()
    path = out_dir / "scalability_velocity.png"
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


# --------------------------------------------------------------------------------------------------
# 5. Videos with attention lines (paper Fig. 1)
# --------------------------------------------------------------------------------------------------

ATTENTION_COLOUR = (40, 90, 255, 210)  # blue, as the paper's edges; RGBA over the frame
ATTENTION_MAX_WIDTH = 14                # [px] line width for an attention weight of 1


@torch.no_grad()
def attention_to_others(model, obs: dict) -> np.ndarray | None:
    """The ego's attention on each observed vehicle, (M,), or None for models without attention.

    DecisionPerceiver gives (B, n_latents, M): each latent's weights sum to one over the present
    vehicles, and their mean does too. Ego-attention gives (B, M) already.
    """
    if not hasattr(model, "attention_weights"):
        return None
    batch = {key: np.asarray(value)[None] for key, value in obs.items()}
    weights = model.attention_weights(*model_inputs(batch, next(model.parameters()).device))
    if weights.dim() == 3:
        weights = weights.mean(dim=1)
    weights = weights[0].float().cpu().numpy()
    return np.where(np.asarray(obs["mask"]) > 0.5, weights, 0.0)


def draw_attention(frame: np.ndarray, env, obs: dict, weights: np.ndarray) -> np.ndarray:
    """Draw a line from the ego to each observed vehicle, width proportional to its attention weight.

    The observed vehicle's world position is the ego's plus the observation's (Δx, Δy) (world axes,
    scaled by the env's observation_type.others_scale); highway-env's viewer maps world to pixels with
    `sim_surface.vec2pix`, whose origin the last render placed. So this must follow env.render() for the
    same state as `obs`.
    """
    from PIL import Image, ImageDraw

    surface = env.unwrapped.viewer.sim_surface
    ego_position = np.asarray(env.unwrapped.vehicle.position, dtype=float)
    image = Image.fromarray(frame).convert("RGBA")
    layer = Image.new("RGBA", image.size, (0, 0, 0, 0))
    pen = ImageDraw.Draw(layer)
    ego_pixel = surface.vec2pix(ego_position)
    others = np.asarray(obs["others"], dtype=float)
    position_scale = env.unwrapped.observation_type.others_scale[:2]  # config "position_scale"
    for row, weight in zip(others, weights):
        if weight <= 0:
            continue
        other_pixel = surface.vec2pix(ego_position + row[:2] * position_scale)
        width = max(1, int(round(ATTENTION_MAX_WIDTH * float(weight))))
        pen.line([ego_pixel, other_pixel], fill=ATTENTION_COLOUR, width=width)
    return np.asarray(Image.alpha_composite(image, layer).convert("RGB"))


def record_episode(model, env, seed: int, greedy: bool = True, draw: bool = True, max_steps: int | None = None,
                   device="cpu") -> list[np.ndarray]:
    """Play one episode from reset(seed) and return its frames, one per policy step (and the first).

    Rendering only at policy steps keeps it cheap: env.render() switches highway-env's auto-render on,
    which would draw every intermediate simulation frame of the next step; it is switched off again.
    """
    generator = torch.Generator().manual_seed(seed)
    frames = []

    def capture(obs):
        frame = env.render()
        env.unwrapped.enable_auto_render = False
        weights = attention_to_others(model, obs) if draw else None
        frames.append(draw_attention(frame, env, obs, weights) if weights is not None else frame)

    obs, _ = env.reset(seed=seed)
    capture(obs)
    steps = 0
    while max_steps is None or steps < max_steps:
        batch = {key: np.asarray(value)[None] for key, value in obs.items()}
        with torch.no_grad():
            logits, _ = model(*model_inputs(batch, device))
        if greedy:
            action = int(logits[0].argmax())
        else:
            action = int(torch.multinomial(torch.softmax(logits[0].float().cpu(), -1), 1, generator=generator))
        obs, _, terminated, truncated, _ = env.step(action)
        steps += 1
        capture(obs)
        if terminated or truncated:
            break
    return frames


def _use_offscreen_rendering() -> None:
    # SDL's offscreen driver renders without a display; "dummy" would give black frames.
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    if os.environ["SDL_VIDEODRIVER"] == "dummy":
        print("evaluate.py: warning: SDL_VIDEODRIVER=dummy renders black frames; use offscreen", file=sys.stderr)


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def record_videos(run: Run, n_videos: int, video_format: str = "gif", greedy: bool = True, device="cpu",
                  max_steps: int | None = None) -> list[Path]:
    """Record the first n_videos test episodes of a run to RUN_DIR/videos/, attention lines drawn."""
    import imageio.v3 as iio

    _use_offscreen_rendering()
    kwargs = run.env_kwargs()
    env = envs.make_env(run.scenario, **kwargs, render_mode="rgb_array")
    fps = env.unwrapped.config["policy_frequency"]  # one frame per policy step: real time
    video_dir = run.directory / "videos"
    video_dir.mkdir(exist_ok=True)
    first_seed = int(run.args.get("seed", 0)) + TEST_SEED_OFFSET
    paths = []
    model = run.model.to(device).eval()
    try:
        for k in range(n_videos):
            frames = record_episode(model, env, first_seed + k, greedy=greedy, max_steps=max_steps, device=device)
            path = video_dir / f"test_episode_{k:03d}_seed{first_seed + k}.{video_format}"
            if video_format == "gif":
                iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
            else:
                iio.imwrite(path, np.stack(frames), fps=fps)
            paths.append(path)
    finally:
        env.close()
    return paths


# --------------------------------------------------------------------------------------------------
# 6. Command line
# --------------------------------------------------------------------------------------------------


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line, not the usage text first."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (evaluate.py --help lists every option)\n")


def parse_args(argv=None) -> argparse.Namespace:
    parser = OneLineErrorParser(
        prog="evaluate.py",
        description="Test trained runs (paper's tables), plot their training curves, record videos.")
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR",
                        help="run directories written by train.py; among several, a directory that holds no "
                             "trained network (e.g. an earlier report folder) is skipped with a note")
    parser.add_argument("--episodes", type=int, default=500,
                        help="test episodes per run (paper: 500; 0 = none, e.g. for videos only)")
    parser.add_argument("--n-envs", type=int, default=os.cpu_count() or 1,
                        help="environments played at once, in worker processes")
    parser.add_argument("--sample", action="store_true", help="sample actions instead of the greedy argmax")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the combined table and plots (default: <runs' common parent>/report)")
    parser.add_argument("--plots-only", action="store_true",
                        help="no new episodes: plots, and the table from earlier test.json files")
    parser.add_argument("--video", type=int, default=0, metavar="N", help="record N test episodes per run")
    parser.add_argument("--video-format", choices=("gif", "mp4"), default="gif",
                        help="mp4 needs the imageio-ffmpeg package")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--simulator", choices=envs.SIMULATORS, default=None,
                        help="play on fast (fastsim's accelerated road) or stock highway-env; the trajectories "
                             "are the same (default: the run's own, from its args)")
    parser.add_argument("--attention", choices=perceiver.ATTENTION_FORMS, default=None,
                        help="DecisionPerceiver runs: compute the attention folded or plain, as eq. 4 reads "
                             "(equal up to float rounding; default: the run's own)")
    args = parser.parse_args(argv)
    if args.episodes < 0 or args.video < 0 or args.n_envs < 1:
        parser.error("--episodes and --video must be >= 0, --n-envs >= 1")
    if args.video and args.video_format == "mp4" and not mp4_available():
        parser.error("--video-format mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); GIF works without it")
    return args


def play_with(run: Run, simulator: str | None = None, attention: str | None = None) -> None:
    """Play a loaded run on another simulator or with another form of DecisionPerceiver's attention
    (None: as it was trained). Neither changes what the run learned: the simulators give the same
    trajectories, and the attention's forms the same numbers up to float rounding."""
    if simulator is not None:
        run.args = {**run.args, "simulator": simulator}
    if attention is not None and run.args.get("model") == "decision_perceiver":
        run.args = {**run.args, "attention": attention}
        if run.model is not None:
            run.model.cross_attn.form = attention


def default_out_dir(runs: list[Run]) -> Path:
    parent = Path(os.path.commonpath([str(run.directory.resolve().parent) for run in runs]))
    return parent / "report"


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)  # the env workers need the cores; the networks are small
    need_model = not args.plots_only and (args.episodes > 0 or args.video > 0)
    runs = []
    for directory in args.runs:  # all checked before any episode runs
        try:
            runs.append(load_run(directory, with_model=need_model))
        except NotARunError as error:
            if len(args.runs) == 1:
                print(f"evaluate.py: error: {error}", file=sys.stderr)
                return 2
            print(f"evaluate.py: skipped {error}", file=sys.stderr)
        except RunError as error:
            print(f"evaluate.py: error: {error}", file=sys.stderr)
            return 2
    if not runs:
        print("evaluate.py: error: none of the directories given holds a trained network", file=sys.stderr)
        return 2
    for run in runs:
        play_with(run, simulator=args.simulator, attention=args.attention)
    label_runs(runs)
    runs = sort_runs(runs)

    if not args.plots_only:
        for run in runs:
            raise_if_stopped()
            if args.episodes > 0:
                print(f"{run.directory}: {args.episodes} test episodes ({run.label}, {run.scenario})", file=sys.stderr)
                run_test_episodes(run, args.episodes, args.n_envs, greedy=not args.sample, device=args.device)
            if args.video > 0:
                for path in record_videos(run, args.video, args.video_format, greedy=not args.sample,
                                          device=args.device):
                    print(f"video: {path}")

    out_dir = args.out if args.out is not None else default_out_dir(runs)
    out_dir.mkdir(parents=True, exist_ok=True)
    if any(run.test is not None for run in runs):
        table = markdown_table(runs)
        print(table)
        save_combined(runs, out_dir, table)
        print(f"table: {out_dir / 'results.md'} (also .json, .csv)")
    plots = [plot(runs, out_dir) for plot in (plot_velocity_curves, plot_action_ablation, plot_scalability)]
    for path in plots:
        if path is not None:
            print(f"plot: {path}")
    if args.plots_only and not any(plots) and not any(run.test is not None for run in runs):
        print("evaluate.py: nothing to show: the runs have neither eval.csv nor test.json", file=sys.stderr)
    return 0


if __name__ == "__main__":
    for signum in (signal.SIGINT, signal.SIGTERM):  # SIGTERM as Ctrl-C: workers closed, one line, no traceback
        if signal.getsignal(signum) is not signal.SIG_IGN:  # ignored on purpose, e.g. a `cmd &` job's SIGINT
            signal.signal(signum, stop_on_signal)
    try:
        sys.exit(main())
    except KeyboardInterrupt as interrupt:
        signum = interrupt.args[0] if interrupt.args else signal.SIGINT
        print(f"evaluate.py: stopped by {signal.Signals(signum).name}; the runs tested so far have their "
              f"test.json", file=sys.stderr)
        sys.exit(128 + signum)
