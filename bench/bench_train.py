"""Environment steps per second of train.py's PPO loop, against the same envs stepped with random
actions and against Stable-Baselines3 PPO with the same settings, measured in one run.

    python bench/bench_train.py                          # roundabout and highway-fast, 2 envs (~5 min a round)
    python bench/bench_train.py --steps 2560 --rounds 3  # longer, steadier
    python bench/bench_train.py --stock                  # stock highway-env instead of fastsim's road
    python bench/bench_train.py --no-sb3                 # without Stable-Baselines3
    python bench/bench_train.py --n-envs 24 --steps 3072 --methods train train_stock   # fastsim's gain

Stable-Baselines3 is a benchmark-only dependency (pip install -r bench/requirements.txt).

Every method does the same work: `--steps` environment steps on `--n-envs` environments built by
envs.make_env (env i seeded with seed + i), and the learners run the paper's PPO settings (64 steps per
env per rollout, minibatch 128, 10 epochs, γ 0.95, λ 0.95, c1 0.25, c2 0, ε 0.2, lr 3e-4, grad norm
0.5). Methods:

  random         one vector env of worker processes from envs.make_vec_env, actions from
                 action_space.sample(), one synchronous vector step after the other: raw stepping
  train          the loop train.train runs, timed from outside: ppo.collect_rollout, ppo.compute_gae and
                 ppo.update with the paper's settings and DecisionPerceiver on envs.make_vec_env's envs;
                 time = the rollouts and the updates (no start-up, env creation, logging, evaluation or
                 checkpoint)
  replay         the actions `train` took, replayed on a fresh vector env (same seeds): the very
                 trajectories of `train`, so the same simulator work, without the learner (the policy
                 changes what the simulator does: e.g. 20.9 against 23.3 ms of worker CPU per step for
                 train and random on highway-fast, bench/results/train.json)
  train_stock    train's loop on stock highway-env (envs.make_vec_env(..., accelerate=False)): what
                 fastsim gains train.py, the same trajectories
  train_small    train's loop with a DecisionPerceiver of SB3's default MLP's size (16,602 parameters)
  sb3_mlp        SB3 PPO, MultiInputPolicy (its default: 64x64 tanh MLPs on the flattened Dict, 18,826
                 parameters), SubprocVecEnv
  sb3_same_net   SB3 PPO with the DecisionPerceiver's encoder as features extractor and the same 128x128
                 ReLU heads: the same network as `train`, so only the PPO code differs

Every learner runs with one torch thread in this process (train.py's default; SB3 gets the same, as
more threads would compete with the env workers for the cores while it collects). The methods of one
round run back to back, and rounds repeat the whole sequence; ratios are taken within a round, then
the median over rounds is reported. The machine's load average is recorded with each measurement:
only an otherwise idle machine gives steady numbers. CPU seconds per env step are reported too: this
process's (inference, updates, bookkeeping) and the env workers'. Results: bench/results/train.json
(bench/results/train_stock.json with --stock).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from functools import partial
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import numpy as np  # noqa: E402

import checkpoint  # noqa: E402
import envs  # noqa: E402
from sb3_train import perceiver_extractor  # noqa: E402  (bench/: the same SB3 extractor as the study)
import ppo  # noqa: E402

SMALL_NET = {"n_latents": 2, "latent_dim": 16, "n_heads": 2, "hidden": 64}
PPO_SETTINGS = dict(num_steps=64, minibatch_size=128, update_epochs=10, gamma=0.95, gae_lambda=0.95,
                    vf_coef=0.25, ent_coef=0.0, clip_coef=0.2, learning_rate=3e-4, max_grad_norm=0.5)


def children_cpu_s() -> float:
    """CPU seconds of this process's finished (joined) child processes: the env workers once closed."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def bench_random(env: str, n_envs: int, steps: int, seed: int, env_config: dict | None) -> dict:
    workers_start = children_cpu_s()
    vec = envs.make_vec_env(env, n_envs, seed=seed, config=env_config)
    try:
        vec.reset(seed=seed)
        vec.action_space.seed(seed)
        for _ in range(5):  # warm-up
            vec.step(vec.action_space.sample())
        n = steps // n_envs
        start, cpu_start = time.perf_counter(), time.process_time()
        for _ in range(n):
            vec.step(vec.action_space.sample())
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    finally:
        vec.close()
    return {"steps": n * n_envs, "seconds": seconds, "main_cpu_s": cpu,
            "workers_cpu_s": children_cpu_s() - workers_start}


class RecordingEnvs:
    """Steps a vector env and keeps every batch of actions it was given (for the replay)."""

    def __init__(self, vec_env, record: list) -> None:
        self.vec_env, self.record = vec_env, record

    def step(self, actions):
        self.record.append(np.array(actions))
        return self.vec_env.step(actions)


def bench_train(env: str, n_envs: int, steps: int, seed: int, env_config: dict | None, sizes: dict | None = None,
                record: list | None = None) -> dict:
    """train.train's loop with the paper's PPO settings, its rollouts and updates timed from outside.
    `record` (a list) receives every batch of actions the envs were stepped with."""
    s = PPO_SETTINGS
    workers_start = children_cpu_s()
    torch.manual_seed(seed)
    model = checkpoint.model_from_args({"env": env, "model": "decision_perceiver", **(sizes or {})})
    optimizer = torch.optim.Adam(model.parameters(), lr=s["learning_rate"], eps=1e-5, fused=True)
    vec = envs.make_vec_env(env, n_envs, seed=seed, config=env_config)
    stepped = vec if record is None else RecordingEnvs(vec, record)
    rollout_s = update_s = 0.0
    with envs.closing(vec):
        next_obs, _ = vec.reset(seed=seed)
        buffer = ppo.RolloutBuffer(s["num_steps"], n_envs, vec.single_observation_space)
        tracker = ppo.EpisodeTracker(n_envs)
        done, cpu_start = 0, time.process_time()
        while done < steps:
            start = time.perf_counter()
            next_obs, _ = ppo.collect_rollout(stepped, model, buffer, next_obs, tracker)
            middle = time.perf_counter()
            advantages, returns = ppo.compute_gae(buffer.rewards, buffer.values, buffer.next_values,
                                                  buffer.terminations, buffer.episode_ends, s["gamma"],
                                                  s["gae_lambda"])
            ppo.update(model, optimizer, buffer.flatten(advantages, returns), update_epochs=s["update_epochs"],
                       minibatch_size=s["minibatch_size"], clip_coef=s["clip_coef"], clip_vloss=False,
                       norm_adv=True, ent_coef=s["ent_coef"], vf_coef=s["vf_coef"],
                       max_grad_norm=s["max_grad_norm"])
            rollout_s += middle - start
            update_s += time.perf_counter() - middle
            done += n_envs * s["num_steps"]
        cpu = time.process_time() - cpu_start
    return {"steps": done, "seconds": rollout_s + update_s, "rollout_s": rollout_s, "update_s": update_s,
            "main_cpu_s": cpu, "workers_cpu_s": children_cpu_s() - workers_start}


def bench_replay(env: str, n_envs: int, steps: int, seed: int, env_config: dict | None, record: list) -> dict:
    """Replay the action batches of a `train` measurement from the same seeds: the same trajectories."""
    workers_start = children_cpu_s()
    vec = envs.make_vec_env(env, n_envs, seed=seed, config=env_config)
    with envs.closing(vec):
        vec.reset(seed=seed)
        start, cpu_start = time.perf_counter(), time.process_time()
        for actions in record:
            vec.step(actions)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return {"steps": len(record) * n_envs, "seconds": seconds, "main_cpu_s": cpu,
            "workers_cpu_s": children_cpu_s() - workers_start}


def bench_sb3(env: str, n_envs: int, steps: int, seed: int, env_config: dict | None, same_net: bool) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    workers_start = children_cpu_s()
    # fork, as gymnasium's AsyncVectorEnv uses here (SB3 would pick forkserver), so that the workers are
    # children of this process and their CPU time can be counted
    vec = SubprocVecEnv([partial(envs.make_env, env, seed=seed + i, config=env_config) for i in range(n_envs)],
                        start_method="fork")
    policy_kwargs = None
    if same_net:
        policy_kwargs = dict(features_extractor_class=perceiver_extractor(),
                             features_extractor_kwargs={"n_actions": envs.n_actions(env)},
                             net_arch=dict(pi=[128, 128], vf=[128, 128]), activation_fn=torch.nn.ReLU)
    s = PPO_SETTINGS
    model = PPO("MultiInputPolicy", vec, n_steps=s["num_steps"], batch_size=s["minibatch_size"],
                n_epochs=s["update_epochs"], gamma=s["gamma"], gae_lambda=s["gae_lambda"], vf_coef=s["vf_coef"],
                ent_coef=s["ent_coef"], clip_range=s["clip_coef"], learning_rate=s["learning_rate"],
                max_grad_norm=s["max_grad_norm"], seed=seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs)
    try:
        start, cpu_start = time.perf_counter(), time.process_time()
        model.learn(total_timesteps=steps)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    finally:
        vec.close()
    return {"steps": int(model.num_timesteps), "seconds": seconds, "main_cpu_s": cpu,
            "workers_cpu_s": children_cpu_s() - workers_start}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["roundabout", "highway-fast"], choices=envs.SCENARIOS)
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=1280, help="environment steps per measurement")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stock", action="store_true", help="stock highway-env (no fastsim) for every method")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--methods", nargs="+", default=None, help="only these methods (default: all)")
    parser.add_argument("--out", type=Path, default=None, help="default bench/results/train.json "
                                                                "(train_stock.json with --stock)")
    args = parser.parse_args()
    out = args.out or ROOT / "bench" / "results" / ("train_stock.json" if args.stock else "train.json")
    torch.set_num_threads(1)  # every learner alike; the env workers use one thread each
    env_config = {"accelerate": False} if args.stock else None
    common = (args.n_envs, args.steps, args.seed, env_config)

    record = []  # the actions of the last `train` measurement, for the replay right after it

    def train_recording(e):
        record.clear()
        return bench_train(e, *common, record=record)

    methods = {
        "random": lambda e: bench_random(e, *common),
        "train": train_recording,
        "replay": lambda e: bench_replay(e, *common, record),
        "train_stock": lambda e: bench_train(e, args.n_envs, args.steps, args.seed, {"accelerate": False}),
        "train_small": lambda e: bench_train(e, *common, SMALL_NET),
    }
    if not args.no_sb3:
        methods["sb3_mlp"] = lambda e: bench_sb3(e, *common, same_net=False)
        methods["sb3_same_net"] = lambda e: bench_sb3(e, *common, same_net=True)
    if args.methods:
        unknown = sorted(set(args.methods) - set(methods))
        if unknown:
            parser.error(f"unknown method(s) {unknown}; choose from {sorted(methods)}")
        if "replay" in args.methods and "train" not in args.methods:
            parser.error("replay replays the actions of train: give train too")
        methods = {name: run for name, run in methods.items() if name in args.methods}

    measurements = []
    for round_index in range(args.rounds):
        for env in args.envs:
            for name, run in methods.items():
                m = run(env)
                m.update(env=env, method=name, round=round_index, steps_per_s=m["steps"] / m["seconds"],
                         main_ms_per_step=1e3 * m["main_cpu_s"] / m["steps"],
                         workers_ms_per_step=1e3 * m["workers_cpu_s"] / m["steps"],
                         load_avg_1min=os.getloadavg()[0])
                measurements.append(m)
                print(f"round {round_index} {env:>12} {name:>13}: {m['steps_per_s']:6.1f} steps/s wall "
                      f"({m['steps']} steps in {m['seconds']:.1f} s, load {m['load_avg_1min']:.1f}); CPU per "
                      f"step: main {m['main_ms_per_step']:.2f} ms, workers {m['workers_ms_per_step']:.2f} ms",
                      flush=True)

    # per scenario and method: medians over rounds, ratios taken within a round
    by = {(m["env"], m["method"], m["round"]): m for m in measurements}
    rounds = range(args.rounds)
    references = [r for r in ("random", "replay", "train_stock", "sb3_mlp", "sb3_same_net") if r in methods]
    summary = {}
    for env in args.envs:
        summary[env] = {}
        for name in methods:
            row = {key: statistics.median(by[env, name, r][key] for r in rounds)
                   for key in ("steps_per_s", "main_ms_per_step", "workers_ms_per_step")}
            for reference in references:
                row[f"vs_{reference}"] = statistics.median(
                    by[env, name, r]["steps_per_s"] / by[env, reference, r]["steps_per_s"] for r in rounds)
            if name.startswith("train"):
                row["update_share"] = statistics.median(by[env, name, r]["update_s"] / by[env, name, r]["seconds"]
                                                        for r in rounds)
            summary[env][name] = row

    print(f"\nmedians over {args.rounds} round(s); {args.n_envs} envs, {args.steps} steps per measurement"
          f"{', stock highway-env' if args.stock else ''}")
    header = f"{'scenario':>12} {'method':>13} {'steps/s':>8} {'main ms':>7} {'work ms':>7} {'update':>6}"
    header += "".join(f" {'÷ ' + r:>14}" for r in references)
    print(header)
    for env, rows in summary.items():
        for name, row in rows.items():
            share = f"{row['update_share']:6.1%}" if "update_share" in row else " " * 6
            line = (f"{env:>12} {name:>13} {row['steps_per_s']:8.1f} {row['main_ms_per_step']:7.2f} "
                    f"{row['workers_ms_per_step']:7.2f} {share}")
            line += "".join(f" {row[f'vs_{r}']:14.3f}" for r in references)
            print(line)

    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "command": "python bench/bench_train.py " + " ".join(sys.argv[1:]),
        "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "settings": {"n_envs": args.n_envs, "steps": args.steps, "rounds": args.rounds, "seed": args.seed,
                     "stock_highway_env": args.stock, "ppo": PPO_SETTINGS, "small_net": SMALL_NET},
        "summary": summary,
        "measurements": measurements,
    }
    temporary = out.with_name(out.name + ".tmp")
    temporary.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(temporary, out)
    print(f"\nsaved {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
