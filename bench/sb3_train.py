"""Stable-Baselines3 PPO with the same network and settings as train.py: the reference learner.

    python bench/sb3_train.py --env roundabout --seed 0 --total-timesteps 1e5 --run-dir bench/results/study/x

Same envs (envs.make_env: nine actions, ego/others observation, env i seeded seed + i), the paper's PPO
settings (24 envs x 64 steps, minibatch 128, 10 epochs, γ 0.95, GAE λ 0.95, c1 0.25, c2 0, clip 0.2,
lr 3e-4, gradient norm 0.5), and the DecisionPerceiver's encoder as SB3's features extractor with the
same two 128x128 ReLU heads. Periodic greedy evaluations and the final test are played by evaluate.py's
own `evaluate_policy` on train.py's seeds (seed + 10_000 for evaluations, + 20_000 for the test), and
written in train.py's formats (eval.csv, test.json), so evaluate.py's plots and learning_study.py read
both learners alike. Needs bench/requirements.txt.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from functools import partial
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
import evaluate  # noqa: E402
from perceiver import DecisionPerceiver  # noqa: E402

EVAL_SEED_OFFSET, TEST_SEED_OFFSET = 10_000, 20_000  # train.py's and evaluate.py's
EVAL_FIELDS = ("global_step", "episodes", "velocity_mean", "velocity_std", "return_mean", "return_std",
               "early_termination_rate", "crash_rate", "length_mean", "wall_time_s")
PAPER = dict(n_steps=64, batch_size=128, n_epochs=10, gamma=0.95, gae_lambda=0.95, vf_coef=0.25, ent_coef=0.0,
             clip_range=0.2, learning_rate=3e-4, max_grad_norm=0.5)


def perceiver_extractor():
    """SB3 features extractor: the DecisionPerceiver up to its heads (agent encoder, latent attention,
    flatten, concatenation with the ego). SB3's mlp_extractor and action/value nets give the heads."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class PerceiverExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space, n_actions: int):
            net = DecisionPerceiver(n_actions)
            features_dim = net.config.n_latents * net.config.latent_dim + net.config.ego_dim
            super().__init__(observation_space, features_dim=features_dim)
            del net.policy_value
            self.net = net

        def forward(self, obs):
            features, _ = self.net.encode(obs["ego"], obs["others"], obs["mask"])
            return features

    return PerceiverExtractor


class AsProjectModel(torch.nn.Module):
    """An SB3 policy seen as the project's model(ego, others, mask) -> (logits, value)."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, ego, others, mask):
        obs = {"ego": ego, "others": others, "mask": mask.float()}
        logits = self.policy.get_distribution(obs).distribution.logits
        return logits, self.policy.predict_values(obs).squeeze(-1)


def main(argv=None) -> int:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, choices=envs.SCENARIOS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-timesteps", type=float, default=1e5)
    parser.add_argument("--n-envs", type=int, default=24)
    parser.add_argument("--eval-every", type=int, default=25_000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--test-episodes", type=int, default=200)
    parser.add_argument("--run-dir", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.run_dir.mkdir(parents=True, exist_ok=True)
    (args.run_dir / "args.json").write_text(json.dumps(
        {"learner": "stable-baselines3", **{k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
         "model": "decision_perceiver", "actions": "nine", **PAPER}, indent=2) + "\n")

    vec = SubprocVecEnv([partial(envs.make_env, args.env, seed=args.seed + i) for i in range(args.n_envs)],
                        start_method="fork")
    policy_kwargs = dict(features_extractor_class=perceiver_extractor(),
                         features_extractor_kwargs={"n_actions": envs.n_actions(args.env)},
                         net_arch=dict(pi=[128, 128], vf=[128, 128]), activation_fn=torch.nn.ReLU)
    agent = PPO("MultiInputPolicy", vec, seed=args.seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs, **PAPER)
    model = AsProjectModel(agent.policy)
    start = time.perf_counter()
    rows = []

    def evaluate_now(step: int) -> None:
        per_episode = evaluate.evaluate_policy(model, args.env, episodes=args.eval_episodes,
                                               seed=args.seed + EVAL_SEED_OFFSET, n_envs=2)
        summary = evaluate.summarize(per_episode)
        rows.append({"global_step": step, "episodes": args.eval_episodes,
                     **{k: summary[k] for k in EVAL_FIELDS if k in summary},
                     "wall_time_s": round(time.perf_counter() - start, 1)})
        with open(args.run_dir / "eval.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=EVAL_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        print(f"step {step}: velocity {summary['velocity_mean']:.2f} m/s, early termination "
              f"{100 * summary['early_termination_rate']:.1f} %", flush=True)

    class EvaluateEvery(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next_eval = args.eval_every

        def _on_rollout_end(self) -> None:  # between updates, as train.py evaluates
            if self.num_timesteps >= self.next_eval:
                evaluate_now(self.num_timesteps)
                while self.next_eval <= self.num_timesteps:
                    self.next_eval += args.eval_every

        def _on_step(self) -> bool:
            return True

    try:
        agent.learn(total_timesteps=int(args.total_timesteps), callback=EvaluateEvery())
    finally:
        vec.close()
    if not rows or rows[-1]["global_step"] != agent.num_timesteps:
        evaluate_now(agent.num_timesteps)

    test_seed = args.seed + TEST_SEED_OFFSET
    per_episode = evaluate.evaluate_policy(model, args.env, episodes=args.test_episodes, seed=test_seed, n_envs=2)
    test = {"env": args.env, "model": "decision_perceiver", "learner": "stable-baselines3", "actions": "nine",
            "train_seed": args.seed, "global_step": int(agent.num_timesteps), "episodes": args.test_episodes,
            "test_seeds": [test_seed, test_seed + args.test_episodes - 1], "greedy": True,
            **evaluate.summarize(per_episode),
            "per_episode": {k: v.tolist() for k, v in per_episode.items()}}
    (args.run_dir / "test.json").write_text(json.dumps(test, indent=2) + "\n")
    print(f"test: velocity {test['velocity_mean']:.2f} m/s, early termination "
          f"{100 * test['early_termination_rate']:.1f} %", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
