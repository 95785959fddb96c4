"""Floors: what fixed, untrained policies score on the project's own envs with the nine actions.

    python bench/floors.py                                   # all four scenarios, 200 episodes each
    python bench/floors.py --envs roundabout --episodes 50
    python bench/floors.py --envs intersection roundabout --by-seed 0 1 2   # per training seed's test seeds
    python bench/floors.py --envs roundabout --by-seed 0 1 2 3 4          # Table III's seeds (20 s; rows keep their length)
    python bench/floors.py --envs roundabout --duration 11   # roundabout-v0's own 11 s, beside the 20 s rows

A trained policy is only worth reporting next to these. Each floor is played by evaluate.py's own
`evaluate_policy` on the same test seeds (20_000 onwards) as a trained run's test, so the numbers are
directly comparable with evaluate.py's table:

  keep lane       always KEEP (lane and speed)
  always faster   always FASTER_LARGE (up the speed grid as fast as the action set allows)
  stop and wait   always SLOWER_LARGE (down to the lowest target speed: 0 m/s on roundabout and
                  intersection, 20 m/s on the highways)
  random          uniform over the scenario's actions (sampled, one generator per episode)

Writes bench/results/floors.json (and .csv): one row per scenario, episode length and policy.

With --by-seed S ..., the deterministic policies (all but random) play instead the test episodes of a
run of each training seed S (seeds 20_000 + S onwards) and bench/results/floors_by_seed.json keeps a
digest of their episodes: bench/comparison.py names the grid's runs whose test is, episode for
episode, a fixed policy's (a network that learned nothing but full throttle, say).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
import evaluate  # noqa: E402

TEST_SEED = 20_000  # evaluate.py's test seeds for a run of seed 0
RESULTS = ROOT / "bench" / "results" / "floors.json"
POLICIES = {"keep lane": "KEEP", "always faster": "FASTER_LARGE", "stop and wait": "SLOWER_LARGE",
            "random": None}


class FixedPolicy(nn.Module):
    """model(ego, others, mask) -> (logits, value) that always prefers one action (or none: uniform)."""

    def __init__(self, n_actions: int, action: int | None):
        super().__init__()
        logits = torch.zeros(n_actions)
        if action is not None:
            logits[action] = 1.0
        self.register_buffer("logits", logits)

    def forward(self, ego, others, mask):
        batch = ego.shape[0]
        return self.logits.expand(batch, -1), torch.zeros(batch)


def fixed_policy(env_name: str, policy: str) -> FixedPolicy:
    """One of POLICIES as a model over the scenario's nine actions."""
    names, action = envs.action_names(env_name, "nine"), POLICIES[policy]
    return FixedPolicy(len(names), None if action is None else names.index(action))


def episodes_digest(per_episode: dict) -> str:
    """A fingerprint of a test's episodes (evaluate_policy's arrays, or test.json's lists): equal
    digests, equal velocity, return, length and early termination in every episode, to the last bit."""
    outcome = {key: [v.item() if hasattr(v, "item") else v for v in per_episode[key]]
               for key in ("velocity", "return", "length", "early_termination")}
    return hashlib.sha256(json.dumps(outcome, sort_keys=True).encode()).hexdigest()


def measure_by_seed(env_name: str, policy: str, train_seed: int, episodes: int, n_envs: int,
                    duration: int | None = None) -> dict:
    """A deterministic fixed policy on the test episodes of a run trained with train_seed (duration: the
    episode length, None: the scenario's, envs.DURATION)."""
    model = fixed_policy(env_name, policy)
    first = TEST_SEED + train_seed
    duration = duration or envs.DURATION[env_name]
    per_episode = evaluate.evaluate_policy(model, env_name, episodes=episodes, seed=first, n_envs=n_envs,
                                           greedy=True, env_config={"duration": duration})
    summary = evaluate.summarize(per_episode)
    return {"env": env_name, "duration": duration, "policy": policy, "actions": "nine", "train_seed": train_seed,
            "episodes": episodes,
            "test_seeds": [first, first + episodes - 1], "velocity_mean": summary["velocity_mean"],
            "early_termination_rate": summary["early_termination_rate"], "digest": episodes_digest(per_episode)}


def measure(env_name: str, policy: str, episodes: int, n_envs: int, duration: int | None = None) -> dict:
    """duration: the episode length (None: the scenario's, envs.DURATION)."""
    action = POLICIES[policy]
    model = fixed_policy(env_name, policy)
    duration = duration or envs.DURATION[env_name]
    start = time.perf_counter()
    per_episode = evaluate.evaluate_policy(model, env_name, episodes=episodes, seed=TEST_SEED, n_envs=n_envs,
                                           greedy=action is not None, env_config={"duration": duration})
    return {"env": env_name, "policy": policy, "duration": duration, "episodes": episodes,
            "test_seeds": [TEST_SEED, TEST_SEED + episodes - 1],
            **evaluate.summarize(per_episode), "wall_time_s": round(time.perf_counter() - start, 1)}


def row_duration(row: dict) -> int:
    """A row's episode length; rows measured before the roundabout's change name none: highway-env's own."""
    return row.get("duration") or envs.HIGHWAY_ENV_DURATION[row["env"]]


def read_results(path: Path = RESULTS, durations: dict | None = None) -> dict[tuple[str, str], dict]:
    """floors.json as {(scenario, policy): row} at each scenario's episode length (durations, default
    envs.DURATION: the project's tasks; envs.HIGHWAY_ENV_DURATION for roundabout-v0's 11 s); {} when the
    file is missing or unreadable."""
    durations = durations or envs.DURATION
    try:
        rows = json.loads(Path(path).read_text())["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return {(r["env"], r["policy"]): r for r in rows
            if "env" in r and "policy" in r and r["env"] in durations and row_duration(r) == durations[r["env"]]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(envs.SCENARIOS), choices=envs.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=200, help="test episodes per scenario and policy")
    parser.add_argument("--n-envs", type=int, default=2, help="worker processes")
    parser.add_argument("--duration", type=int, default=None,
                        help="episode length in policy steps (default: the scenario's; 11 gives roundabout-v0's own); "
                             "rows of each length are kept side by side")
    parser.add_argument("--by-seed", type=int, nargs="+", metavar="SEED",
                        help="play the test episodes of these training seeds instead (default --out: "
                             "bench/results/floors_by_seed.json)")
    parser.add_argument("--out", type=Path, default=None,
                        help="results file (default: bench/results/floors.json)")
    args = parser.parse_args(argv)
    command = "python bench/floors.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.by_seed:
        return main_by_seed(args, command)
    args.out = args.out or RESULTS

    rows = json.loads(args.out.read_text())["rows"] if args.out.exists() else []
    for env_name in args.envs:
        for policy in POLICIES:
            row = measure(env_name, policy, args.episodes, args.n_envs, args.duration)
            row["command"] = command
            rows = [r for r in rows if (r["env"], r["policy"], row_duration(r)) != (env_name, policy, row["duration"])]
            rows.append(row)
            print(f"{env_name:13s} {row['duration']:3d} s {policy:14s} {row['velocity_mean']:6.2f} ± {row['velocity_std']:5.2f} m/s  "
                  f"return {row['return_mean']:6.2f}  early termination {100 * row['early_termination_rate']:5.1f} %"
                  f"  ({row['wall_time_s']} s)", flush=True)
            record = {"rows": rows}
            temporary = args.out.with_name(args.out.name + ".tmp")
            temporary.write_text(json.dumps(record, indent=2) + "\n")
            temporary.replace(args.out)
    fields = ("env", "duration", "policy", "episodes", "velocity_mean", "velocity_std", "return_mean", "return_std",
              "early_termination_rate", "crash_rate", "length_mean")
    with open(args.out.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows({**r, "duration": row_duration(r)} for r in rows)
    return 0


def main_by_seed(args, command: str) -> int:
    out = args.out or ROOT / "bench" / "results" / "floors_by_seed.json"
    rows = json.loads(out.read_text())["rows"] if out.exists() else []
    for env_name in args.envs:
        for policy in (p for p, action in POLICIES.items() if action is not None):
            for seed in args.by_seed:
                row = {**measure_by_seed(env_name, policy, seed, args.episodes, args.n_envs, args.duration),
                       "command": command}
                rows = [r for r in rows if (r["env"], r["policy"], r["train_seed"], row_duration(r))
                        != (env_name, policy, seed, row["duration"])] + [row]
                print(f"{env_name:13s} {policy:14s} seed {seed}  {row['velocity_mean']:6.2f} m/s  early termination "
                      f"{100 * row['early_termination_rate']:5.1f} %", flush=True)
                temporary = out.with_name(out.name + ".tmp")
                temporary.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
                temporary.replace(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
