"""Train a driving-decision network with PPO on one of the paper's scenarios.

    python train.py --env roundabout                          # the paper's settings (3e6 steps)
    python train.py --env highway-fast --model deepset --total-timesteps 2e5
    python train.py --resume runs/roundabout__decision_perceiver__0__1765000000 --total-timesteps 4e6
    python train.py --help                                    # every setting, with its default

A run directory runs/{env}__{model}__{seed}__{time}/ receives args.json, eval.csv (one row per
evaluation), checkpoint.pt (at each evaluation and at the end) and TensorBoard events
(`tensorboard --logdir runs`).

Defaults are the paper's (§III-A, Stable-Baselines3 PPO otherwise): DecisionPerceiver, nine actions,
24 environments x 64 steps, minibatch 128, 10 epochs, γ 0.95, GAE λ 0.95, value coefficient 0.25,
entropy coefficient 0, clip 0.2, Adam lr 3e-4, gradient norm 0.5, a budget of 1e6 steps (3e6 on the
roundabout), and a greedy evaluation every 1e5 steps on 200 episodes.

Resume is exact: checkpoints are taken between updates and hold, besides the network and the
optimizer, every RNG state, the current observation and every environment's full simulator state
(pickled from the worker), so N steps then --resume to 2N gives the same network as 2N steps.

Contents, top-down:
  1. Args: one field per command-line flag
  2. train(args): seeding, envs, network, the PPO loop, evaluation, checkpoints, logging
  3. the pieces train() uses: network factory, env snapshots, checkpoints, evaluation, resume checks
  4. the command line: argparse generated from Args
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import inspect
import json
import math
import os
import pickle
import random
import sys
import time
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

import baselines
import envs
import evaluate
import ppo

CHECKPOINT_FORMAT = "decision-perceiver/1"
EVAL_SEED_OFFSET = 10_000  # periodic evaluation uses seed + 10_000 onwards (evaluate.py tests from + 20_000)
EVAL_FIELDS = ("global_step", "episodes", "velocity_mean", "velocity_std", "return_mean", "return_std",
               "early_termination_rate", "crash_rate", "length_mean", "wall_time_s")
MODEL_SIZE_FIELDS = ("n_latents", "latent_dim", "n_heads", "hidden", "embed_dim")
# Settings a resumed run may change; every other one must stay what the run was started with.
RESUMABLE_CHANGES = ("total_timesteps", "eval_every", "eval_episodes", "eval_envs", "device", "async_envs",
                     "double_buffer", "torch_threads", "update_threads", "progress")


def flag(default, help: str, **argparse_kwargs):
    """A dataclass field that is also a command-line flag: its help text and argparse extras."""
    return field(default=default, metadata={"help": help, **argparse_kwargs})


# --------------------------------------------------------------------------------------------------
# 1. Settings
# --------------------------------------------------------------------------------------------------


@dataclass
class Args:
    # the task
    env: str | None = flag(None, "scenario (required unless --resume)", choices=envs.SCENARIOS)
    model: str = flag("decision_perceiver", "network", choices=tuple(baselines.MODELS))
    actions: str = flag("nine", "action set: the paper's nine meta-actions or highway-env's five",
                        choices=envs.ACTION_SETS)
    max_vehicles: int | None = flag(None, "observed vehicles M (default: per scenario, see envs.py)")
    env_config: dict | None = flag(None, "JSON merged over the scenario's highway-env config, e.g. "
                                         "'{\"vehicles_count\": 30}'")
    # network size (None: the model's own default; the paper's sizes)
    n_latents: int | None = flag(None, "DecisionPerceiver: latent queries N (default 4)")
    latent_dim: int | None = flag(None, "DecisionPerceiver: latent width D (default 128)")
    n_heads: int | None = flag(None, "DecisionPerceiver / Ego-attention: attention heads (default 4 / 2)")
    hidden: int | None = flag(None, "width of the agent MLP and of the policy/value heads (default 128)")
    embed_dim: int | None = flag(None, "Ego-attention: embedding width (default 64)")
    # rollouts and budget
    n_envs: int = flag(24, "parallel environments (worker processes)")
    num_steps: int = flag(64, "steps per environment per rollout")
    total_timesteps: int | None = flag(None, "environment steps in total (default 1e6; 3e6 on roundabout)")
    async_envs: bool = flag(True, "environments in worker processes (--no-async-envs: in this process)")
    double_buffer: bool = flag(False, "with worker processes and >= 2 envs: act for one half of the envs while "
                                      "the other half steps (default: one synchronous vector step)")
    # evaluation
    eval_every: int = flag(100_000, "environment steps between evaluations (and checkpoints)")
    eval_episodes: int = flag(200, "greedy episodes per evaluation (0: checkpoints only, no evaluation)")
    eval_envs: int | None = flag(None, "worker processes for evaluation (default: min(n_envs, episodes))")
    # run bookkeeping
    seed: int = flag(0, "seed of the network, the sampling, and env i (seed + i)")
    run_dir: str | None = flag(None, "run directory (default runs/{env}__{model}__{seed}__{time})")
    resume: str | None = flag(None, "continue the run in this directory from its last checkpoint",
                              metavar="RUN_DIR")
    device: str = flag("cpu", "torch device for the network (cpu, cuda, ...)")
    torch_threads: int = flag(1, "torch threads of this process while collecting (the workers use 1)")
    update_threads: int | None = flag(None, "torch threads during the update, while the workers wait "
                                            "(default: --torch-threads)")
    progress: bool = flag(True, "show a progress bar")
    # PPO (Stable-Baselines3's names in brackets)
    learning_rate: float = flag(3e-4, "Adam learning rate [learning_rate]")
    anneal_lr: bool = flag(False, "decay the learning rate linearly to 0 over the budget")
    gamma: float = flag(0.95, "discount factor γ [gamma]")
    gae_lambda: float = flag(0.95, "GAE λ [gae_lambda]")
    minibatch_size: int = flag(128, "samples per gradient step [batch_size]")
    update_epochs: int = flag(10, "passes over each rollout [n_epochs]")
    norm_adv: bool = flag(True, "normalise advantages per minibatch [normalize_advantage]")
    clip_coef: float = flag(0.2, "PPO clip range ε [clip_range]")
    clip_vloss: bool = flag(False, "clip the value loss with the same ε (PPO2) [clip_range_vf]")
    ent_coef: float = flag(0.0, "entropy coefficient c2 [ent_coef]")
    vf_coef: float = flag(0.25, "value loss coefficient c1 [vf_coef]")
    max_grad_norm: float = flag(0.5, "global gradient-norm clip [max_grad_norm]")
    target_kl: float | None = flag(None, "stop an update early once approximate KL exceeds this [target_kl]")


class UsageError(ValueError):
    """A mistake in the settings; the command line prints it as a usage error, no traceback."""


class TrainingError(RuntimeError):
    """Training cannot go on (NaN loss, dead worker); the command line prints it, no traceback."""


# --------------------------------------------------------------------------------------------------
# 2. Training
# --------------------------------------------------------------------------------------------------


def train(args: Args) -> str:
    """Train with PPO as `args` says and return the run directory (see the module docstring)."""
    args, checkpoint = prepare(args)  # validated, defaults filled in; the checkpoint when resuming
    torch.set_num_threads(args.torch_threads)
    update_threads = args.update_threads or args.torch_threads
    device = torch.device(args.device)
    batch_size = args.n_envs * args.num_steps
    num_updates = math.ceil(args.total_timesteps / batch_size)

    # ---- seeding: everything random in this process follows from args.seed ----
    # (env i is seeded with seed + i by make_train_envs; evaluation uses seed + 10_000 onwards; a resumed
    # run overwrites all of this with the states saved in its checkpoint)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    # ---- run directory ----
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / "args.json", json.dumps(asdict(args), indent=2) + "\n")
    eval_csv = run_dir / "eval.csv"

    # ---- environments, network, optimizer, rollout storage ----
    train_envs = make_train_envs(args)
    failed, writer, bar = True, None, None
    try:
        model = build_model(asdict(args)).to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=1e-5,  # eps: SB3's
                                     fused=device.type in ("cpu", "cuda"))  # one kernel for all parameters
        buffer = ppo.RolloutBuffer(args.num_steps, args.n_envs, train_envs.single_observation_space)
        tracker = ppo.EpisodeTracker(args.n_envs)
        next_obs, _ = train_envs.reset(seed=args.seed)
        counters = {"global_step": 0, "update": 0, "last_checkpoint_step": 0, "wall_time_s": 0.0}
        if checkpoint is not None:
            model.load_state_dict(checkpoint["model"])
            optimizer.load_state_dict(checkpoint["optimizer"])
            restore_env_states(train_envs, checkpoint["env_states"])
            next_obs = {k: v.numpy().copy() for k, v in checkpoint["next_obs"].items()}
            tracker.load_state_dict({k: v.numpy() for k, v in checkpoint["episode_tracker"].items()})
            counters.update({k: checkpoint[k] for k in ("global_step", "update")},
                            last_checkpoint_step=checkpoint["global_step"],
                            wall_time_s=checkpoint.get("wall_time_s", 0.0))
            set_rng_state(checkpoint["rng"])  # last: building the network above drew from the RNG
            keep_eval_rows_up_to(eval_csv, checkpoint["global_step"])
        last_eval = last_eval_summary(eval_csv)

        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        writer = SummaryWriter(str(run_dir), purge_step=counters["global_step"] or None)
        bar = tqdm(total=args.total_timesteps, initial=counters["global_step"], unit="step", unit_scale=True,
                   dynamic_ncols=True, disable=not args.progress, desc=f"{args.env} {args.model}")
        if last_eval:
            bar.set_postfix_str(last_eval)
        session_start = time.perf_counter()
        # seconds of this session: loop_s = the whole loop (rollouts, updates, logging) but evaluations
        # and checkpoints, as bench/bench_train.py compares it
        timing = {"loop_s": 0.0, "rollout_s": 0.0, "update_s": 0.0, "eval_s": 0.0, "checkpoint_s": 0.0,
                  "env_steps": 0, "process_cpu_s": 0.0}
        session_cpu_start = time.process_time()

        def save_checkpoint():
            t = time.perf_counter()
            timing["loop_s"] = t - session_start - timing["eval_s"] - timing["checkpoint_s"]
            timing["process_cpu_s"] = time.process_time() - session_cpu_start  # this process only
            wall = counters["wall_time_s"] + t - session_start
            write_checkpoint(run_dir / "checkpoint.pt", model, optimizer, args, counters, train_envs, next_obs,
                             tracker, wall, timing)
            counters["last_checkpoint_step"] = counters["global_step"]
            timing["checkpoint_s"] += time.perf_counter() - t

        # ---- the PPO loop: collect a rollout, compute advantages, optimise, log, evaluate ----
        while counters["global_step"] < args.total_timesteps:
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = args.learning_rate * (1 - counters["update"] / num_updates)

            t0 = time.perf_counter()
            model.train()
            try:
                next_obs, episodes = ppo.collect_rollout(train_envs, model, buffer, next_obs, tracker, device)
            except (EOFError, BrokenPipeError, ConnectionResetError):
                # a worker died (killed, out of memory): we hold the only other end of its pipe, so
                # its death shows as a closed pipe, never as a hang
                raise TrainingError(describe_dead_workers(train_envs)) from None
            except RuntimeError as error:
                if "probability tensor" not in str(error):
                    raise
                raise TrainingError(stopped_message(args, counters, "the policy's action probabilities "
                                                    "are NaN or infinite")) from None
            advantages, returns = ppo.compute_gae(buffer.rewards, buffer.values, buffer.next_values,
                                                  buffer.terminations, buffer.episode_ends, args.gamma,
                                                  args.gae_lambda)
            t1 = time.perf_counter()
            if update_threads != args.torch_threads:
                torch.set_num_threads(update_threads)  # the workers wait for us now
            try:
                stats = ppo.update(
                    model, optimizer, buffer.flatten(advantages, returns, device),
                    update_epochs=args.update_epochs, minibatch_size=args.minibatch_size,
                    clip_coef=args.clip_coef, clip_vloss=args.clip_vloss, norm_adv=args.norm_adv, ent_coef=args.ent_coef, vf_coef=args.vf_coef,
                    max_grad_norm=args.max_grad_norm, target_kl=args.target_kl)
            except ppo.NonFiniteLossError as error:
                raise TrainingError(stopped_message(args, counters, str(error))) from None
            finally:
                if update_threads != args.torch_threads:
                    torch.set_num_threads(args.torch_threads)
            t2 = time.perf_counter()
            timing["rollout_s"] += t1 - t0
            timing["update_s"] += t2 - t1
            timing["env_steps"] += batch_size
            counters["global_step"] += batch_size
            counters["update"] += 1
            step = counters["global_step"]

            # ---- logging ----
            for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"):
                writer.add_scalar(f"losses/{key}", stats[key], step)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], step)
            writer.add_scalar("charts/SPS", timing["env_steps"] / (time.perf_counter() - session_start), step)
            if episodes:
                writer.add_scalar("charts/episode_return", np.mean([e["return"] for e in episodes]), step)
                writer.add_scalar("charts/episode_length", np.mean([e["length"] for e in episodes]), step)
                writer.add_scalar("charts/early_termination_rate",
                                  np.mean([e["early_termination"] for e in episodes]), step)
            bar.update(batch_size)

            # ---- evaluation and checkpoint at every eval_every boundary crossed, and at the end ----
            boundary = step // args.eval_every > counters["last_checkpoint_step"] // args.eval_every
            if boundary or step >= args.total_timesteps:
                if args.eval_episodes > 0:
                    t = time.perf_counter()
                    summary = run_evaluation(model, args, device)
                    timing["eval_s"] += time.perf_counter() - t
                    row = {"global_step": step, "episodes": args.eval_episodes,
                           **{k: summary[k] for k in EVAL_FIELDS[2:-1]},
                           "wall_time_s": round(counters["wall_time_s"] + time.perf_counter() - session_start, 2)}
                    append_eval_row(eval_csv, row)
                    for key in EVAL_FIELDS[2:-1]:
                        writer.add_scalar(f"eval/{key}", summary[key], step)
                    last_eval = format_eval(row)
                    bar.set_postfix_str(last_eval)
                    bar.write(f"step {step:>9,}: {last_eval}")
                save_checkpoint()
        failed = False
    finally:
        for closable in (bar, writer):
            if closable is not None:
                closable.close()
        close_envs(train_envs, failed)
    return str(run_dir)


def stopped_message(args: Args, counters: dict, reason: str) -> str:
    where = f"update {counters['update'] + 1} (after {counters['global_step']:,} steps)"
    kept = (f"the last good checkpoint ({counters['last_checkpoint_step']:,} steps) is kept in "
            f"{Path(args.run_dir) / 'checkpoint.pt'}" if counters["last_checkpoint_step"] > 0
            else "no checkpoint had been written yet")
    return (f"training stopped at {where}: {reason}; {kept}. A smaller --learning-rate or "
            f"--max-grad-norm usually avoids this")


# --------------------------------------------------------------------------------------------------
# 3. The pieces
# --------------------------------------------------------------------------------------------------


def build_model(args_dict: dict) -> torch.nn.Module:
    """The network a (saved) args dict describes: its model name, scenario, action set and size flags."""
    model_class = baselines.MODELS[args_dict["model"]]
    sizes = {k: args_dict[k] for k in MODEL_SIZE_FIELDS if args_dict.get(k) is not None}
    accepted = {name for name, p in inspect.signature(model_class).parameters.items()
                if p.kind is not inspect.Parameter.VAR_KEYWORD}
    unknown = [k for k in sizes if k not in accepted]
    if unknown:
        usable = [f"--{k.replace('_', '-')}" for k in MODEL_SIZE_FIELDS if k in accepted]
        raise ValueError(f"{', '.join('--' + k.replace('_', '-') for k in unknown)} does not apply to "
                         f"{args_dict['model']} (its size flags: {', '.join(usable) or 'none'})")
    return model_class(envs.n_actions(args_dict["env"], args_dict.get("actions", "nine")), **sizes)


# ---- environments ----

def make_train_envs(args: Args) -> ppo.EnvGroups:
    """args.n_envs copies of the scenario, env i seeded with seed + i, SAME_STEP autoreset: one group,
    or two groups of worker processes with --double-buffer (see ppo.EnvGroups; needs async envs and
    at least 2 of them)."""
    n_groups = 2 if args.double_buffer and args.async_envs and args.n_envs >= 2 else 1
    bounds = np.linspace(0, args.n_envs, n_groups + 1).round().astype(int)  # group g: envs bounds[g]..bounds[g+1]-1
    groups = []
    try:
        for start, stop in zip(bounds[:-1], bounds[1:]):
            groups.append(envs.make_vec_env(args.env, int(stop - start), seed=args.seed + int(start),
                                            asynchronous=args.async_envs, actions=args.actions,
                                            max_vehicles=args.max_vehicles, config=args.env_config))
    except BaseException:
        for group in groups:
            group.close()
        raise
    return ppo.EnvGroups(groups)


def worker_processes(train_envs: ppo.EnvGroups) -> list:
    """The worker processes, env i's at index i (none for in-process envs)."""
    return [p for group in train_envs.envs for p in getattr(group, "processes", [])]


def describe_dead_workers(train_envs: ppo.EnvGroups) -> str:
    dead = [(i, p.exitcode) for i, p in enumerate(worker_processes(train_envs)) if p.exitcode is not None]
    detail = ", ".join(f"worker {i} (exit code {code})" for i, code in dead) or "a worker"
    return (f"an environment worker process died: {detail}. Nothing was saved since the last checkpoint; "
            f"--resume continues from it")


def close_envs(train_envs: ppo.EnvGroups, failed: bool = False) -> None:
    """Close the envs; after a failure (or with a dead worker) kill the workers instead of asking them,
    since a polite close would wait for answers from a process that is gone."""
    processes = worker_processes(train_envs)
    if not failed and all(p.exitcode is None for p in processes):
        try:
            for group in train_envs.envs:
                group.close()
            return
        except (EOFError, OSError):
            pass
    for process in processes:
        if process.is_alive():
            process.kill()
    for process in processes:
        process.join(timeout=10)
    for group in train_envs.envs:
        for pipe in getattr(group, "parent_pipes", []):
            if pipe is not None:
                pipe.close()
        group.closed = True


def env_states(train_envs: ppo.EnvGroups) -> list[bytes]:
    """Each sub-env's full simulator state, pickled: road, vehicles, RNG, step counter, wrappers.

    `call("env")` returns what the outermost wrapper (gym.make's OrderEnforcing, whose only state is
    "has been reset") wraps, i.e. every inner wrapper and the highway-env env with its np_random.
    A pickled copy continues exactly like the original (trajectories, resets and all)."""
    return [pickle.dumps(state) for group in train_envs.envs for state in group.call("env")]


def restore_env_states(train_envs: ppo.EnvGroups, states: list[bytes]) -> None:
    if len(states) != train_envs.num_envs:
        raise UsageError(f"the checkpoint holds {len(states)} environment states for {train_envs.num_envs} envs")
    for group, envs_g in zip(train_envs.envs, train_envs.slices):
        group.set_attr("env", [pickle.loads(state) for state in states[envs_g]])


# ---- checkpoints ----

def write_atomic(path: Path, text: str) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


def write_checkpoint(path: Path, model, optimizer, args: Args, counters: dict, train_envs, next_obs: dict,
                     tracker: ppo.EpisodeTracker, wall_time_s: float, timing: dict) -> None:
    """checkpoint.pt, written to a temporary file in the same directory and renamed over the old one,
    so an interruption leaves the previous checkpoint intact."""
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "args": asdict(args),
        "global_step": counters["global_step"],
        "update": counters["update"],
        "rng": get_rng_state(),
        # what an exact resume needs besides the above
        "env_states": env_states(train_envs),
        "next_obs": {k: torch.from_numpy(np.array(v)) for k, v in next_obs.items()},
        "episode_tracker": {k: torch.from_numpy(v) for k, v in tracker.state_dict().items()},
        "wall_time_s": wall_time_s,
        "timing": dict(timing),  # this session's seconds per phase (bench/bench_train.py reads them)
    }
    temporary = path.with_name(path.name + ".tmp")
    torch.save(checkpoint, temporary)
    os.replace(temporary, path)


def load_checkpoint(path) -> dict:
    """Read a checkpoint.pt written by train.py; ValueError (one line) for anything else."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"no such file: {path}") from None
    except Exception as error:  # torch raises many types for truncated or foreign files
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(f"not a readable checkpoint ({reason[:200]})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"not a train.py checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    missing = [k for k in ("model", "optimizer", "args", "global_step", "update", "rng") if k not in checkpoint]
    if missing:
        raise ValueError(f"incomplete checkpoint: no {', '.join(missing)}")
    return checkpoint


def get_rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": random.getstate(), "torch": torch.get_rng_state(),
            "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))


class preserved_rng:
    """Leave the python, numpy and torch RNGs as they were (evaluation must not shift training)."""

    def __enter__(self):
        self.state = get_rng_state()

    def __exit__(self, *exc):
        set_rng_state(self.state)


# ---- evaluation ----

def run_evaluation(model, args: Args, device) -> dict:
    """Greedy episodes on separate environments seeded seed + 10_000 onwards -> evaluate.summarize."""
    with preserved_rng():
        try:
            episodes = evaluate.evaluate_policy(
                model, args.env, actions=args.actions, max_vehicles=args.max_vehicles,
                episodes=args.eval_episodes, seed=args.seed + EVAL_SEED_OFFSET,
                n_envs=args.eval_envs or min(args.n_envs, args.eval_episodes), greedy=True, device=device,
                env_config=args.env_config)
        except (EOFError, BrokenPipeError, ConnectionResetError):
            raise TrainingError("an evaluation worker process died; --resume continues from the last "
                                "checkpoint") from None
    return evaluate.summarize(episodes)


def format_eval(row: dict) -> str:
    return (f"eval v {row['velocity_mean']:.2f}±{row['velocity_std']:.2f} m/s  "
            f"R {row['return_mean']:.2f}±{row['return_std']:.2f}  "
            f"early-term {100 * row['early_termination_rate']:.1f}%")


def append_eval_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=EVAL_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def read_eval_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def keep_eval_rows_up_to(path: Path, global_step: int) -> None:
    """On resume: drop rows written after the checkpoint (an evaluation whose checkpoint never landed)."""
    rows = read_eval_rows(path)
    kept = [r for r in rows if int(float(r["global_step"])) <= global_step]
    if len(kept) != len(rows):
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=EVAL_FIELDS)
            writer.writeheader()
            writer.writerows(kept)
        os.replace(temporary, path)


def last_eval_summary(path: Path) -> str:
    rows = read_eval_rows(path)
    if not rows:
        return ""
    return format_eval({k: float(v) for k, v in rows[-1].items() if k in EVAL_FIELDS})


# ---- settings: defaults, checks, resume ----

def default_budget(env: str) -> int:
    return 3_000_000 if env == "roundabout" else 1_000_000


def prepare(args: Args) -> tuple[Args, dict | None]:
    """Check the settings and fill in the defaults that depend on others; with --resume, merge the
    run's saved settings. Returns (args, checkpoint or None). Raises UsageError."""
    checkpoint = None
    if args.resume is not None:
        if args.run_dir is not None and Path(args.run_dir) != resume_dir(args.resume):
            raise UsageError("--run-dir cannot be combined with --resume: a resumed run stays in its directory")
        checkpoint = read_resume_checkpoint(args.resume)
        given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Args)
                 if getattr(args, f.name) != f.default and f.name not in ("resume", "run_dir")}
        args = resume_args(checkpoint, given, args.resume)
    if args.env is None:
        raise UsageError("--env is required (one of: " + ", ".join(envs.SCENARIOS) + ")")
    if args.total_timesteps is None:
        args = dataclasses.replace(args, total_timesteps=default_budget(args.env))
    check_args(args)
    if checkpoint is not None and checkpoint["global_step"] >= args.total_timesteps:
        raise UsageError(f"the run already has {checkpoint['global_step']:,} steps, total_timesteps is "
                         f"{args.total_timesteps:,}: give a larger --total-timesteps to continue")
    if args.run_dir is None:
        args = dataclasses.replace(
            args, run_dir=os.path.join("runs", f"{args.env}__{args.model}__{args.seed}__{int(time.time())}"))
    elif checkpoint is None and (Path(args.run_dir) / "checkpoint.pt").exists():
        raise UsageError(f"{args.run_dir} already holds a run; continue it with --resume {args.run_dir}")
    return args, checkpoint


def check_args(args: Args) -> None:
    for name in ("n_envs", "num_steps", "total_timesteps", "eval_every", "minibatch_size", "update_epochs",
                 "torch_threads"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    for name in ("update_threads", "eval_envs", "max_vehicles", *MODEL_SIZE_FIELDS):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if args.eval_episodes < 0:
        raise UsageError(f"--eval-episodes must be >= 0 (0: no evaluation), got {args.eval_episodes}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {value}")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(args, name) <= 1:
            raise UsageError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    for name in ("ent_coef", "vf_coef"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.target_kl is not None and not args.target_kl > 0:
        raise UsageError(f"--target-kl must be positive, got {args.target_kl}")
    if args.env_config is not None and not isinstance(args.env_config, dict):
        raise UsageError("--env-config must be a JSON object")
    if args.env not in envs.SCENARIOS:
        raise UsageError(f"unknown scenario {args.env!r}; choose one of: {', '.join(envs.SCENARIOS)}")
    if args.model not in baselines.MODELS:
        raise UsageError(f"unknown model {args.model!r}; choose one of: {', '.join(baselines.MODELS)}")
    if args.actions not in envs.ACTION_SETS:
        raise UsageError(f"unknown action set {args.actions!r}; choose one of: {', '.join(envs.ACTION_SETS)}")
    try:
        build_model(asdict(args))  # size flags the model does not take, sizes it cannot use
    except (ValueError, TypeError, AssertionError, RuntimeError) as error:
        raise UsageError(f"cannot build {args.model} with these sizes: {error}") from None
    try:
        torch.empty(0, device=args.device)
    except (RuntimeError, AssertionError) as error:
        raise UsageError(f"--device {args.device}: {str(error).splitlines()[0]}") from None


def resume_dir(resume: str) -> Path:
    """--resume takes a run directory (or its checkpoint.pt)."""
    return Path(resume) if not Path(resume).is_file() else Path(resume).parent


def read_resume_checkpoint(resume: str) -> dict:
    path = Path(resume)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.exists():
        raise UsageError(f"--resume {resume}: no checkpoint.pt there (is it a run directory of train.py?)")
    try:
        return load_checkpoint(path)
    except ValueError as error:
        raise UsageError(f"--resume {resume}: {error}") from None


def resume_args(checkpoint: dict, given: dict, resume: str) -> Args:
    """The saved settings, with the `given` ones that a resumed run may change (RESUMABLE_CHANGES)."""
    saved = checkpoint["args"]
    known = {f.name for f in dataclasses.fields(Args)}
    for name, value in given.items():
        if name in RESUMABLE_CHANGES or saved.get(name) == value:
            continue
        flag_name = "--" + name.replace("_", "-")
        raise UsageError(f"{flag_name} {value} does not match the run being resumed ({flag_name} "
                         f"{saved.get(name)}); a resumed run keeps its settings except "
                         + ", ".join("--" + n.replace("_", "-") for n in RESUMABLE_CHANGES))
    merged = {k: v for k, v in saved.items() if k in known}
    merged.update({k: v for k, v in given.items() if k in RESUMABLE_CHANGES})
    merged.update(resume=str(resume), run_dir=str(resume_dir(resume)))
    return Args(**merged)


# --------------------------------------------------------------------------------------------------
# 4. Command line
# --------------------------------------------------------------------------------------------------


def _number(kind):
    """argparse type accepting 1e6 for integers too (integral values only)."""
    def parse(text: str):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if kind is int:
            if not value.is_integer():
                raise argparse.ArgumentTypeError(f"not an integer: {text!r}")
            return int(value)
        return value
    parse.__name__ = kind.__name__
    return parse


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(f"not valid JSON ({error})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object, e.g. '{\"vehicles_count\": 30}'")
    return value


def build_parser() -> argparse.ArgumentParser:
    """One flag per Args field (kebab-case); flags not given stay absent from the namespace."""
    parser = argparse.ArgumentParser(
        prog="train.py", argument_default=argparse.SUPPRESS,
        description="Train a driving-decision network with PPO (defaults: the paper's settings).")
    hints = typing.get_type_hints(Args)
    for f in dataclasses.fields(Args):
        kind = hints[f.name]
        base = next((t for t in typing.get_args(kind) if t is not type(None)), kind)
        extra = {k: v for k, v in f.metadata.items() if k != "help"}
        help_text = f.metadata["help"] + ("" if f.default is None else f" (default: {f.default})")
        option = "--" + f.name.replace("_", "-")
        if base is bool:
            parser.add_argument(option, action=argparse.BooleanOptionalAction, help=help_text)
        elif base is dict:
            parser.add_argument(option, type=_json_object, metavar="JSON", help=help_text)
        elif base in (int, float):
            parser.add_argument(option, type=_number(base), help=help_text, **extra)
        else:
            parser.add_argument(option, type=base, help=help_text, **extra)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    given = vars(parser.parse_args(argv))
    try:
        if "resume" in given:
            if "run_dir" in given:
                raise UsageError("--run-dir cannot be combined with --resume: a resumed run stays in its directory")
            checkpoint = read_resume_checkpoint(given["resume"])
            args = resume_args(checkpoint, {k: v for k, v in given.items() if k not in ("resume", "run_dir")},
                               given["resume"])
        else:
            args = Args(**given)
        run_dir = train(args)
    except UsageError as error:
        parser.error(str(error))
    except TrainingError as error:
        print(f"train.py: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ntrain.py: interrupted; --resume RUN_DIR continues from the last checkpoint", file=sys.stderr)
        return 130
    print(f"run directory: {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
