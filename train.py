"""Train a driving-decision network with PPO on one of the paper's scenarios.

    python train.py --env roundabout                          # the paper's settings (3e6 steps)
    python train.py --env highway-fast --model deepset --total-timesteps 2e5
    python train.py --env roundabout --total-timesteps 1e5     # the paper's settings learn it in 1e5 steps
    python train.py --env roundabout --duration 11 --preset short-horizon --total-timesteps 1e5  # highway-env's 11 s
    python train.py --resume runs/roundabout__decision_perceiver__0__1765000000 --total-timesteps 4e6
    python train.py --help                                    # every setting, with its default

A run directory runs/{env}__{model}__{seed}__{time}/ receives args.json, eval.csv (one row per
evaluation), train.csv (one row per update: the training episodes it ended, its losses), machine.json
(the CPU and library versions of each session), TensorBoard events (`tensorboard --logdir runs`),
and policy.pt (the network alone) with checkpoint.pt (everything a resume needs), both at each
evaluation, every --checkpoint-minutes, at the end, and before stopping on Ctrl-C or SIGTERM (which
then exits with one line, status 130 or 143).

Defaults are the paper's (§III-A, Stable-Baselines3 PPO otherwise): DecisionPerceiver, nine actions,
24 environments x 64 steps, minibatch 128, 10 epochs, γ 0.95, GAE λ 0.95, value coefficient 0.25,
entropy coefficient 0, clip 0.2, Adam lr 3e-4, gradient norm 0.5, a budget of 1e6 steps (3e6 on the
roundabout), and a greedy evaluation every 1e5 steps on 200 episodes.

Resume is exact (checkpoint.py): N steps then --resume to 2N gives the same network as 2N steps,
on the same kind of CPU (another CPU's floating-point kernels round differently).

Contents, top-down:
  1. Args: the paper's settings as defaults, one field per command-line flag
  2. train(args): seeding, envs, network, the PPO loop; StopSignals, the messages of a stopped run
  3. what the loop calls: evaluation, logging
  4. settings: defaults that depend on others, checks, resume
  5. the command line: argparse generated from Args
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import signal
import sys
import threading
import time
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import baselines
import checkpoint
import envs
import evaluate
import perceiver
import ppo

EVAL_SEED_OFFSET = 10_000  # periodic evaluation uses seed + 10_000 onwards (evaluate.py tests from + 20_000)
# Settings a resumed run may change; every other one must stay what the run was started with.
RESUMABLE_CHANGES = ("total_timesteps", "eval_every", "eval_episodes", "eval_envs", "checkpoint_minutes",
                     "device", "async_envs", "env_workers", "torch_threads", "progress")

# --------------------------------------------------------------------------------------------------
# 1. Settings
# --------------------------------------------------------------------------------------------------

# Named settings that differ from the paper's (--preset NAME). Each one lists exactly what it changes;
# everything else stays the paper's. A preset changes the learner only (PPO, and the units in which the
# network sees positions), never the task (reward, episode length, traffic, which vehicles are
# observed), so its results are results on highway-env's task. Measured in bench/learning_study.py.
PRESETS = {
    "paper": {},
    # On highway-env's own 11 s roundabout (--duration 11) the reward pays 0.83 per step for standing
    # still and at most 1.0 for driving, while a crash forfeits every step left: with γ 0.95 PPO learns
    # to stop at the entrance. A shorter horizon (highway-env's own PPO example uses γ 0.8) weighs the
    # next steps' speed against the crash risk a few steps ahead, and the policy learns to yield and
    # then go. On the paper's 20 s roundabout the paper's γ 0.95 learns to drive without it (docs/design.md),
    # so there the preset is not needed; it stays for the 11 s task and the intersection.
    "short-horizon": {"gamma": 0.8},
    # On the highway γ 0.95 crawls at the lowest target speed; γ 0.9 looks far enough ahead to gain
    # speed. y, Δy in units of 10 m (not 100 m) put the 4 m lanes 0.4 apart in the input instead of 0.04,
    # which made the policy safer, and a learning rate annealed to 0 settles the policy by the end of a
    # short budget. What each preset gives: docs/learning.md.
    "highway": {"gamma": 0.9, "position_scale": [100.0, 10.0], "anneal_lr": True},
}
PRESET_HELP = {
    "paper": "the paper's settings",
    "short-horizon": "γ 0.8 instead of 0.95, learns highway-env's own 11 s roundabout (--duration 11) and the "
                     "intersection; the paper's 20 s roundabout learns without it (docs/learning.md)",
    "highway": "γ 0.9, --position-scale 100 10 and --anneal-lr, learns the highway in 1e5 steps "
               "(docs/learning.md)",
}


def flag(default, help: str, shown_default=None, paper: bool = False, **argparse_kwargs):
    """A dataclass field that is also a command-line flag: its default, its help text, the default --help
    shows where `default` (None) alone would not say it, and argparse extras. paper=True marks a setting
    of the learner that a preset may change (PAPER_SETTINGS below); its default is the paper's where the
    paper gives one, else Stable-Baselines3's (the paper's PPO) or, for the position scale, which neither
    gives, envs.py's."""
    return field(default=default, metadata={"help": help, "shown_default": shown_default, "paper": paper,
                                            **argparse_kwargs})


@dataclass
class Args:
    """Every setting of a run, one command-line flag each. The defaults are the paper's settings (§III-A),
    Stable-Baselines3's where the paper names none or names SB3's (the learning rate, GAE λ, the clip
    range, max_grad_norm, norm_adv_scope, clip_vloss, target_kl, anneal_lr), envs.py's position scale
    where neither does; paper=True marks those a preset may change."""

    # the task
    env: str | None = flag(None, "scenario (required unless --resume)", choices=envs.SCENARIOS)
    model: str = flag("decision_perceiver", "network", choices=tuple(baselines.MODELS), paper=True)
    actions: str = flag("nine", "action set: the paper's nine meta-actions or highway-env's five",
                        choices=envs.ACTION_SETS, paper=True)
    max_vehicles: int | None = flag(None, "observed vehicles M", "10; 15 on intersection")
    # the paper gives no scales: None is envs.py's, 100 m on both axes
    position_scale: tuple[float, float] | None = flag(
        None, "metres per unit of the observed positions (x, y and Δx, Δy); 100 10 resolves the highway's "
              "4 m lanes", shown_default="100 100", nargs=2, metavar=("X", "Y"), paper=True)
    env_config: dict | None = flag(None, "JSON merged over the scenario's highway-env config, e.g. "
                                         "'{\"vehicles_count\": 30}'")
    duration: int | None = flag(None, "policy steps per episode (highway-env's \"duration\", seconds at 1 Hz)",
                                "40 highway, 30 highway-fast, 13 intersection, 20 roundabout (the paper's; "
                                "highway-env's own is 11)")
    simulator: str = flag("fast", "fast: highway-env with fastsim's accelerated road (the same trajectories, "
                                  "tested frame by frame); stock: highway-env's own code, untouched",
                          choices=envs.SIMULATORS)
    # the network's size (None: the model's own, the paper's)
    n_latents: int | None = flag(None, "DecisionPerceiver: latent queries N", "4")
    latent_dim: int | None = flag(None, "DecisionPerceiver: latent width D", "128")
    n_heads: int | None = flag(None, "DecisionPerceiver / Ego-attention: attention heads", "4 / 2")
    hidden: int | None = flag(None, "width of the agent MLP and of the policy/value heads", "128")
    embed_dim: int | None = flag(None, "Ego-attention: embedding width", "64")
    attention: str | None = flag(None, "DecisionPerceiver: how eq. 4's softmax(QKᵀ/√d)V is computed: folded, the "
                                       "same numbers in fewer operations, or plain, as the paper writes it "
                                       "(perceiver.LatentCrossAttention)", "folded",
                                 choices=perceiver.ATTENTION_FORMS)
    # PPO
    preset: str = flag("paper", "named settings: " + "; ".join(f"{name}: {text}" for name, text in PRESET_HELP.items())
                       + " (a flag given with another value than the paper's wins)", choices=tuple(PRESETS))
    n_envs: int = flag(24, "parallel environments (worker processes)", paper=True)
    num_steps: int = flag(64, "steps per environment per rollout [n_steps]", paper=True)
    total_timesteps: int | None = flag(None, "environment steps in total [total_timesteps]",  # None: by scenario
                                       shown_default="1e6; 3e6 on roundabout", paper=True)
    learning_rate: float = flag(3e-4, "Adam learning rate [learning_rate]", paper=True)
    anneal_lr: bool = flag(False, "decay the learning rate linearly to 0 over the budget", paper=True)
    gamma: float = flag(0.95, "discount factor γ [gamma]", paper=True)
    gae_lambda: float = flag(0.95, "GAE λ [gae_lambda]", paper=True)
    minibatch_size: int = flag(128, "samples per gradient step [batch_size]", paper=True)
    update_epochs: int = flag(10, "passes over each rollout [n_epochs]", paper=True)
    norm_adv: bool = flag(True, "normalise advantages to zero mean, unit std [normalize_advantage]", paper=True)
    norm_adv_scope: str = flag("minibatch", "normalise them per minibatch or once over the whole batch",
                               choices=ppo.NORM_ADV_SCOPES, paper=True)
    clip_coef: float = flag(0.2, "PPO clip range ε [clip_range]", paper=True)
    clip_vloss: bool = flag(False, "clip the value prediction's change from the rollout's values to ±ε (the "
                                   "policy's clip range) and take the larger error (PPO2; CleanRL's clip_vloss; "
                                   "SB3's clip_range_vf is a separate number)", paper=True)
    ent_coef: float = flag(0.0, "entropy coefficient c2 [ent_coef]", paper=True)
    vf_coef: float = flag(0.25, "value loss coefficient c1 [vf_coef]", paper=True)
    max_grad_norm: float = flag(0.5, "global gradient-norm clip [max_grad_norm]", paper=True)
    target_kl: float | None = flag(None, "stop an update early once approximate KL exceeds this [target_kl]",
                                   shown_default="off", paper=True)
    # evaluation
    eval_every: int = flag(100_000, "environment steps between evaluations (each followed by a checkpoint)",
                           paper=True)
    eval_episodes: int = flag(200, "greedy episodes per evaluation (0: checkpoints only)", paper=True)
    eval_envs: int | None = flag(None, "environments for evaluation", "min(n_envs, episodes)")
    # run control
    seed: int = flag(0, "seed of the network, the sampling, and env i (seed + i)")
    run_dir: str | None = flag(None, "run directory", "runs/{env}__{model}__{seed}__{time}")
    resume: str | None = flag(None, "continue the run in this directory from its last checkpoint",
                              metavar="RUN_DIR")
    checkpoint_minutes: float = flag(5.0, "also write a checkpoint after the first update this many minutes "
                                          "after the last one (0: only with evaluations)")
    async_envs: bool = flag(True, "environments in worker processes (--no-async-envs: in this process)")
    env_workers: int | None = flag(None, "worker processes; each steps its share of the n_envs environments in "
                                         "turn (the results are the same for any number)", "min(n_envs, 2 x CPU cores)")
    device: str = flag("cpu", "torch device for the network (cpu, cuda, ...)")
    torch_threads: int = flag(1, "torch threads of this process (the env workers use 1 each)")
    progress: bool = flag(True, "show a progress bar")


# The learner's settings a preset may change, at their defaults (the fields marked paper=True: the paper's
# values, Stable-Baselines3's where it names none): a preset is a dict of the same kind that replaces some.
PAPER_SETTINGS = {f.name: f.default for f in dataclasses.fields(Args) if f.metadata["paper"]}


# --help shows Args in these groups; each starts at the field named here and runs to the next.
FLAG_GROUPS = {
    "env": ("task", None),
    "n_latents": ("network", "A size left out is the model's own, the paper's."),
    "preset": ("PPO", "Names in [brackets] are Stable-Baselines3's for the same setting."),
    "eval_every": ("evaluation", "Greedy episodes on envs seeded seed + 10000 onwards, never trained on."),
    "seed": ("run control", None),
}


class UsageError(ValueError):
    """A mistake in the settings; the command line prints it as a usage error, no traceback."""


class TrainingError(RuntimeError):
    """Training cannot go on (NaN loss, dead worker); the command line prints it, no traceback."""


class Interrupted(Exception):
    """Training stopped on SIGINT (Ctrl-C) or SIGTERM; the message says where the run stands."""

    def __init__(self, signum: int, message: str) -> None:
        super().__init__(message)
        self.signum = signum


# --------------------------------------------------------------------------------------------------
# 2. Training
# --------------------------------------------------------------------------------------------------


def train(args: Args) -> str:
    """Train with PPO as `args` says and return the run directory (see the module docstring).
    Raises UsageError, TrainingError, or Interrupted after a SIGINT or SIGTERM (see StopSignals)."""
    args, saved = prepare(args)  # checked, defaults filled in; with --resume, the run's checkpoint
    torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    batch_size = args.n_envs * args.num_steps
    num_updates = math.ceil(args.total_timesteps / batch_size)
    run_dir = Path(args.run_dir)

    # ---- seeding: everything random in this process follows from args.seed ----
    # (env i is seeded seed + i, periodic evaluation seed + 10_000 onwards; a resumed run then
    # restores every RNG state from its checkpoint)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    # ---- environments, network, optimizer, rollout storage ----
    # StopSignals first, so that the env workers start with the signals handled
    with StopSignals() as stop, envs.closing(envs.make_vec_env(
            args.env, args.n_envs, seed=args.seed, asynchronous=args.async_envs, workers=args.env_workers,
            **checkpoint.env_kwargs_from_args(asdict(args)))) as train_envs:
        run_dir.mkdir(parents=True, exist_ok=True)
        checkpoint.write_atomic(run_dir / "args.json", json.dumps(asdict(args), indent=2) + "\n")
        # the network: one of baselines.MODELS, its sizes from args (None: the model's own, the paper's),
        # one policy output per action (checkpoint.model_from_args rebuilds it the same way from args.json)
        n_actions = envs.n_actions(args.env, args.actions)  # 9, the paper's A_new; 5 on the intersection
        sizes = {name: getattr(args, name) for name in baselines.SIZE_NAMES}
        model = baselines.build_model(args.model, n_actions, attention=args.attention, **sizes).to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=args.learning_rate, eps=1e-5,  # eps: SB3's
                                     fused=device.type in ("cpu", "cuda"))  # one kernel for all parameters
        buffer = ppo.RolloutBuffer(args.num_steps, args.n_envs, train_envs.single_observation_space)
        tracker = ppo.EpisodeTracker(args.n_envs)
        next_obs, _ = train_envs.reset(seed=args.seed)
        counters = {"global_step": 0, "update": 0, "wall_time_s": 0.0}
        if saved is not None:  # exact resume: everything above as the checkpoint left it
            next_obs, counters = checkpoint.restore(saved, model, optimizer, train_envs, tracker)
            for log_file in ("eval.csv", "train.csv"):
                checkpoint.keep_rows_up_to(run_dir / log_file, counters["global_step"])
        last_saved_step, last_saved_time = counters["global_step"], time.monotonic()
        log = RunLog(run_dir, args, counters["global_step"], batch_size)
        if note := checkpoint.record_machine(run_dir / "machine.json", counters["global_step"]):
            log.bar.write(f"train.py: {note}", file=sys.stderr)
        try:
            # ---- the PPO loop: collect a rollout, compute advantages, optimise, log, evaluate ----
            while counters["global_step"] < args.total_timesteps:
                if args.anneal_lr:
                    optimizer.param_groups[0]["lr"] = args.learning_rate * (1 - counters["update"] / num_updates)
                model.train()
                next_obs, episodes = ppo.collect_rollout(train_envs, model, buffer, next_obs, tracker, device)
                advantages, returns = ppo.compute_gae(buffer.rewards, buffer.values, buffer.next_values,
                                                      buffer.terminations, buffer.episode_ends, args.gamma,
                                                      args.gae_lambda)
                stats = ppo.update(model, optimizer, buffer.flatten(advantages, returns, device),
                                   update_epochs=args.update_epochs, minibatch_size=args.minibatch_size,
                                   clip_coef=args.clip_coef, clip_vloss=args.clip_vloss,
                                   norm_adv=args.norm_adv, norm_adv_scope=args.norm_adv_scope,
                                   ent_coef=args.ent_coef, vf_coef=args.vf_coef,
                                   max_grad_norm=args.max_grad_norm, target_kl=args.target_kl)
                counters["global_step"] += batch_size
                counters["update"] += 1
                step = counters["global_step"]
                log.update(step, counters["update"], stats, episodes, optimizer.param_groups[0]["lr"],
                           counters["wall_time_s"] + log.session_seconds(peek=True))

                # ---- an evaluation after each update that crosses a multiple of eval_every, and after
                # the last; a checkpoint with each, every checkpoint_minutes, and before stopping ----
                evaluate_now = step // args.eval_every > (step - batch_size) // args.eval_every
                evaluate_now |= step >= args.total_timesteps
                minutes = (time.monotonic() - last_saved_time) / 60
                if evaluate_now and args.eval_episodes > 0:
                    log.evaluation(step, args.eval_episodes, run_evaluation(model, args, device),
                                   counters["wall_time_s"] + log.session_seconds(peek=True))
                if evaluate_now or stop.received or 0 < args.checkpoint_minutes <= minutes:
                    counters["wall_time_s"] += log.session_seconds()
                    checkpoint.save_policy(run_dir / "policy.pt", asdict(args), model, step)
                    checkpoint.save_checkpoint(run_dir / "checkpoint.pt", asdict(args), model, optimizer,
                                               counters, train_envs, next_obs, tracker)
                    last_saved_step, last_saved_time = step, time.monotonic()
                if stop.received and step < args.total_timesteps:
                    raise Interrupted(stop.received, f"stopped by {signal.Signals(stop.received).name} "
                                      f"after {step:,} steps; {resume_hint(args, last_saved_step)}")
        except (ppo.NonFiniteError, envs.WorkerDiedError) as error:
            raise TrainingError(stopped_message(args, counters, last_saved_step, error)) from None
        except KeyboardInterrupt as error:  # a second signal: stopped at once, mid-update
            signum = signal.Signals(error.args[0] if error.args else signal.SIGINT)
            raise Interrupted(signum, f"stopped by {signum.name} at once, after {counters['global_step']:,} "
                              f"steps; {resume_hint(args, last_saved_step)}") from None
        finally:
            log.close()
    return str(run_dir)


class StopSignals:
    """`with StopSignals() as stop:` SIGINT (Ctrl-C) and SIGTERM (kill, Slurm's time limit, a cancelled
    Ray task) set stop.received, so that the loop stops after the current update, with a checkpoint.
    A second one stops at once: KeyboardInterrupt(signum). Outside the main thread,
    where Python installs no signal handler, it leaves the signals as they are."""

    def __enter__(self):
        self.received, self.previous = None, {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(signum) is not signal.SIG_IGN:  # ignored on purpose, e.g. a `cmd &` job's SIGINT
                    self.previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt(signum)
        self.received = signum

    def __exit__(self, *exc) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)


def resume_hint(args: Args, last_saved_step: int) -> str:
    if last_saved_step == 0:
        return f"it stopped before its first checkpoint, so {args.run_dir} holds nothing to resume"
    return (f"checkpoint of {last_saved_step:,} steps in {Path(args.run_dir) / 'checkpoint.pt'}; "
            f"python train.py --resume {args.run_dir} continues the run")


def stopped_message(args: Args, counters: dict, last_saved_step: int, error: Exception) -> str:
    where = f"update {counters['update'] + 1} (after {counters['global_step']:,} steps)"
    kept = (f"the last good checkpoint ({last_saved_step:,} steps) is kept in "
            f"{Path(args.run_dir) / 'checkpoint.pt'}" if last_saved_step > 0
            else "no checkpoint had been written yet")
    advice = (f"--resume {args.run_dir} continues from it" if isinstance(error, envs.WorkerDiedError)
              else "a smaller --learning-rate or --max-grad-norm usually avoids this")
    return f"training stopped at {where}: {error}; {kept}. {advice[0].upper() + advice[1:]}"


# --------------------------------------------------------------------------------------------------
# 3. Evaluation and logging
# --------------------------------------------------------------------------------------------------


def run_evaluation(model, args: Args, device) -> dict:
    """Greedy episodes on separate environments seeded seed + 10_000 onwards -> evaluate.summarize."""
    with checkpoint.preserved_rng():
        task = checkpoint.env_kwargs_from_args(asdict(args))
        episodes = evaluate.evaluate_policy(
            model, args.env, actions=task["actions"], max_vehicles=task["max_vehicles"],
            position_scale=task["position_scale"], env_config=task["config"],
            episodes=args.eval_episodes, seed=args.seed + EVAL_SEED_OFFSET,
            n_envs=args.eval_envs or min(args.n_envs, args.eval_episodes), greedy=True, device=device)
    return evaluate.summarize(episodes)


class RunLog:
    """What a run reports while it trains: TensorBoard scalars, train.csv and eval.csv rows, the progress bar."""

    def __init__(self, run_dir: Path, args: Args, global_step: int, batch_size: int) -> None:
        self.eval_csv, self.train_csv = run_dir / "eval.csv", run_dir / "train.csv"
        self.writer = SummaryWriter(str(run_dir), purge_step=global_step or None)  # drop events past a resume
        # the bar's total is the step the last update will reach, so it never runs past it
        total = final_step(args.total_timesteps, batch_size, global_step)
        self.bar = tqdm(total=total, initial=global_step, unit="step", unit_scale=True, dynamic_ncols=True,
                        disable=not args.progress, desc=f"{args.env} {args.model}")
        rows = checkpoint.read_rows(self.eval_csv)
        if rows:
            self.bar.set_postfix_str(format_eval({k: float(v) for k, v in rows[-1].items()}))
        self.step, self.session_start_step = global_step, global_step
        self.session_start = self.last_taken = time.perf_counter()

    def session_seconds(self, peek: bool = False) -> float:
        """Seconds since the last call (since the session started, the first time): the run's wall time
        is the sum of these over every session. peek: leave the count running."""
        now = time.perf_counter()
        seconds = now - self.last_taken
        if not peek:
            self.last_taken = now
        return seconds

    def update(self, step: int, update: int, stats: dict, episodes: list[dict], learning_rate: float,
               wall_time_s: float) -> None:
        """After each update: its losses, and the training episodes its rollout ended."""
        losses = ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance")
        row = {"global_step": step, "update": update, "episodes": len(episodes), "learning_rate": learning_rate,
               "wall_time_s": round(wall_time_s, 2), **{key: stats[key] for key in losses}}
        for key in losses:
            self.writer.add_scalar(f"losses/{key}", stats[key], step)
        self.writer.add_scalar("charts/learning_rate", learning_rate, step)
        steps_per_s = (step - self.session_start_step) / (time.perf_counter() - self.session_start)
        self.writer.add_scalar("charts/SPS", steps_per_s, step)
        if episodes:  # a rollout may end no episode: then those columns stay empty
            row["return_mean"] = float(np.mean([e["return"] for e in episodes]))
            row["length_mean"] = float(np.mean([e["length"] for e in episodes]))
            row["early_termination_rate"] = float(np.mean([e["early_termination"] for e in episodes]))
            for name, column in (("episode_return", "return_mean"), ("episode_length", "length_mean"),
                                 ("early_termination_rate", "early_termination_rate")):
                self.writer.add_scalar(f"charts/{name}", row[column], step)
        checkpoint.append_row(self.train_csv, checkpoint.TRAIN_FIELDS, row)
        self.bar.update(step - self.step)
        self.step = step

    def evaluation(self, step: int, episodes: int, summary: dict, wall_time_s: float) -> None:
        row = {"global_step": step, "episodes": episodes, **{k: summary[k] for k in checkpoint.EVAL_FIELDS[2:-1]},
               "wall_time_s": round(wall_time_s, 2)}
        checkpoint.append_row(self.eval_csv, checkpoint.EVAL_FIELDS, row)
        for key in checkpoint.EVAL_FIELDS[2:-1]:
            self.writer.add_scalar(f"eval/{key}", summary[key], step)
        self.bar.set_postfix_str(format_eval(row))
        self.bar.write(f"step {step:>9,}: {format_eval(row)}")

    def close(self) -> None:
        self.bar.close()
        self.writer.close()


def final_step(total_timesteps: int, batch_size: int, global_step: int) -> int:
    """The step count after the last update: updates of batch_size steps run until total_timesteps is reached."""
    return global_step + max(0, math.ceil((total_timesteps - global_step) / batch_size)) * batch_size


def format_eval(row: dict) -> str:
    return (f"eval v {row['velocity_mean']:.2f}±{row['velocity_std']:.2f} m/s  "
            f"R {row['return_mean']:.2f}±{row['return_std']:.2f}  "
            f"early-term {100 * row['early_termination_rate']:.1f}%")


# --------------------------------------------------------------------------------------------------
# 4. Settings: defaults, checks, resume
# --------------------------------------------------------------------------------------------------


def default_budget(env: str) -> int:
    return 3_000_000 if env == "roundabout" else 1_000_000


def prepare(args: Args) -> tuple[Args, dict | None]:
    """Check the settings and fill in the defaults that depend on others. With --resume: read the
    run's checkpoint and take its settings, with the given ones a resumed run may change (the
    settings that differ from Args's defaults count as given). Returns (args, checkpoint or None)."""
    saved = None
    if args.resume is not None:
        if args.run_dir is not None and Path(args.run_dir) != resume_dir(args.resume):
            raise UsageError("--run-dir cannot be combined with --resume: a resumed run stays in its directory")
        saved = read_resume_checkpoint(args.resume)
        given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Args)
                 if getattr(args, f.name) != f.default and f.name not in ("resume", "run_dir")}
        args = resume_args(saved["args"], given, args.resume)
    else:
        args = apply_preset(args)
    if args.env is None:
        raise UsageError("--env is required (one of: " + ", ".join(envs.SCENARIOS) + ")")
    if args.total_timesteps is None:
        args = dataclasses.replace(args, total_timesteps=default_budget(args.env))
    check_args(args)
    # recorded in args.json as resolved, so that the run names its episode length, simulator and attention
    if args.duration is None:
        args = dataclasses.replace(args, duration=(args.env_config or {}).get("duration", envs.DURATION[args.env]))
    if "accelerate" in (args.env_config or {}):  # the older spelling of --simulator stock
        args = dataclasses.replace(args, simulator="fast" if args.env_config["accelerate"] else "stock")
    if args.attention is None and args.model == "decision_perceiver":
        args = dataclasses.replace(args, attention="folded")
    if saved is not None and saved["global_step"] >= args.total_timesteps:
        raise UsageError(f"the run already has {saved['global_step']:,} steps, total_timesteps is "
                         f"{args.total_timesteps:,}: give a larger --total-timesteps to continue")
    if args.run_dir is None:
        args = dataclasses.replace(
            args, run_dir=os.path.join("runs", f"{args.env}__{args.model}__{args.seed}__{int(time.time())}"))
    elif saved is None and (Path(args.run_dir) / "checkpoint.pt").exists():
        raise UsageError(f"{args.run_dir} already holds a run; continue it with --resume {args.run_dir}")
    return args, saved


def apply_preset(args: Args) -> Args:
    """The preset's values for the settings still at the paper's value (a flag that sets another wins)."""
    if args.preset not in PRESETS:
        raise UsageError(f"unknown preset {args.preset!r}; choose one of: {', '.join(PRESETS)}")
    changes = {name: value for name, value in PRESETS[args.preset].items()
               if getattr(args, name) == PAPER_SETTINGS[name]}
    return dataclasses.replace(args, **changes)


def _flag_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def _as_flags(name: str, value) -> str:
    """A setting as the command line writes it: --gamma 0.9, --anneal-lr, --no-anneal-lr."""
    if isinstance(value, bool):
        return _flag_name(name) if value else "--no-" + name.replace("_", "-")
    return f"{_flag_name(name)} {value}"


def check_args(args: Args) -> None:
    for name in ("n_envs", "num_steps", "total_timesteps", "eval_every", "minibatch_size", "update_epochs",
                 "torch_threads"):
        if getattr(args, name) < 1:
            raise UsageError(f"{_flag_name(name)} must be a positive integer, got {getattr(args, name)}")
    for name in ("eval_envs", "max_vehicles", *baselines.SIZE_NAMES):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise UsageError(f"{_flag_name(name)} must be a positive integer, got {getattr(args, name)}")
    if args.env_workers is not None and not 1 <= args.env_workers <= args.n_envs:
        raise UsageError(f"--env-workers must be from 1 to --n-envs ({args.n_envs}), got {args.env_workers}")
    if args.eval_episodes < 0:
        raise UsageError(f"--eval-episodes must be >= 0 (0: no evaluation), got {args.eval_episodes}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{_flag_name(name)} must be positive, got {value}")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(args, name) <= 1:
            raise UsageError(f"{_flag_name(name)} must be in [0, 1], got {getattr(args, name)}")
    for name in ("ent_coef", "vf_coef"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
            raise UsageError(f"{_flag_name(name)} must be >= 0, got {getattr(args, name)}")
    if args.norm_adv_scope not in ppo.NORM_ADV_SCOPES:
        raise UsageError(f"unknown --norm-adv-scope {args.norm_adv_scope!r}; choose one of: "
                         f"{', '.join(ppo.NORM_ADV_SCOPES)}")
    if args.norm_adv_scope == "batch" and not args.norm_adv:
        raise UsageError(f"--norm-adv-scope {args.norm_adv_scope} needs --norm-adv (it is off)")
    if args.target_kl is not None and not args.target_kl > 0:
        raise UsageError(f"--target-kl must be positive, got {args.target_kl}")
    if args.position_scale is not None and not (
            len(args.position_scale) == 2 and all(math.isfinite(v) and v > 0 for v in args.position_scale)):
        raise UsageError(f"--position-scale must be two positive numbers X Y (metres), got {args.position_scale}")
    if args.env_config is not None and not isinstance(args.env_config, dict):
        raise UsageError("--env-config must be a JSON object")
    if args.position_scale is not None and "position_scale" in (args.env_config or {}):
        raise UsageError("--position-scale and --env-config's \"position_scale\" are the same setting: give one")
    if args.env not in envs.SCENARIOS:
        raise UsageError(f"unknown scenario {args.env!r}; choose one of: {', '.join(envs.SCENARIOS)}")
    if args.duration is not None and args.duration < 1:
        raise UsageError(f"--duration must be a positive integer (policy steps), got {args.duration}")
    if args.simulator not in envs.SIMULATORS:
        raise UsageError(f"unknown --simulator {args.simulator!r}; choose one of: {', '.join(envs.SIMULATORS)}")
    if args.simulator == "stock" and (args.env_config or {}).get("accelerate", False):
        raise UsageError(f"--simulator {args.simulator} and --env-config's \"accelerate\": "
                         f"{json.dumps(args.env_config['accelerate'])} contradict each other: give one")
    if args.attention is not None and args.model != "decision_perceiver":
        raise UsageError(f"--attention does not apply to {args.model} (only decision_perceiver has two forms)")
    config_duration = (args.env_config or {}).get("duration", args.duration)
    if args.duration is not None and config_duration != args.duration:
        raise UsageError(f"--duration {args.duration} and --env-config's \"duration\": {config_duration} are "
                         f"the same setting: give one")
    if args.model not in baselines.MODELS:
        raise UsageError(f"unknown model {args.model!r}; choose one of: {', '.join(baselines.MODELS)}")
    if args.actions not in envs.ACTION_SETS:
        raise UsageError(f"unknown action set {args.actions!r}; choose one of: {', '.join(envs.ACTION_SETS)}")
    foreign = [name for name in baselines.SIZE_NAMES
               if getattr(args, name) is not None and name not in baselines.MODEL_SIZES[args.model]]
    if foreign:
        usable = ", ".join(map(_flag_name, baselines.MODEL_SIZES[args.model]))
        raise UsageError(f"{', '.join(map(_flag_name, foreign))} does not apply to {args.model} "
                         f"(its size flags: {usable})")
    try:
        checkpoint.model_from_args(asdict(args))  # sizes it cannot use, e.g. heads that do not divide the width
    except ValueError as error:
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
        if not (path / "checkpoint.pt").exists():
            if (path / "args.json").exists():  # train.py wrote its settings, then stopped
                raise UsageError(f"--resume {resume}: the run stopped before its first checkpoint, so there is "
                                 f"nothing to resume; start it again with the same flags")
            raise UsageError(f"--resume {resume}: not a run directory of train.py (no checkpoint.pt, no args.json)")
        path = path / "checkpoint.pt"
    elif not path.exists():
        raise UsageError(f"--resume {resume}: no such run directory")
    try:
        return checkpoint.load_checkpoint(path)
    except ValueError as error:
        raise UsageError(f"--resume {resume}: {error}") from None


def resume_args(saved: dict, given: dict, resume: str) -> Args:
    """The saved settings, with the `given` ones that a resumed run may change (RESUMABLE_CHANGES)."""
    known = {f.name for f in dataclasses.fields(Args)}
    for name, value in given.items():
        if name in RESUMABLE_CHANGES or saved.get(name) == value:
            continue
        raise UsageError(f"{_flag_name(name)} {value} does not match the run being resumed ({_flag_name(name)} "
                         f"{saved.get(name)}); a resumed run keeps its settings except "
                         + ", ".join(map(_flag_name, RESUMABLE_CHANGES)))
    merged = {k: v for k, v in saved.items() if k in known}
    merged.update({k: v for k, v in given.items() if k in RESUMABLE_CHANGES})
    merged.update(resume=str(resume), run_dir=str(resume_dir(resume)))
    return Args(**merged)


# --------------------------------------------------------------------------------------------------
# 5. Command line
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


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line, not the usage text first."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} --help lists every flag)\n")


EXAMPLES = """examples:
  python train.py --env roundabout
      the paper's roundabout run (20 s episodes, 24 envs, 3e6 steps) in runs/roundabout__decision_perceiver__0__<time>
  python train.py --resume runs/roundabout__decision_perceiver__0__1765000000 --total-timesteps 4e6
      continue that run from its last checkpoint, to 4e6 steps
  python train.py --env roundabout --duration 11 --preset short-horizon --total-timesteps 1e5
  python train.py --env highway-fast --preset highway --total-timesteps 1e5
      the settings that learned highway-env's own 11 s roundabout and highway-fast in 1e5 steps on 2
      cores (docs/learning.md)
"""


def build_parser() -> argparse.ArgumentParser:
    """One flag per Args field (kebab-case), in FLAG_GROUPS; flags not given stay absent from the namespace."""
    parser = OneLineErrorParser(
        prog="train.py", argument_default=argparse.SUPPRESS, epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train a driving-decision network with PPO (defaults: the paper's settings).")
    hints = typing.get_type_hints(Args)
    group = parser
    for f in dataclasses.fields(Args):
        if f.name in FLAG_GROUPS:
            group = parser.add_argument_group(*FLAG_GROUPS[f.name])
        kind = hints[f.name]
        base = next((t for t in typing.get_args(kind) if t is not type(None)), kind)
        extra = {k: v for k, v in f.metadata.items() if k not in ("help", "shown_default", "paper")}
        shown = f.metadata["shown_default"] if f.default is None else f.default
        help_text = f.metadata["help"] + ("" if shown is None else f" (default: {shown})")
        option = _flag_name(f.name)
        if base is bool:
            group.add_argument(option, action=argparse.BooleanOptionalAction, help=help_text)
        elif base is dict:
            group.add_argument(option, type=_json_object, metavar="JSON", help=help_text)
        elif base in (int, float):
            group.add_argument(option, type=_number(base), help=help_text, **extra)
        elif typing.get_origin(base) is tuple:  # nargs in the field's metadata
            group.add_argument(option, type=_number(typing.get_args(base)[0]), help=help_text, **extra)
        else:
            group.add_argument(option, type=base, help=help_text, **extra)
    return parser


def check_preset_flags(given: dict) -> None:
    """A flag given with the paper's value beside a preset that changes that setting: Args cannot tell it
    from the default (apply_preset would take the preset's value), so the command line says so instead."""
    for name, value in PRESETS[given.get("preset", "paper")].items():
        if name in given and given[name] == PAPER_SETTINGS[name]:
            raise UsageError(f"{_as_flags(name, given[name])} is the paper's value, which --preset "
                             f"{given['preset']} changes to {_as_flags(name, value)}: use --preset paper "
                             f"with the flags instead")


def _stop(signum, frame):
    raise KeyboardInterrupt(signum)


def main(argv=None) -> int:
    """The command line: one line on stderr for every way it can stop early, no traceback."""
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        signal.signal(signal.SIGTERM, _stop)  # as Ctrl-C, until train() handles both
    parser = build_parser()
    given = vars(parser.parse_args(argv))
    try:
        check_preset_flags(given)
        run_dir = train(Args(**given))
    except UsageError as error:
        parser.error(str(error))
    except TrainingError as error:
        print(f"train.py: error: {error}", file=sys.stderr)
        return 1
    except Interrupted as error:
        print(f"train.py: {error}", file=sys.stderr)
        return 128 + error.signum
    except KeyboardInterrupt as error:  # before train() took over the signals
        signum = signal.Signals(error.args[0] if error.args else signal.SIGINT)
        print(f"train.py: stopped by {signum.name} before training began", file=sys.stderr)
        return 128 + signum
    print(f"run directory: {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
