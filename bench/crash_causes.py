"""Why a trained highway policy crashes: replays its greedy test episodes and classifies each crash.

    python bench/crash_causes.py RUN_DIR [RUN_DIR ...] [--episodes 200] [--only-crashed]
                                 [--out bench/results/crash_causes.json]

Episode k is played from reset(seed=train seed + 20_000 + k), the seeds of evaluate.py's test, so the
crashes are the test's own (the script checks its crash flags against the run's test_episodes.csv
where present). The run's policy.pt (or checkpoint.pt) must be there.

For each crash it records where the vehicle the ego collided with was, in world axes (the highway is
straight along x): behind the ego and within 2 m laterally (the ego was hit from behind: it braked or
cut in front of faster traffic), ahead and within 2 m (the ego ran into it), or further to the side
(a sideswipe during a lane change); plus the ego's last action and its offset from its lane's centre,
and which of the two was moving sideways at the crash (heading more than 1° off the road's axis): the
ego, the other vehicle, both or neither. A crash where only the other vehicle moved sideways is one the
ego did not start, like those of a policy that never changes lane.

--only-crashed replays only the episodes that test_episodes.csv marks as crashed (on highway-v0, one
run's 11 crashed test episodes took 11 s here, all 200 episodes 3 min 56 s); each must crash again, or
the script stops.
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
import evaluate  # noqa: E402
from perceiver import model_inputs  # noqa: E402

SAME_LANE = 2.0  # [m] |Δy| below this: the partner was in the ego's lane (lanes are 4 m wide)
SIDEWAYS = np.sin(np.radians(1.0))  # |sin θ| above this: moving sideways (0.44 m/s at 25 m/s); lane keeping stays below
HIGHWAYS = ("highway", "highway-fast")


def crash_partner(core):
    """The crashed vehicle nearest the ego (on highway-v0 traffic can also crash among itself)."""
    ego = core.vehicle
    crashed = [v for v in core.road.vehicles + core.road.objects if v is not ego and getattr(v, "crashed", False)]
    return min(crashed, key=lambda v: np.linalg.norm(v.position - ego.position)) if crashed else None


def geometry(ego_position: np.ndarray, partner_position: np.ndarray) -> str:
    dx, dy = partner_position - ego_position
    if abs(dy) >= SAME_LANE:
        return "side"
    return "ran into the vehicle ahead" if dx > 0 else "hit from behind"


def moving_sideways(vehicle) -> bool:
    """The highway runs along x, so a heading off that axis is a lane change (or a swerve) in progress."""
    return bool(abs(np.sin(vehicle.heading)) > SIDEWAYS)


def who_moved_sideways(ego_sideways: bool, partner_sideways: bool) -> str:
    return {(True, True): "both", (True, False): "ego", (False, True): "other vehicle",
            (False, False): "neither"}[(ego_sideways, partner_sideways)]


def test_crash_flags(directory: Path) -> list[bool] | None:
    """Episode k's crash flag from the run's test_episodes.csv (evaluate.py's test), or None without one."""
    test_csv = directory / "test_episodes.csv"
    if not test_csv.is_file():
        return None
    with open(test_csv, newline="") as handle:
        return [row["crashed"] == "True" for row in csv.DictReader(handle)]


def replay(directory: Path, episodes: int, only_crashed: bool = False) -> dict:
    run = evaluate.load_run(directory)
    if run.scenario not in HIGHWAYS:
        raise SystemExit(f"crash_causes.py: {directory} is a {run.scenario!r} run; "
                         f"choose one of: {', '.join(HIGHWAYS)}")
    model = run.model.eval()
    kwargs = run.env_kwargs()
    env = envs.make_env(run.scenario, **kwargs)
    names = envs.action_names(run.scenario, kwargs["actions"])
    test_seed = int(run.args.get("seed", 0)) + evaluate.TEST_SEED_OFFSET  # as evaluate.run_test_episodes
    test_flags = test_crash_flags(directory)
    if only_crashed and test_flags is None:
        raise SystemExit(f"crash_causes.py: --only-crashed needs {directory / 'test_episodes.csv'}, which is "
                         f"missing; run evaluate.py on the run first or drop --only-crashed")
    to_play = [k for k, crashed in enumerate(test_flags[:episodes]) if crashed] if only_crashed else range(episodes)
    crashes = []
    crashed_flags = []
    for k in to_play:
        obs, _ = env.reset(seed=test_seed + k)
        while True:
            with torch.no_grad():
                logits, _ = model(*model_inputs({key: value[None] for key, value in obs.items()}))  # batch of 1
            action = int(logits.argmax(-1))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        crashed_flags.append(bool(info["crashed"]))
        if not info["crashed"]:
            continue
        core = env.unwrapped
        ego = core.vehicle
        partner = crash_partner(core)
        _, lateral = ego.lane.local_coordinates(ego.position)
        crashes.append({"episode": k, "last_action": names[action],
                        "geometry": "unknown" if partner is None else geometry(ego.position, partner.position),
                        "lateral_offset_m": float(lateral),
                        "moved_sideways": "unknown" if partner is None else
                        who_moved_sideways(moving_sideways(ego), moving_sideways(partner))})
    env.close()

    if only_crashed:
        missed = [k for k, crashed in zip(to_play, crashed_flags) if not crashed]
        if missed:
            raise SystemExit(f"crash_causes.py: {directory}: test episodes {missed} crashed in evaluate.py's "
                             f"test but not in this replay; the run's code or checkpoint has changed")
        matches_test = True
    else:
        matches_test = None if test_flags is None else test_flags[:episodes] == crashed_flags[: len(test_flags)]

    kinds = collections.Counter(c["geometry"] for c in crashes)
    lateral_last = sum(("LEFT" in c["last_action"] or "RIGHT" in c["last_action"]) for c in crashes)
    return {"run": str(directory.relative_to(ROOT) if directory.is_relative_to(ROOT) else directory),
            "env": run.scenario, "test_seeds": [test_seed, test_seed + episodes - 1], "episodes": episodes,
            "replayed": "crashed test episodes only" if only_crashed else "all", "crashes": len(crashes),
            "geometry": dict(kinds.most_common()), "last_action_lateral": lateral_last,
            "moved_sideways": dict(collections.Counter(c["moved_sideways"] for c in crashes).most_common()),
            "last_actions": dict(collections.Counter(c["last_action"] for c in crashes).most_common()),
            "crashes_match_test_episodes_csv": matches_test, "per_crash": crashes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (highway or highway-fast)")
    parser.add_argument("--episodes", type=int, default=200, help="test episodes to replay (default: 200)")
    parser.add_argument("--only-crashed", action="store_true",
                        help="replay only the episodes test_episodes.csv marks as crashed (same crashes, far faster)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "crash_causes.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [replay(directory.resolve(), args.episodes, args.only_crashed) for directory in args.runs]
    args.out.write_text(json.dumps({"command": "python bench/crash_causes.py " + " ".join(sys.argv[1:]),
                                    "rows": rows}, indent=1) + "\n")
    print("| run | crashes / episodes | hit from behind | ran into the vehicle ahead | side | last action lateral "
          "| moving sideways: ego / other / both / neither |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        g, m = row["geometry"], row["moved_sideways"]
        print(f"| {row['run']} | {row['crashes']} / {row['episodes']} | {g.get('hit from behind', 0)} | "
              f"{g.get('ran into the vehicle ahead', 0)} | {g.get('side', 0)} | {row['last_action_lateral']} | "
              f"{m.get('ego', 0)} / {m.get('other vehicle', 0)} / {m.get('both', 0)} / {m.get('neither', 0)} |")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
