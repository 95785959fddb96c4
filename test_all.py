"""The project's tests, in layers: reference equivalence, invariances, env checks, end-to-end CLI runs.

    pytest test_all.py            # the whole suite (CI runs exactly this)
    pytest test_all.py -k fastsim # one area; sections below follow the project's files

Sized for a 2-core machine: a few hundred environment steps on the fast scenarios, tiny networks
where a test only checks plumbing. Speed is measured in bench/, never asserted here.
"""

from __future__ import annotations

import os
import ast
import collections
import contextlib
import copy
import csv
import dataclasses
import fractions
import functools
import json
import lzma
import math
import pickle
import random
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import weakref
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from highway_env import utils as hw_utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle, RoadObject

import checkpoint
import envs
import evaluate
import fastsim
import grid
import ppo
import train
import baselines
from baselines import DeepSet, EgoAttention, LFFDS, MODELS
from perceiver import DecisionPerceiver

ROOT = REPO = Path(__file__).resolve().parent
sys.path.append(str(REPO / "bench"))  # bench/ holds scripts, not a package; some of them are tested here
import comparison  # noqa: E402
import crash_causes  # noqa: E402
import check_study_runs  # noqa: E402
import cpu_kernels  # noqa: E402
import floors  # noqa: E402
import glance  # noqa: E402
import learning_study  # noqa: E402
import main_command  # noqa: E402
import mutation_sweep  # noqa: E402
import claims as paper_claims  # noqa: E402  (bench/claims.py)
import intervals  # noqa: E402
import own_best  # noqa: E402
import roundabout_duration  # noqa: E402

torch.set_num_threads(1)  # tests run beside env worker processes on 2 cores
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # headless rendering (dummy gives black frames)

# ==================================================================================================
# envs.py: scenarios, observation, nine meta-actions
# ==================================================================================================


LANE_WIDTH = 4.0


@pytest.mark.parametrize("name", envs.SCENARIOS)
@pytest.mark.parametrize("actions", envs.ACTION_SETS)
def test_env_checker_passes(name, actions):
    env = envs.make_env(name, actions=actions, max_vehicles=5)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.n == envs.n_actions(name, actions)
    assert list(env.unwrapped.action_type.actions.values()) == envs.action_names(name, actions)
    env.close()


def test_action_sets_have_the_documented_order():
    assert envs.action_names("highway") == [
        "KEEP", "LEFT_HALF", "LEFT_FULL", "RIGHT_HALF", "RIGHT_FULL",
        "FASTER_SMALL", "FASTER_LARGE", "SLOWER_SMALL", "SLOWER_LARGE",
    ]
    assert envs.action_names("intersection") == ["KEEP", "FASTER_SMALL", "FASTER_LARGE", "SLOWER_SMALL", "SLOWER_LARGE"]
    assert envs.action_names("roundabout", "five") == ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
    assert envs.action_names("intersection", "five") == ["SLOWER", "IDLE", "FASTER"]


def _empty_highway(lane: int):
    """highway-fast with no traffic and the ego in a given lane (0 = leftmost of 3)."""
    env = envs.make_env("highway-fast", config={"vehicles_count": 0, "initial_lane_id": lane}, seed=0)
    return env, env.unwrapped


def _lateral_after(lane: int, actions, settle_steps: int = 6) -> float:
    """The ego's y after the given actions followed by KEEP steps until it settles."""
    env, core = _empty_highway(lane)
    index = {name: i for i, name in core.action_type.actions.items()}
    for name in list(actions) + ["KEEP"] * settle_steps:
        env.step(index[name])
    y = core.vehicle.position[1]
    env.close()
    return y


def test_half_lane_change_settles_half_a_lane_away():
    start = 1 * LANE_WIDTH
    left = _lateral_after(1, ["LEFT_HALF"])
    right = _lateral_after(1, ["RIGHT_HALF"])
    assert abs(left - (start - LANE_WIDTH / 2)) < 0.1 * LANE_WIDTH / 2
    assert abs(right - (start + LANE_WIDTH / 2)) < 0.1 * LANE_WIDTH / 2


def test_two_half_moves_equal_one_full_move():
    start = 1 * LANE_WIDTH
    for half, full, sign in [("LEFT_HALF", "LEFT_FULL", -1), ("RIGHT_HALF", "RIGHT_FULL", +1)]:
        twice_half = _lateral_after(1, [half, "KEEP", "KEEP", half])
        once_full = _lateral_after(1, [full])
        assert abs(twice_half - once_full) < 0.1 * LANE_WIDTH / 2
        assert abs(once_full - (start + sign * LANE_WIDTH)) < 0.1 * LANE_WIDTH / 2


def test_lateral_moves_are_clipped_at_the_road_edges():
    leftmost, rightmost = 0.0, 2 * LANE_WIDTH  # highway-fast has three lanes
    for action in ["LEFT_HALF", "LEFT_FULL"]:
        assert abs(_lateral_after(0, [action]) - leftmost) < 0.05
    for action in ["RIGHT_HALF", "RIGHT_FULL"]:
        assert abs(_lateral_after(2, [action]) - rightmost) < 0.05
    # A half move from the middle of the two outer lanes stops at the edge lane's centre.
    assert abs(_lateral_after(1, ["RIGHT_HALF", "KEEP", "RIGHT_FULL"]) - rightmost) < 0.1 * LANE_WIDTH / 2


def test_lateral_offset_persists_over_the_frames_of_a_policy_step():
    env, core = _empty_highway(1)
    env.step(1)  # LEFT_HALF: only the first of the 5 frames receives it
    assert core.vehicle.lateral_offset == pytest.approx(-LANE_WIDTH / 2)
    env.step(0)  # KEEP keeps the reference
    assert core.vehicle.lateral_offset == pytest.approx(-LANE_WIDTH / 2)
    assert core.vehicle.lateral_reference() == pytest.approx(0.5)


def test_speed_actions_move_the_target_on_the_fine_grid():
    grid = envs.fine_speed_grid(envs.DEFAULT_TARGET_SPEEDS["highway"])
    np.testing.assert_allclose(grid, [20, 22.5, 25, 27.5, 30])
    cases = [  # action, expected target speed from a settled 25 m/s
        ("FASTER_SMALL", 27.5), ("FASTER_LARGE", 30.0), ("SLOWER_SMALL", 22.5), ("SLOWER_LARGE", 20.0), ("KEEP", 25.0),
    ]
    for action, expected in cases:
        env, core = _empty_highway(1)
        index = {name: i for i, name in core.action_type.actions.items()}
        env.step(index["KEEP"])
        assert core.vehicle.speed == pytest.approx(25.0, abs=0.01)
        env.step(index[action])
        assert core.vehicle.target_speed == expected, action
        env.close()


def test_speed_actions_are_clipped_at_both_ends_of_the_grid():
    env, core = _empty_highway(1)
    index = {name: i for i, name in core.action_type.actions.items()}
    for _ in range(5):
        env.step(index["FASTER_LARGE"])
    assert core.vehicle.target_speed == 30.0
    env.step(index["FASTER_SMALL"])
    assert core.vehicle.target_speed == 30.0
    for _ in range(6):
        env.step(index["SLOWER_LARGE"])
    assert core.vehicle.target_speed == 20.0
    env.step(index["SLOWER_SMALL"])
    assert core.vehicle.target_speed == 20.0


def test_speed_actions_step_from_the_current_speed_not_the_last_target():
    """As highway-env's FASTER/SLOWER: the new target is a grid step from the grid speed nearest the
    current speed, so an action while the ego is still accelerating counts from where it is."""
    env, core = _empty_highway(1)
    index = {name: i for i, name in core.action_type.actions.items()}
    env.step(index["KEEP"])
    env.step(index["FASTER_LARGE"])  # target 30 m/s (grid index 4)
    ego = core.vehicle
    ego.speed = 26.0  # as if still accelerating: the grid speed nearest it is 25 m/s (index 2)
    expected = ego.index_to_speed(ego.speed_to_index(ego.speed) - 1)
    assert (ego.speed_index, expected) == (4, 22.5)
    env.step(index["SLOWER_SMALL"])
    assert ego.target_speed == expected


def test_available_actions_leave_out_moves_off_the_road_and_off_the_speed_grid():
    env, core = _empty_highway(0)  # the leftmost lane of 3
    index = {name: i for i, name in core.action_type.actions.items()}
    available = lambda: {core.action_type.actions[i] for i in core.action_type.get_available_actions()}  # noqa: E731
    for _ in range(6):  # to the top of the grid (30 m/s, index 4 of 5)
        env.step(index["FASTER_LARGE"])
    assert core.vehicle.speed_to_index(core.vehicle.speed) == 4
    assert available() == set(envs.NINE_ACTIONS) - {"LEFT_HALF", "LEFT_FULL", "FASTER_SMALL", "FASTER_LARGE"}
    env.step(index["RIGHT_HALF"])  # half a lane right of lane 0: half a lane left is on the road again
    env.step(index["SLOWER_SMALL"])
    assert core.vehicle.speed_to_index(core.vehicle.speed) == 3
    assert available() == set(envs.NINE_ACTIONS) - {"LEFT_FULL", "FASTER_LARGE"}


def test_large_speed_step_equals_the_stock_faster_action():
    speeds = {}
    for actions, name in [("nine", "FASTER_LARGE"), ("five", "FASTER")]:
        env = envs.make_env("highway-fast", actions=actions, config={"vehicles_count": 0}, seed=0)
        index = {n: i for i, n in env.unwrapped.action_type.actions.items()}
        env.step(index[name])
        speeds[actions] = (env.unwrapped.vehicle.target_speed, env.unwrapped.vehicle.speed)
    assert speeds["nine"] == speeds["five"]


def _ring_vehicle(lane_id: int, destination: str, accelerate: bool = True):
    """The roundabout emptied of traffic, the ego re-placed on the ring's (ee, nx, lane_id) lane."""
    env = envs.make_env("roundabout", seed=0, accelerate=accelerate)
    core = env.unwrapped
    lane = core.road.network.get_lane(("ee", "nx", lane_id))
    ego = core.action_type.vehicle_class(core.road, lane.position(2.0, 0.0), heading=lane.heading_at(2.0), speed=8.0)
    ego.plan_route_to(destination)
    core.road.vehicles = [ego]
    core.vehicle = ego
    return env, core


def _ring_radius_after(first_action: str, steps: int = 4):
    env, core = _ring_vehicle(lane_id=1, destination="we")  # outer lane, radius 24 m; stay on the ring
    index = {n: i for i, n in core.action_type.actions.items()}
    env.step(index[first_action])
    segments = set()
    for _ in range(steps):
        env.step(index["KEEP"])
        segments.add(core.vehicle.lane_index[:2])
    return np.linalg.norm(core.vehicle.position), segments, core.vehicle  # the ring is centred on the origin


def test_half_lane_offset_holds_on_the_curved_ring_and_across_segments():
    # Measured against KEEP on the same lane: highway-env's lateral controller itself settles a few
    # decimetres inside a curved lane's centre line.
    radius_keep, _, _ = _ring_radius_after("KEEP")
    radius_half, segments, ego = _ring_radius_after("LEFT_HALF")
    assert len(segments) >= 2, "the test must cross a lane-segment boundary"
    assert abs((radius_keep - radius_half) - LANE_WIDTH / 2) < 0.1 * LANE_WIDTH / 2
    assert ego.lateral_offset == pytest.approx(-LANE_WIDTH / 2)


@pytest.mark.parametrize("accelerate", [True, False])  # fastsim's copy of follow_road, and the stock one
def test_lateral_offset_is_dropped_where_the_road_narrows(accelerate):
    env, core = _ring_vehicle(lane_id=0, destination="nxs", accelerate=accelerate)  # inner lane, then the exit
    index = {n: i for i, n in core.action_type.actions.items()}
    env.step(index["RIGHT_HALF"])
    assert core.vehicle.lateral_offset == pytest.approx(LANE_WIDTH / 2)
    for _ in range(6):
        env.step(index["KEEP"])
        if core.vehicle.target_lane_index[:2] == ("nx", "nxs"):
            break
    assert core.vehicle.target_lane_index[:2] == ("nx", "nxs"), "the ego should have reached the exit"
    assert core.vehicle.lateral_offset == 0.0


def test_roundabout_reward_uses_action_names_and_the_fine_speed_grid():
    env = envs.make_env("roundabout", seed=0)
    core = env.unwrapped
    index = {n: i for i, n in core.action_type.actions.items()}
    _, _, _, _, info = env.step(index["LEFT_HALF"])
    assert info["rewards"]["lane_change_reward"] is True
    _, _, _, _, info = env.step(index["FASTER_LARGE"])
    assert info["rewards"]["lane_change_reward"] is False
    assert info["rewards"]["high_speed_reward"] == core.vehicle.speed_index / 4


def test_others_are_the_true_relative_states():
    """Unscaled rows equal the simulator's relative states, heading included (roundabout: headings differ)."""
    max_vehicles = 3
    env = envs.make_env("roundabout", max_vehicles=max_vehicles, seed=1)
    core = env.unwrapped
    for step in range(6):
        obs, *_ = env.step(0)
        ego = core.vehicle
        others = [v for v in core.road.vehicles if v is not ego]
        distance = [np.linalg.norm(v.position - ego.position) for v in others]
        visible = [others[i] for i in np.argsort(distance) if distance[i] < core.PERCEPTION_DISTANCE][:max_vehicles]
        assert obs["mask"].sum() == len(visible)
        assert np.all(obs["mask"][: len(visible)] == 1) and np.all(obs["mask"][len(visible):] == 0)
        assert np.all(obs["others"][len(visible):] == 0)
        for row, v in zip(obs["others"][: len(visible)] * envs.OTHERS_SCALE, visible):
            dtheta = v.heading - ego.heading
            expected = [*(v.position - ego.position), *(v.velocity - ego.velocity), np.cos(dtheta), np.sin(dtheta)]
            np.testing.assert_allclose(row, expected, rtol=1e-5, atol=1e-4)
        ego_si = obs["ego"] * envs.EGO_SCALE
        np.testing.assert_allclose(
            ego_si, [*ego.position, *ego.velocity, np.cos(ego.heading), np.sin(ego.heading)], rtol=1e-5, atol=1e-4
        )
    headings = {round(v.heading, 3) for v in core.road.vehicles}
    assert len(headings) > 1, "the check is only meaningful where headings differ"


def test_vehicles_beyond_the_perception_distance_are_not_observed_and_the_ego_position_is_clipped():
    """highway-env's 200 m perception distance bounds "others" (the nearest first, however many slots are
    free); the ego's world position saturates at ±EGO_POSITION_BOUND, so the observation stays in its space."""
    env = envs.make_env("highway-fast", max_vehicles=15, seed=0)
    env.reset(seed=0)
    core = env.unwrapped
    ego, others = core.vehicle, [v for v in core.road.vehicles if v is not core.vehicle]
    limit = core.PERCEPTION_DISTANCE
    for k, v in enumerate(others):  # every other vehicle ahead in the ego's lane, 60 m apart
        v.position = ego.position + np.array([60.0 * (k + 1), 0.0])
    seen = [v for v in others if np.linalg.norm(v.position - ego.position) < limit]
    assert 0 < len(seen) < 15 < len(others), "the check needs vehicles beyond the limit and free slots"
    obs = core.observation_type.observe()
    assert obs["mask"].tolist() == [1.0] * len(seen) + [0.0] * (15 - len(seen))
    np.testing.assert_allclose(obs["others"][: len(seen), 0] * envs.OTHERS_SCALE[0], [60.0 * (k + 1) for k in range(len(seen))],
                               rtol=1e-5)
    ego.position = np.array([envs.EGO_POSITION_BOUND + 250.0, -(envs.EGO_POSITION_BOUND + 1.0)])
    obs = core.observation_type.observe()
    assert obs["ego"][:2].tolist() == [envs.EGO_POSITION_BOUND / envs.EGO_SCALE[0], -envs.EGO_POSITION_BOUND / envs.EGO_SCALE[1]]
    assert env.observation_space.contains(obs)


def test_position_scale_changes_only_the_position_divisors():
    """config "position_scale" = [x, y] metres: the same trajectory, its positions divided by that scale."""
    default = envs.make_env("highway-fast", max_vehicles=5)
    scaled = envs.make_env("highway-fast", max_vehicles=5, config={"position_scale": [100, 10]})
    check_env(scaled.unwrapped, skip_render_check=True)
    obs_default, _ = default.reset(seed=4)
    obs_scaled, _ = scaled.reset(seed=4)
    for step in range(5):
        for key in ("ego", "others"):
            np.testing.assert_array_equal(obs_scaled[key][..., [0, 2, 3, 4, 5]], obs_default[key][..., [0, 2, 3, 4, 5]])
            np.testing.assert_allclose(obs_scaled[key][..., 1], 10 * obs_default[key][..., 1], rtol=1e-6)
        np.testing.assert_allclose(obs_scaled["ego"] * scaled.unwrapped.observation_type.ego_scale,
                                   obs_default["ego"] * envs.EGO_SCALE, rtol=1e-6, atol=1e-6)
        assert scaled.observation_space.contains(obs_scaled)
        assert np.any(obs_scaled["others"][:, 1] != 0), "the check is only meaningful with vehicles in other lanes"
        obs_default, *_ = default.step(step % default.action_space.n)
        obs_scaled, *_ = scaled.step(step % default.action_space.n)
    for env in (default, scaled):
        env.close()


@pytest.mark.parametrize("bad", [[1.0], [0, 10], [100, float("nan")], "10", None])
def test_position_scale_rejects_what_is_not_two_positive_numbers(bad):
    with pytest.raises(ValueError, match=r"^position_scale must be two positive numbers \[x, y\] in metres, got "):
        envs.make_env("roundabout", config={"position_scale": bad})


def test_the_intersection_leaves_the_other_scenarios_traffic_alone():
    # highway-env's intersection tunes its traffic's class; that class must not be every scenario's IDMVehicle
    env = envs.make_env("intersection", seed=0)
    env.step(0)
    traffic = {type(v) for v in env.unwrapped.road.vehicles if v is not env.unwrapped.vehicle}
    env.close()
    assert traffic == {envs.IntersectionIDMVehicle} and envs.IntersectionIDMVehicle.COMFORT_ACC_MAX == 6
    assert (IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == (3.0, -5.0)
    assert IDMVehicle.DISTANCE_WANTED == 5.0 + Vehicle.LENGTH


def test_vector_env_returns_final_obs_when_an_episode_ends():
    vec = envs.make_vec_env("roundabout", n_envs=2, seed=0, max_vehicles=4)
    try:
        obs, _ = vec.reset(seed=0)
        assert obs["others"].shape == (2, 4, 6) and obs["mask"].shape == (2, 4)
        for _ in range(30):  # roundabout episodes last 11 policy steps at most
            obs, reward, terminated, truncated, info = vec.step(np.zeros(2, dtype=np.int64))
            ended = terminated | truncated
            if ended.any():
                break
        assert ended.any()
        assert np.array_equal(info["_final_obs"], ended)
        i = int(np.flatnonzero(ended)[0])
        final = info["final_obs"][i]
        assert final["others"].shape == (4, 6)
        assert not np.array_equal(final["ego"], obs["ego"][i]), "obs must already be the next episode's first"
    finally:
        vec.close()


def _same(a, b) -> bool:
    """a and b hold the same values with the same types, arrays compared by dtype, shape and bytes."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        return all(map(_same, a.ravel(), b.ravel())) if a.dtype == object else a.tobytes() == b.tobytes()
    return pickle.dumps(a) == pickle.dumps(b)


def _vector_steps(vec, steps: int) -> list:
    """A vector env's results over a reset, random steps, a partial reset (reset_mask) and one more step;
    the info keys highway-env draws at random on every reset (an unseeded action sample and the rewards
    computed from it) only for the envs that were not reset."""
    def comparable(result, reset):
        *arrays, info = result
        info = dict(info)
        if "action" in info:
            info["action"] = info["action"][~reset]
        if "rewards" in info:
            info["rewards"] = {name: values[~reset] for name, values in info["rewards"].items()}
        return arrays, info

    rng = np.random.default_rng(1)
    results = [comparable(vec.reset(seed=3), np.ones(vec.num_envs, dtype=bool))]
    for _ in range(steps):
        step = vec.step(rng.integers(0, vec.single_action_space.n, size=vec.num_envs))
        results.append(comparable(step, step[2] | step[3]))
    mask = np.arange(vec.num_envs) % 2 == 0
    results.append(comparable(vec.reset(seed=[7 + i for i in range(vec.num_envs)], options={"reset_mask": mask}),
                              mask))
    step = vec.step(rng.integers(0, vec.single_action_space.n, size=vec.num_envs))
    results.append(comparable(step, step[2] | step[3]))
    results.append([env.np_random.bit_generator.state for env in vec.call("unwrapped")])
    return results


def test_worker_processes_step_the_envs_as_one_process_does_whatever_their_number():
    """5 roundabout envs in 1, 2 or 5 worker processes (each stepping its share in turn) against all five in
    this process (gymnasium's SyncVectorEnv): the same observations, rewards, endings, infos (final_obs
    and final_info included), partial resets, and RNG states, over episodes that end and restart."""
    def run(**kwargs):
        with envs.closing(envs.make_vec_env("roundabout", n_envs=5, seed=3, max_vehicles=4, **kwargs)) as vec:
            return vec, _vector_steps(vec, 25)
    reference_env, reference = run(asynchronous=False)
    assert isinstance(reference_env, gym.vector.SyncVectorEnv)
    for workers in (1, 2, 5):
        vec, results = run(workers=workers)
        assert isinstance(vec, envs.WorkerProcessVectorEnv) and len(vec.processes) == workers
        assert sorted(i for share in vec.shares for i in share) == list(range(5))
        assert [i for i, (a, b) in enumerate(zip(reference, results)) if not _same(a, b)] == [], workers
    assert any("final_obs" in info for _, info in reference[1:-1]), "no episode ended: final_obs unchecked"


def test_an_error_in_a_worker_is_raised_in_the_main_process():
    with envs.closing(envs.make_vec_env("roundabout", n_envs=3, seed=0, workers=2)) as vec:
        vec.reset(seed=0)
        with pytest.raises(KeyError) as error:
            vec.step(np.array([0, 0, 99]))  # no action 99: the env in worker 1 raises
        assert "in an environment worker process" in "".join(getattr(error.value, "__notes__", []))
    with pytest.raises(ValueError, match=r"workers must be an integer from 1 to n_envs \(3\), got 4"):
        envs.make_vec_env("roundabout", n_envs=3, workers=4)


def test_bad_input_names_the_value_and_the_choices():
    with pytest.raises(ValueError, match=r"unknown scenario 'highwy'.*highway, highway-fast, intersection, roundabout"):
        envs.make_env("highwy")
    with pytest.raises(ValueError, match=r"unknown action set 'seven'.*nine, five"):
        envs.make_env("roundabout", actions="seven")
    with pytest.raises(ValueError, match=r"max_vehicles must be an integer >= 1, got 0"):
        envs.make_env("roundabout", max_vehicles=0)
    with pytest.raises(ValueError, match=r"unknown scenario 'merge'"):
        envs.make_vec_env("merge", n_envs=2)


# ==================================================================================================
# fastsim/: accelerated simulation, identical trajectories
# ==================================================================================================

# --------------------------------------------------------------------------------------------------
# Exact comparison helpers
# --------------------------------------------------------------------------------------------------

VEHICLE_FIELDS = (
    "position", "heading", "speed", "lane_index", "target_lane_index", "target_speed", "speed_index",
    "crashed", "hit", "impact", "action", "route", "timer", "lateral_offset", "is_yielding",
    "yield_timer", "DELTA", "enable_lane_change", "check_collisions", "color",
)
_MISSING = "<missing>"


def freeze(x):
    """A hashable, exactly comparable form of x: floats by their bytes, so -0.0 != 0.0 and NaN == NaN."""
    if isinstance(x, np.ndarray):
        return ("array", x.dtype.str, x.shape, x.tobytes())
    if isinstance(x, (float, np.floating)):
        return ("float", np.float64(x).tobytes())
    if isinstance(x, (bool, np.bool_)):
        return ("bool", bool(x))
    if isinstance(x, (int, np.integer)):
        return ("int", int(x))
    if isinstance(x, dict):
        return ("dict", tuple((k, freeze(v)) for k, v in sorted(x.items(), key=lambda kv: str(kv[0]))))
    if isinstance(x, (list, tuple)):
        return (type(x).__name__, tuple(freeze(v) for v in x))
    return x


def vehicle_state(v) -> tuple:
    return (type(v).__name__,) + tuple(freeze(getattr(v, f, _MISSING)) for f in VEHICLE_FIELDS)


def road_state(road) -> tuple:
    return tuple(vehicle_state(v) for v in road.vehicles) + tuple(vehicle_state(o) for o in road.objects)


def env_state(env) -> tuple:
    u = env.unwrapped
    return (road_state(u.road), freeze(u.time), u.steps, freeze(u.np_random.bit_generator.state))


def assert_same(stock, fast, where: str) -> None:
    if stock == fast:
        return
    if isinstance(stock, tuple) and isinstance(fast, tuple) and len(stock) == len(fast):
        for i, (a, b) in enumerate(zip(stock, fast)):
            if a != b:
                assert_same(a, b, f"{where}[{i}]")
    raise AssertionError(f"{where}: stock {stock!r} != accelerated {fast!r}")


# --------------------------------------------------------------------------------------------------
# The accelerated classes are really in use
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", envs.SCENARIOS)
def test_make_env_uses_accelerated_road(name):
    fast = envs.make_env(name, seed=0, accelerate=True)
    stock = envs.make_env(name, seed=0, accelerate=False)
    base = RegulatedRoad if name == "intersection" else Road
    for _ in range(2):  # every reset builds a new road: it must be accelerated again
        road = fast.unwrapped.road
        assert isinstance(road, fastsim.FastRoad) and isinstance(road, base)
        assert isinstance(road.network, fastsim.FastRoadNetwork)
        if name == "intersection":
            assert type(road) is fastsim.FastRegulatedRoad
        assert type(stock.unwrapped.road) is base and type(stock.unwrapped.road.network) is RoadNetwork
        fast.reset(seed=1)
        stock.reset(seed=1)


def test_config_accelerate_false_gives_stock_highway_env():
    """train.py --env-config '{"accelerate": false}' reaches make_env through config: it must be honoured."""
    stock = envs.make_env("roundabout", seed=0, config={"accelerate": False})
    assert type(stock.unwrapped.road) is Road
    assert isinstance(envs.make_env("roundabout", seed=0, config={}).unwrapped.road, fastsim.FastRoad)
    with pytest.raises(ValueError, match=r"accelerate=True contradicts config\['accelerate'\]=False"):
        envs.make_env("roundabout", config={"accelerate": False}, accelerate=True)


def counting(calls: collections.Counter, key: str, f):
    """f, counting its calls in calls[key]: to monkeypatch a method or function in its place."""
    def wrapped(*args, **kwargs):
        calls[key] += 1
        return f(*args, **kwargs)
    return wrapped


def test_fast_code_paths_run(monkeypatch):
    """The filters are exercised (not a stock-against-stock comparison) and actually filter."""
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)  # section 1's filters (the compiled frames have their own)
    calls = collections.Counter()
    monkeypatch.setattr(fastsim.frame._Frame, "on_lane", counting(calls, "on_lane", fastsim.frame._Frame.on_lane))
    monkeypatch.setattr(RoadObject, "handle_collisions", counting(calls, "pairs", RoadObject.handle_collisions))
    monkeypatch.setattr(fastsim.network._LaneTable, "cell", counting(calls, "cells", fastsim.network._LaneTable.cell))
    env = envs.make_env("highway", seed=0, config={"vehicles_count": 30})
    n = len(env.unwrapped.road.vehicles)
    env.step(0)  # one policy step: 15 frames
    assert calls["on_lane"] > 15 * n  # every IDM query went through the frame
    assert calls["pairs"] < 15 * n * (n - 1) / 2 / 5  # most pairs never reach handle_collisions
    road = collision_scene()
    fastsim.accelerate_road(road)
    calls["pairs"] = 0
    road.step(1 / 15)
    n = len(road.vehicles)
    assert 0 < calls["pairs"] < n * (n - 1) / 2 + n * len(road.objects)  # close pairs do get checked
    env = envs.make_env("roundabout", seed=0)
    env.step(0)
    assert calls["cells"] > 0  # the roundabout's 32 lanes use the lane table


def test_accelerate_road_is_idempotent_and_subclasses():
    net = RoadNetwork.straight_road_network(3)
    road = Road(network=net)
    fastsim.accelerate_road(road)
    cls, net_cls = type(road), type(road.network)
    fastsim.accelerate_road(road)
    assert type(road) is cls is fastsim.FastRoad and type(road.network) is net_cls is fastsim.FastRoadNetwork

    class MyRoad(Road):
        def act(self):  # an override of the base class must keep precedence
            self.acted = True
            super().act()

    mine = MyRoad(network=RoadNetwork.straight_road_network(2))
    fastsim.accelerate_road(mine)
    assert isinstance(mine, MyRoad) and isinstance(mine, fastsim.FastRoad)
    assert type(mine).__mro__.index(MyRoad) < type(mine).__mro__.index(fastsim.FastRoad)
    mine.act()
    assert mine.acted
    with pytest.raises(TypeError):
        fastsim.accelerate_road(object())


def test_accelerated_env_copies_and_pickles():
    env = envs.make_env("intersection", seed=0)
    env.step(0)
    road = env.unwrapped.road
    for clone in (copy.deepcopy(road), pickle.loads(pickle.dumps(road))):
        assert type(clone) is fastsim.FastRegulatedRoad and type(clone.network) is fastsim.FastRoadNetwork
        assert road_state(clone) == road_state(road)
        clone.act()
        clone.step(1 / 15)


# --------------------------------------------------------------------------------------------------
# Whole episodes: stock and accelerated in lockstep
# --------------------------------------------------------------------------------------------------


def run_lockstep(name, actions, seed, steps, config=None):
    stock = envs.make_env(name, actions=actions, seed=seed, accelerate=False, config=config)
    fast = envs.make_env(name, actions=actions, seed=seed, accelerate=True, config=config)
    assert not isinstance(stock.unwrapped.road, fastsim.FastRoad)
    assert isinstance(fast.unwrapped.road, fastsim.FastRoad)
    assert_same(env_state(stock), env_state(fast), f"{name} seed {seed} reset")
    rng = np.random.default_rng(seed)
    episodes = 0
    for t in range(steps):
        action = int(rng.integers(stock.action_space.n))
        out_stock, out_fast = stock.step(action), fast.step(action)
        where = f"{name}/{actions} seed {seed} step {t}"
        assert_same(freeze(out_stock), freeze(out_fast), where + " (obs, reward, terminated, truncated, info)")
        assert_same(env_state(stock), env_state(fast), where + " state")
        if out_stock[2] or out_stock[3]:
            episodes += 1
            reset_seed = seed + 1000 * episodes
            (obs_stock, info_stock), (obs_fast, info_fast) = stock.reset(seed=reset_seed), fast.reset(seed=reset_seed)
            # highway-env's reset info holds action_space.sample() of a freshly built, unseeded space
            # (and the rewards of that random action): not reproducible, so left out.
            for info in (info_stock, info_fast):
                info.pop("action"), info.pop("rewards")
            assert_same(freeze((obs_stock, info_stock)), freeze((obs_fast, info_fast)), where + " reset")
            assert_same(env_state(stock), env_state(fast), where + " state after reset")
    return episodes


# (scenario, seeds, steps per seed): highway-v0 costs ~0.2 s per stock step, the others ~10x less.
EPISODE_CASES = [
    ("highway", range(2), 3),
    ("highway-fast", range(3), 12),
    ("intersection", range(3), 13),
    ("roundabout", range(4), 12),
]


@pytest.mark.parametrize("actions", envs.ACTION_SETS)
@pytest.mark.parametrize("name, seeds, steps", EPISODE_CASES, ids=[c[0] for c in EPISODE_CASES])
def test_episodes_identical(name, seeds, steps, actions):
    for seed in seeds:
        run_lockstep(name, actions, seed, steps)


@pytest.mark.parametrize("seed", [0, 1])
def test_highway_v0_identical_for_a_whole_episode_length(seed):
    # highway-v0's episode is 40 policy steps: 40 steps cover the longest episode, and every reset after
    # a crash on the way
    assert envs.make_env("highway").unwrapped.config["duration"] == 40
    episodes = run_lockstep("highway", "nine", seed, 40)
    assert episodes >= 1


def test_dense_highway_identical():
    # Twice the density: more lane changes, close following and traffic-traffic contacts.
    run_lockstep("highway", "five", 7, 3, config={"vehicles_density": 2.0, "vehicles_count": 40})


def test_connected_lanes_mode_identical():
    # highway-env's option to search the next/previous lane segments: fastsim leaves it to the stock code.
    run_lockstep("roundabout", "nine", 3, 6, config={"neighbour_vehicles_connected_lanes": True})


# --------------------------------------------------------------------------------------------------
# Constructed scenes
# --------------------------------------------------------------------------------------------------


class Probe(Vehicle):
    """A parked car that, during every Road.act(), records every vehicle's neighbours on every lane."""

    def __init__(self, road, position, lane_indexes):
        super().__init__(road, position, heading=0.0, speed=0.0)
        self.lane_indexes = list(lane_indexes) + [None]
        self.log = []

    def act(self, action=None):
        where = {id(v): i for i, v in enumerate(self.road.vehicles + self.road.objects)}
        self.log.append([
            tuple(where.get(id(n), "?") if n is not None else None for n in self.road.neighbour_vehicles(v, lane))
            for v in self.road.vehicles for lane in self.lane_indexes
        ])


def run_scene(build, frames, dt=1 / 15):
    """Build a scene twice (stock, accelerated), run `frames` frames of act()+step(), compare each."""
    stock_road, fast_road = build(), build()
    fastsim.accelerate_road(fast_road)
    assert type(stock_road) is Road and isinstance(fast_road, fastsim.FastRoad)
    for frame in range(frames):
        for road in (stock_road, fast_road):
            road.act()
            road.step(dt)
        probes = [[v for v in road.vehicles if isinstance(v, Probe)] for road in (stock_road, fast_road)]
        for p_stock, p_fast in zip(*probes):
            assert_same(freeze(p_stock.log), freeze(p_fast.log), f"frame {frame} neighbours")
        assert_same(road_state(stock_road), road_state(fast_road), f"frame {frame} state")
    return stock_road, fast_road


def straight_scene(probe=True):
    """Three 100 m lanes (centres y = 0, 4, 8). The neighbour test's lane band is |y - centre| <= 3 and
    -5 <= s < 105: vehicles sit exactly on those limits, one float step inside or outside them, and
    several share one longitudinal position (ties for front and rear). The probe records neighbours."""
    net = RoadNetwork.straight_road_network(3, length=100.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    tiny = 1e-12
    spots = [
        (20.0, 0.0), (20.0, 0.0), (20.0, 0.0),          # same spot: ties, and a crash
        (20.0, 3.0), (20.0, 3.0 + tiny), (20.0, -3.0),   # lane 0's band edge, both sides; lane 1's too
        (20.0, 2.0), (40.0, 6.0), (40.0, 11.0), (40.0, 11.0 + tiny), (40.0, -3.0 - tiny),
        (-5.0, 4.0), (-5.0 - tiny, 4.0), (105.0, 8.0), (105.0 - tiny, 8.0), (60.0, 4.0), (60.0, 8.0),
        (np.nextafter(60.0, 0.0), 8.0), (np.nextafter(60.0, 100.0), 8.0),
    ]
    for k, (x, y) in enumerate(spots):
        v = IDMVehicle(road, [x, y], heading=0.0, speed=5.0 + (k % 3))
        road.vehicles.append(v)
    if probe:
        road.vehicles.append(Probe(road, [50.0, 20.0], net.lanes_dict()))
    return road


def test_scene_ties_and_lane_boundaries():
    stock, fast = run_scene(straight_scene, frames=12)
    assert any(v.crashed for v in stock.vehicles)  # the shared spot collided, in both


def roundabout_scene():
    """The roundabout's ring (circular lanes, 8 segments x 2 radii), its sine entries and straight
    approaches, with vehicles on segment joints, on lane-band edges and at the centre."""
    env = envs.make_env("roundabout", seed=0, accelerate=False)
    net = env.unwrapped.road.network
    road = Road(network=net, np_random=np.random.RandomState(0))
    spots = [np.zeros(2)]  # the centre: arctan2(0, 0)
    for index, lane in net.lanes_dict().items():
        if isinstance(lane, CircularLane):
            for s, lat in ((0.0, 0.0), (lane.length, 0.0), (lane.length / 2, 3.0), (lane.length / 2, -3.0)):
                spots.append(lane.position(s, lat))
        elif isinstance(lane, (SineLane, StraightLane)):
            spots.append(lane.position(lane.length / 3, 1.0))
    for k, p in enumerate(spots):
        lane = net.get_lane(net.get_closest_lane_index(p))
        heading = lane.heading_at(lane.local_coordinates(p)[0])
        road.vehicles.append(IDMVehicle(road, p, heading=heading, speed=2.0 + k % 4))
    road.vehicles.append(Probe(road, [0.0, 60.0], list(net.lanes_dict())[:4]))
    return road


def test_scene_curved_lanes():
    run_scene(roundabout_scene, frames=5)


class Box45(Vehicle):
    """A 4 m x 3 m car: its diagonal is exactly 5, so distances at the pre-check limit are exact."""

    LENGTH, WIDTH = 4.0, 3.0


def collision_scene():
    """Pairs at exactly the pre-check distance (diag_i + diag_j) / 2 + speed_i * dt, one float step
    above and below it, overlapping, and against obstacles. Parked cars (speed 0) keep the distances
    exact; moving ones test the speed term."""
    net = RoadNetwork.straight_road_network(4, length=2000.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    x = 10.0
    for dx, dy in ((3.0, 4.0), (5.0, 0.0), (np.nextafter(5.0, 9.0), 0.0), (np.nextafter(5.0, 0.0), 0.0),
                   (4.0, 0.0), (3.9, 0.5), (0.0, 3.0), (0.0, np.nextafter(3.0, 0.0))):
        road.vehicles += [Box45(road, [x, 4.0]), Box45(road, [x + dx, 4.0 + dy])]
        x += 50.0
    for speed in (3.0, -2.0, 10.0):  # moving: the leader drives into the rear of a parked car
        a = Box45(road, [x, 0.0], speed=speed)
        road.vehicles += [a, Box45(road, [x + 5.0 + speed / 15 + 1e-9, 0.0])]
        x += 50.0
    road.objects += [Obstacle(road, [x, 8.0]), Obstacle(road, [x + 40, 8.0])]
    road.vehicles += [Box45(road, [x + 2.5, 8.0]), Box45(road, [x + 40 + 3.5, 8.0])]
    return road


def test_scene_collision_distance():
    stock, fast = run_scene(collision_scene, frames=10)
    crashed = [v.crashed for v in stock.vehicles]
    assert any(crashed) and not all(crashed)


def test_a_collisions_impact_steps_on_the_copy_inside_a_compiled_frame(monkeypatch):
    """A car with an impact to apply (the frame after two cars touch) steps on copies._vehicle_step while the
    frame's other cars step in the motion kernel: no frame falls back to stepping vehicle by vehicle, and
    every frame is stock highway-env's."""
    if not (fastsim.kernels.KERNELS and fastsim.kernels._KERNELS_EXACT):
        pytest.skip("the compiled frames are off on this machine")
    calls = collections.Counter()
    monkeypatch.setattr(fastsim.copies, "_vehicle_step", counting(calls, "copy", fastsim.copies._vehicle_step))
    monkeypatch.setattr(fastsim.road.FastRoad, "_step_one_by_one",
                        lambda *args: pytest.fail("a frame stepped vehicle by vehicle"))

    def vehicles_only():
        road = collision_scene()
        road.objects.clear()  # (the compiled collisions take roads of vehicles only)
        return road
    stock, fast = run_scene(vehicles_only, frames=10)
    assert any(v.crashed for v in stock.vehicles) and calls["copy"] > 0


# --------------------------------------------------------------------------------------------------
# Closest lane and road rules, query by query
# --------------------------------------------------------------------------------------------------


def closest_lane_points(net, rng, n):
    lanes = net.lanes_list()
    points = list(rng.uniform(-150, 150, size=(n, 2)))  # the whole map and some way around it
    for lane in lanes:  # on and around every lane, including the cells' edges
        for s in (0.0, lane.length / 2, lane.length, -3.0, lane.length + 3.0):
            for lat in (0.0, 2.0, -2.0, 6.0):
                points.append(lane.position(s, lat))
    points += [np.array([fastsim.network.CELL * i, fastsim.network.CELL * j]) for i in range(-3, 4) for j in range(-3, 4)]
    return points


@pytest.mark.parametrize("name", ["intersection", "roundabout"])
def test_closest_lane_matches_stock(name):
    env = envs.make_env(name, seed=0, accelerate=True)
    net = env.unwrapped.road.network
    assert isinstance(net, fastsim.FastRoadNetwork)
    rng = np.random.default_rng(0)
    for p in closest_lane_points(net, rng, 300):
        for heading in (None, float(rng.uniform(-4, 4)), -np.pi):
            assert net.get_closest_lane_index(p, heading) == RoadNetwork.get_closest_lane_index(net, p, heading)


def test_closest_lane_ties_and_added_lanes():
    # Ten parallel lanes: a point half-way between two is at the same distance from both; np.argmin,
    # and so fastsim, must return the first.
    net = RoadNetwork.straight_road_network(10, length=50.0)
    road = Road(network=net)
    fastsim.accelerate_road(road)
    for y in (2.0, 6.0, 18.0, -2.0, 38.0):
        for x in (-1.0, 0.0, 25.0, 50.0, 51.0):
            assert net.get_closest_lane_index(np.array([x, y])) == RoadNetwork.get_closest_lane_index(net, [x, y])
    # A lane added after the table was built is seen.
    net.add_lane("a", "b", StraightLane([0.0, 2.0], [50.0, 2.0]))
    assert net.get_closest_lane_index(np.array([10.0, 2.0])) == ("a", "b", 0)


def test_conflicts_match_stock():
    env = envs.make_env("intersection", seed=1, actions="five", accelerate=True)
    road = env.unwrapped.road
    results = []
    for _ in range(6):
        env.step(2)
        road._fastsim_predictions = {}  # as inside enforce_road_rules
        for v1 in road.vehicles:
            for v2 in road.vehicles:
                if v1 is not v2:
                    stock = bool(RegulatedRoad.is_conflict_possible(v1, v2))
                    assert bool(road.is_conflict_possible(v1, v2)) == stock
                    results.append(stock)
        road._fastsim_predictions = None
    assert any(results) and not all(results)


class WideLane(StraightLane):
    """A lane type fastsim does not know (its on_lane band is wider than StraightLane's)."""

    def width_at(self, longitudinal: float) -> float:
        return 10.0


class BigBumper(IDMVehicle):
    """A vehicle with its own collision test (contact within 12 m): fastsim must check all its pairs."""

    def _is_colliding(self, other, dt):
        close = np.linalg.norm(other.position - self.position) < 12.0
        return close, False, np.zeros(2)


def unknown_types_scene(probe=True):
    net = RoadNetwork()
    for k in range(9):  # enough lanes for the lane table, one of them of an unknown type
        lane_cls = WideLane if k == 4 else StraightLane
        net.add_lane("a", "b", lane_cls([0.0, 4.0 * k], [300.0, 4.0 * k]))
    road = Road(network=net, np_random=np.random.RandomState(0))
    for k in range(12):
        cls = BigBumper if k % 4 == 0 else IDMVehicle
        road.vehicles.append(cls(road, [20.0 + 9.0 * k, 4.0 * (k % 9) + 0.5 * (k % 3)], speed=8.0 + k % 5))
    if probe:
        road.vehicles.append(Probe(road, [0.0, -20.0], net.lanes_dict()))
    return road


def test_scene_unknown_lane_and_collision_types():
    stock, fast = run_scene(unknown_types_scene, frames=10)
    assert any(v.crashed for v in stock.vehicles)


# ==================================================================================================
# perceiver.py and baselines.py: the four networks
# ==================================================================================================

N_ACTIONS = 9
NAMES = list(MODELS)


def make_model(name, seed=0):
    torch.manual_seed(seed)
    return MODELS[name](N_ACTIONS)


def make_batch(B=6, M=7, seed=1):
    """A batch with a full row, an all-absent row, and random presence elsewhere."""
    g = torch.Generator().manual_seed(seed)
    ego = torch.randn(B, 6, generator=g)
    others = torch.randn(B, M, 6, generator=g)
    mask = torch.rand(B, M, generator=g) > 0.4
    if M:
        mask[0] = True
        mask[1] = False
        mask[2, 0] = True
    others = others * mask.unsqueeze(-1)  # absent rows zero, as the env gives them
    return ego, others, mask


def weights_of(model, ego, others, mask):
    return model.attention_weights(ego, others, mask) if hasattr(model, "attention_weights") else None


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("M", [0, 1, 7])
def test_output_shapes_and_float_mask(name, M):
    model = make_model(name)
    ego, others, mask = make_batch(M=M)
    logits, value = model(ego, others, mask)
    assert logits.shape == (6, N_ACTIONS) and value.shape == (6,)
    logits_f, value_f = model(ego, others, mask.float())  # float {0, 1} mask gives the same
    assert torch.equal(logits, logits_f) and torch.equal(value, value_f)
    w = weights_of(model, ego, others, mask)
    if isinstance(model, DecisionPerceiver):
        assert w.shape == (6, model.config.n_latents, M)
    elif isinstance(model, EgoAttention):
        assert w.shape == (6, M)


@pytest.mark.parametrize("name", NAMES)
def test_vehicle_order_does_not_matter(name):
    model = make_model(name)
    ego, others, mask = make_batch(B=6, M=9)
    g = torch.Generator().manual_seed(5)
    perm = torch.stack([torch.randperm(9, generator=g) for _ in range(6)])  # a different order per sample
    others_p = others.gather(1, perm.unsqueeze(-1).expand(-1, -1, 6))
    mask_p = mask.gather(1, perm)
    with torch.no_grad():
        logits, value = model(ego, others, mask)
        logits_p, value_p = model(ego, others_p, mask_p)
        torch.testing.assert_close(logits_p, logits, rtol=0, atol=1e-5)
        torch.testing.assert_close(value_p, value, rtol=0, atol=1e-5)
        w = weights_of(model, ego, others, mask)
        if w is not None:  # the weights move with their vehicle
            w_p = weights_of(model, ego, others_p, mask_p)
            idx = perm if w.dim() == 2 else perm.unsqueeze(1).expand(-1, w.shape[1], -1)
            torch.testing.assert_close(w_p, w.gather(-1, idx), rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_masked_garbage_rows_change_nothing(name):
    model = make_model(name)
    ego, others, mask = make_batch(B=6, M=5)
    garbage = torch.randn(6, 4, 6) * 1e6
    garbage[:, 0] = float("inf")
    garbage[:, 1] = float("nan")
    others_g = torch.cat([others, garbage], dim=1)                     # (B, 9, 6)
    mask_g = torch.cat([mask, torch.zeros(6, 4, dtype=torch.bool)], dim=1)
    others_g[:, :5][~mask] = 1e3                                      # garbage in the absent slots too
    with torch.no_grad():
        logits, value = model(ego, others, mask)
        for m in (mask_g, mask_g.float()):
            logits_g, value_g = model(ego, others_g, m)
            torch.testing.assert_close(logits_g, logits, rtol=0, atol=1e-6)
            torch.testing.assert_close(value_g, value, rtol=0, atol=1e-6)
        w = weights_of(model, ego, others, mask)
        if w is not None:
            w_g = weights_of(model, ego, others_g, mask_g)
            torch.testing.assert_close(w_g[..., :5], w, rtol=0, atol=1e-6)
            absent = ~mask if w.dim() == 2 else ~mask.unsqueeze(1).expand_as(w)
            assert torch.all(w_g[..., 5:] == 0) and torch.all(w_g[..., :5][absent] == 0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("M", [0, 5])
def test_no_vehicle_present_is_finite_forward_and_backward(name, M):
    model = make_model(name)
    ego = torch.randn(3, 6, requires_grad=True)
    others = (torch.randn(3, M, 6) * 100).requires_grad_(True)
    mask = torch.zeros(3, M, dtype=torch.bool)
    logits, value = model(ego, others, mask)
    assert torch.isfinite(logits).all() and torch.isfinite(value).all()
    (logits.square().sum() + value.sum()).backward()
    for p in list(model.parameters()) + [ego, others]:
        assert p.grad is None or torch.isfinite(p.grad).all()
    with torch.no_grad():  # nobody present in M slots == nobody at all
        logits0, value0 = model(ego, torch.zeros(3, 0, 6), torch.zeros(3, 0, dtype=torch.bool))
        torch.testing.assert_close(logits, logits0, rtol=0, atol=1e-6)
        torch.testing.assert_close(value, value0, rtol=0, atol=1e-6)
        w = weights_of(model, ego, others, mask)
        if w is not None:
            assert torch.all(w == 0)
        if isinstance(model, DecisionPerceiver):  # the choice LatentCrossAttention documents:
            for p in model.parameters():  # (nonzero biases: with the zero initial ones any sum is 0)
                p.add_(torch.randn_like(p))
            features, _ = model.encode(ego, others, mask)  # the empty weighted sum, exactly 0
            assert torch.all(features[:, :-ego.shape[1]] == 0) and torch.equal(features[:, -ego.shape[1]:], ego)


@pytest.mark.parametrize("name", NAMES)
def test_gradient_reaches_every_parameter(name):
    model = make_model(name)
    ego, others, mask = make_batch(B=6, M=7)
    logits, value = model(ego, others, mask)
    loss = (logits * torch.randn_like(logits)).sum() + (value * torch.randn_like(value)).sum()
    loss.backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


def test_perceiver_attention_is_explicit_softmax_qk_v():
    torch.manual_seed(0)
    model = DecisionPerceiver(N_ACTIONS)
    ego, others, mask = make_batch(B=6, M=7)
    present = mask.clone()
    mask[1, 3] = True  # every sample here has someone present; the empty case has its own test
    present[1, 3] = True
    attn = model.cross_attn.attn
    with torch.no_grad():  # non-zero biases, so that the folding's handling of b_k and b_v is tested too
        attn.in_proj_bias.normal_()
        attn.out_proj.bias.normal_()
    D, h = model.config.latent_dim, model.config.n_heads
    d = D // h
    B, M = others.shape[:2]
    with torch.no_grad():
        tokens = model.encoder(others * present.unsqueeze(-1))               # (B, M, D)
        Wq, Wk, Wv = attn.in_proj_weight.chunk(3)
        bq, bk, bv = attn.in_proj_bias.chunk(3)
        Q = (model.cross_attn.latents @ Wq.T + bq).view(1, -1, h, d).transpose(1, 2)  # (1, h, N, d)
        K = (tokens @ Wk.T + bk).view(B, M, h, d).transpose(1, 2)            # (B, h, M, d)
        V = (tokens @ Wv.T + bv).view(B, M, h, d).transpose(1, 2)            # (B, h, M, d)
        scores = Q @ K.transpose(-2, -1) / math.sqrt(d)                      # (B, h, N, M)
        scores = scores.masked_fill(~present.view(B, 1, 1, M), float("-inf"))
        probs = scores.softmax(-1)
        out = (probs @ V).transpose(1, 2).reshape(B, -1, D)                  # (B, N, D)
        out = out @ attn.out_proj.weight.T + attn.out_proj.bias
        mine, _ = model.cross_attn(tokens, present)
        torch.testing.assert_close(mine, out, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(model.attention_weights(ego, others, mask), probs.mean(1), rtol=1e-5, atol=1e-6)
        logits, value = model.policy_value(torch.cat([out.flatten(1), ego], dim=-1))
        logits_m, value_m = model(ego, others, mask)
        torch.testing.assert_close(logits_m, logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(value_m, value, rtol=1e-5, atol=1e-5)


def test_ego_attention_is_explicit_softmax_qk_v_with_the_ego_as_query_and_key():
    """Leurent & Mercat's ego-attention as its formula reads, per head h of width d = E / h:
    softmax(q_h [k_ego; K_h]^T / sqrt(d)) [v_ego; V_h] over the ego and the present vehicles,
    then (W_o concat_h + ego embedding) / 2 into the heads."""
    torch.manual_seed(0)
    model = EgoAttention(N_ACTIONS)
    ego, others, mask = make_batch(B=6, M=7)
    E, h = model.config.embed_dim, model.config.n_heads
    d = E // h
    B, M = others.shape[:2]
    with torch.no_grad():
        ego_emb = model.ego_encoder(ego)                                          # (B, E)
        everyone = torch.cat([ego_emb.unsqueeze(1), model.others_encoder(others * mask.unsqueeze(-1))], 1)
        present = torch.cat([torch.ones(B, 1, dtype=torch.bool), mask], dim=1)     # (B, 1 + M)
        heads = []
        for head in range(h):
            rows = slice(head * d, (head + 1) * d)
            q = ego_emb @ model.query.weight[rows].T                              # (B, d)
            K, V = everyone @ model.key.weight[rows].T, everyone @ model.value.weight[rows].T  # (B, 1+M, d)
            scores = torch.einsum("bd,bmd->bm", q, K) / math.sqrt(d)               # (B, 1 + M)
            weights = scores.masked_fill(~present, float("-inf")).softmax(-1)
            heads.append(torch.einsum("bm,bmd->bd", weights, V))
        attended = (torch.cat(heads, dim=-1) @ model.combine.weight.T + ego_emb) / 2
        logits, value = model.policy_value(attended)
        logits_m, value_m = model(ego, others, mask)
        torch.testing.assert_close(logits_m, logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(value_m, value, rtol=1e-5, atol=1e-5)


def test_lffds_fourier_layer_is_sin_of_pi_times_an_affine_map():
    """Li et al.'s learned Fourier features: sin(pi (W x + b)), written out."""
    torch.manual_seed(0)
    fourier = LFFDS(N_ACTIONS).set_encoder.phi[0]
    x = torch.randn(5, 3, 6)
    with torch.no_grad():
        expected = torch.sin(math.pi * (x @ fourier.weight.T + fourier.bias))
        torch.testing.assert_close(fourier(x), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("folded", [True, False], ids=["folded", "plain"])
def test_perceiver_attention_matches_nn_multiheadattention_forward_and_gradients(folded):
    """Both computations (plain; folded: W_k into the queries, W_v after pooling) against the module's own forward."""
    torch.manual_seed(1)
    model = DecisionPerceiver(N_ACTIONS)
    cross = model.cross_attn
    cross.form = "folded" if folded else "plain"
    with torch.no_grad():
        cross.attn.in_proj_bias.normal_()
        cross.attn.out_proj.bias.normal_()
    B, M, D = 5, 9, model.config.latent_dim
    tokens = torch.randn(B, M, D, requires_grad=True)
    present = torch.rand(B, M) < 0.5
    present[:, 0] = True  # someone present everywhere: the empty case is a separate choice
    present[2] = True     # and one sample with everybody
    mine, mine_weights = cross(tokens, present, need_weights=True)
    queries = cross.latents.unsqueeze(0).expand(B, -1, -1)
    ref, ref_weights = cross.attn(queries, tokens, tokens, key_padding_mask=~present, need_weights=True)
    torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(mine_weights, ref_weights, rtol=1e-5, atol=1e-6)
    upstream = torch.randn_like(ref)
    params = [cross.latents, cross.attn.in_proj_weight, cross.attn.in_proj_bias, cross.attn.out_proj.weight,
              cross.attn.out_proj.bias]
    grads_mine = torch.autograd.grad((mine * upstream).sum(), [tokens] + params, allow_unused=True)
    grads_ref = torch.autograd.grad((ref * upstream).sum(), [tokens] + params)
    for name, g_mine, g_ref in zip(["tokens", "latents", "in_proj_weight", "in_proj_bias", "out_proj.weight",
                                    "out_proj.bias"], grads_mine, grads_ref):
        # b_k (in_proj_bias[D:2D]) cancels in the softmax: its true gradient is 0, as both give
        torch.testing.assert_close(g_mine, g_ref, rtol=1e-4, atol=1e-5, msg=name)
        if name == "in_proj_bias":
            assert g_ref[D:2 * D].abs().max() < 1e-5 and g_mine[D:2 * D].abs().max() < 1e-5
            if folded:  # the folded form never uses b_k: exactly 0
                assert g_mine[D:2 * D].abs().max() == 0


@pytest.mark.parametrize("M", [0, 1, 7])
def test_folded_attention_equals_the_plain_formula(M):
    """The fast path and softmax(QK^T/sqrt(d))V as written, on the whole network: outputs, weights and
    gradients, with a sample where nobody is present (M = 0 included)."""
    torch.manual_seed(2)
    folded = DecisionPerceiver(N_ACTIONS)
    with torch.no_grad():
        folded.cross_attn.attn.in_proj_bias.normal_()
        folded.cross_attn.attn.out_proj.bias.normal_()
    plain = copy.deepcopy(folded)
    plain.cross_attn.form = "plain"
    ego, others, mask = make_batch(B=6, M=M)
    outputs = []
    for model in (folded, plain):
        logits, value = model(ego, others, mask)
        (logits.square().sum() + value.sum()).backward()
        grads = {name: p.grad for name, p in model.named_parameters()}  # None where unused (M = 0: the encoder)
        outputs.append((logits.detach(), value.detach(), model.attention_weights(ego, others, mask).detach(), grads))
    for a, b in zip(outputs[0][:3], outputs[1][:3]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    for name, grad in outputs[0][3].items():
        if grad is None:
            assert outputs[1][3][name] is None, name
        else:  # in_proj_bias too: b_k's gradient is exactly 0 folded, float-rounding small plain
            torch.testing.assert_close(grad, outputs[1][3][name], rtol=1e-4, atol=1e-5, msg=name)


def test_initialisation_keeps_latents_and_fourier_layer():
    torch.manual_seed(0)
    lffds = LFFDS(N_ACTIONS)
    fourier = lffds.set_encoder.phi[0]
    W, b = fourier.weight.detach(), fourier.bias.detach()              # (128, 6), (128,)
    scale, in_features = lffds.config.fourier_scale, W.shape[1]
    assert abs(W.std().item() / (scale / in_features) - 1) < 0.1        # N(0, scale / in_features)
    assert abs(W.mean().item()) < 0.05
    assert (W.T @ W - 2 * torch.eye(in_features)).abs().max() > 1.0    # not orthogonal(gain sqrt 2)
    assert b.min() >= -1 and b.max() <= 1 and abs(b.std().item() - 1 / math.sqrt(3)) < 0.1  # U(-1, 1)
    next_linear = lffds.set_encoder.phi[1][0].weight.detach()          # (64, 128), orthogonal rows
    torch.testing.assert_close(next_linear @ next_linear.T, 2 * torch.eye(64), rtol=0, atol=1e-4)

    perceiver = DecisionPerceiver(N_ACTIONS)
    latents = perceiver.cross_attn.latents.detach()
    assert latents.min() >= 0 and latents.max() <= 1 and abs(latents.mean().item() - 0.5) < 0.05  # U[0, 1]
    policy_out = perceiver.policy_value.policy_out.weight.detach()            # (9, 128), gain 0.01
    torch.testing.assert_close(policy_out @ policy_out.T, 1e-4 * torch.eye(N_ACTIONS), rtol=0, atol=1e-8)
    value_out = perceiver.policy_value.value_out.weight.detach()              # (1, 128), gain 1
    assert abs(value_out.norm().item() - 1) < 1e-5
    Wq = perceiver.cross_attn.attn.in_proj_weight.detach()[:128]
    torch.testing.assert_close(Wq @ Wq.T, 2 * torch.eye(128), rtol=0, atol=1e-4)


def expected_parameter_count(name):
    """Counted from the architecture as documented (the baselines' public form, paper §III-A), independently of the code."""
    def linear(i, o, bias=True):
        return i * o + (o if bias else 0)

    def heads(i):
        return 2 * (linear(i, 128) + linear(128, 128)) + linear(128, N_ACTIONS) + linear(128, 1)

    F, N, D = 6, 4, 128
    if name == "decision_perceiver":
        encoder = linear(F, 128) + linear(128, D) + 2 * D                 # MLP + LayerNorm
        attention = N * D + 3 * linear(D, D) + linear(D, D)               # latents, W_q/k/v, W_o
        return encoder + attention + heads(N * D + F)
    if name in ("deepset", "lffds"):                                      # Fourier layer = same shapes as Linear(F, 128)
        phi = linear(F, 128) + linear(128, 64) + linear(64, 256)
        return phi + 2 * linear(256, 256) + linear(F, 64) + heads(256 + 64)
    if name == "ego_attention":
        encoders = 2 * (linear(F, 64) + linear(64, 64))
        return encoders + 4 * linear(64, 64, bias=False) + heads(64)
    raise KeyError(name)


def documented_parameter_counts():
    """{model key: count} from docs/usage.md's model table (rows like | `deepset` | ... | 274,314 | ...)."""
    text = (ROOT / "docs" / "usage.md").read_text()
    rows = re.findall(r"^\|\s*`(\w+)`\s*\|[^|\n]*\|\s*([\d,]+)\s*\|", text, re.M)
    counts = {key: int(n.replace(",", "")) for key, n in rows if key in MODELS}
    assert counts, "docs/usage.md holds no model table with parameter counts"
    return counts


def test_parameter_counts_match_architecture_and_the_docs():
    readme = documented_parameter_counts()
    for name in NAMES:
        n = sum(p.numel() for p in make_model(name).parameters())
        assert n == expected_parameter_count(name), name
        assert readme.get(name) == n, name


# ==================================================================================================
# ppo.py and train.py: PPO, the training command
# ==================================================================================================

# A tiny DecisionPerceiver: the plumbing is what these tests check, not the network's capacity.
TINY = {"n_latents": 2, "latent_dim": 16, "n_heads": 2, "hidden": 16}
TINY_FLAGS = ["--n-latents", "2", "--latent-dim", "16", "--n-heads", "2", "--hidden", "16"]


# ==================================================================================================
# ppo.py
# ==================================================================================================


def _brute_force_gae(rewards, values, next_values, terminations, episode_ends, gamma, lam):
    """A_t = sum_l (γλ)^l δ_{t+l}, summed until (and including) the step where the episode ends."""
    T, E = rewards.shape
    delta = rewards + gamma * next_values * (1 - terminations) - values
    advantages = np.zeros((T, E))
    for e in range(E):
        for t in range(T):
            total, weight = 0.0, 1.0
            for u in range(t, T):
                total += weight * delta[u, e]
                if episode_ends[u, e]:
                    break
                weight *= gamma * lam
            advantages[t, e] = total
    return advantages, advantages + values


def test_compute_gae_matches_brute_force_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, E = 7, 5
    rewards, values, next_values = (rng.normal(size=(T, E)) for _ in range(3))
    terminated = np.zeros((T, E), dtype=bool)
    truncated = np.zeros((T, E), dtype=bool)
    truncated[T - 1, 0] = True                           # truncation at the rollout's last step
    terminated[2, 1], truncated[3, 1] = True, True       # termination right before a truncation
    truncated[2, 2], terminated[3, 2] = True, True       # truncation right before a termination
    terminated[4, 3], truncated[4, 3] = True, True       # both at once: a termination (no bootstrap)
    terminated[0, 4], terminated[T - 1, 4] = True, True  # first and last step
    ends = terminated | truncated
    gamma, lam = 0.95, 0.9

    expected_adv, expected_ret = _brute_force_gae(rewards, values, next_values, terminated.astype(float),
                                                  ends, gamma, lam)
    as_t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    adv, ret = ppo.compute_gae(as_t(rewards), as_t(values), as_t(next_values), torch.from_numpy(terminated),
                               torch.from_numpy(ends), gamma, lam)
    np.testing.assert_allclose(adv.numpy(), expected_adv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), expected_ret, rtol=1e-12, atol=1e-12)
    # a truncated last step bootstraps from its next value; a terminated one does not
    assert adv[T - 1, 0] == pytest.approx(rewards[T - 1, 0] + gamma * next_values[T - 1, 0] - values[T - 1, 0])
    assert adv[T - 1, 4] == pytest.approx(rewards[T - 1, 4] - values[T - 1, 4])


def test_losses_by_hand():
    new, old = torch.log(torch.tensor([0.5, 0.2])), torch.log(torch.tensor([0.25, 0.4]))  # ratios 2, 0.5
    adv = torch.tensor([1.0, -1.0])
    loss, kl, clipfrac = ppo.policy_loss(new, old, adv, clip_coef=0.2)
    assert loss.item() == pytest.approx(-(1.2 * 1.0 + 0.8 * -1.0) / 2)  # min(ρA, clip(ρ)A) each
    assert clipfrac.item() == 1.0 and kl.item() > 0
    v, v_old, r = torch.tensor([2.0, 0.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    assert ppo.value_loss(v, v_old, r).item() == pytest.approx((4 + 1) / 2)
    # clipped: V_old + clip(1, ±0.5) = 1.5 -> (1.5)^2 = 2.25 < 4, so max keeps 4; second: 0 vs 1 -> 1
    assert ppo.value_loss(v, v_old, r, clip_coef=0.5).item() == pytest.approx((4 + 1) / 2)
    v2 = torch.tensor([-1.0, 0.0])  # clipped prediction 0.5 -> 0.25 < 1 ... max keeps 1
    assert ppo.value_loss(v2, v_old, r, clip_coef=0.5).item() == pytest.approx((1 + 1) / 2)
    logits = torch.zeros(3, 4)
    logprob, ent = ppo.logprobs_and_entropy(logits, torch.tensor([0, 1, 3]))
    assert torch.allclose(logprob, torch.full((3,), -np.log(4.0)))
    assert ppo.entropy(ent).item() == pytest.approx(np.log(4.0))


def test_gae_by_hand_uses_gamma_in_delta_and_gamma_lambda_in_the_recursion():
    # one env, three steps, no episode end: δ_t = r_t + γ V(s_{t+1}) − V(s_t), A_t = δ_t + γλ A_{t+1}
    rewards, values, next_values = (torch.tensor([[v] for v in row], dtype=torch.float64)
                                    for row in ([1.0, 0.0, 2.0], [0.5, 1.0, 0.0], [1.0, 0.0, 3.0]))
    no = torch.zeros((3, 1), dtype=torch.bool)
    adv, ret = ppo.compute_gae(rewards, values, next_values, no, no, gamma=0.9, gae_lambda=0.5)
    deltas = [1 + 0.9 * 1 - 0.5, 0 + 0.9 * 0 - 1.0, 2 + 0.9 * 3 - 0.0]  # 1.4, -1.0, 4.7
    a2 = deltas[2]
    a1 = deltas[1] + 0.45 * a2
    a0 = deltas[0] + 0.45 * a1
    assert adv[:, 0].tolist() == pytest.approx([a0, a1, a2], abs=1e-12)
    assert ret[:, 0].tolist() == pytest.approx([a0 + 0.5, a1 + 1.0, a2 + 0.0], abs=1e-12)
    # a truncation at step 1 bootstraps δ_1 from next_values[1] but stops the recursion; a termination
    # at step 1 drops the bootstrap as well
    truncated = torch.tensor([[False], [True], [False]])
    values_cut = values.clone()
    next_cut = next_values.clone()
    next_cut[1, 0] = 2.0  # V(final_obs)
    adv_trunc, _ = ppo.compute_gae(rewards, values_cut, next_cut, no, truncated, 0.9, 0.5)
    assert adv_trunc[1, 0].item() == pytest.approx(0 + 0.9 * 2.0 - 1.0)
    assert adv_trunc[0, 0].item() == pytest.approx(deltas[0] + 0.45 * (0.9 * 2.0 - 1.0))
    adv_term, _ = ppo.compute_gae(rewards, values_cut, next_cut, truncated, truncated, 0.9, 0.5)
    assert adv_term[1, 0].item() == pytest.approx(0 - 1.0)
    assert adv_term[2, 0].item() == pytest.approx(a2)


@pytest.mark.parametrize("ratio, advantage, expected, clipped", [
    (2.0, +1.0, 1.2, True),     # ρ above 1+ε with A > 0: the clipped term is the smaller
    (2.0, -1.0, -2.0, False),   # ρ above 1+ε with A < 0: the unclipped term is the smaller (pessimism)
    (0.5, +1.0, 0.5, False),    # ρ below 1−ε with A > 0: unclipped
    (0.5, -1.0, -0.8, True),    # ρ below 1−ε with A < 0: clipped
    (1.1, +1.0, 1.1, False),    # inside the clip range: ρA either way
    (1.1, -2.0, -2.2, False),
])
def test_clipped_surrogate_takes_the_min_on_each_branch_and_sign(ratio, advantage, expected, clipped):
    old = torch.log(torch.tensor([0.4], dtype=torch.float64))
    new = (old + math.log(ratio)).requires_grad_()
    loss, kl, clipfrac = ppo.policy_loss(new, old, torch.tensor([advantage], dtype=torch.float64), clip_coef=0.2)
    assert loss.item() == pytest.approx(-expected)
    assert kl.item() == pytest.approx((ratio - 1) - math.log(ratio))
    assert clipfrac.item() == (1.0 if abs(ratio - 1) > 0.2 else 0.0)
    loss.backward()
    # where the clipped term is the min, its gradient is 0; elsewhere d(−ρA)/d log π = −ρA
    assert new.grad.item() == pytest.approx(0.0 if clipped else -ratio * advantage)


def test_kl_estimate_and_clip_fraction_have_their_exact_values():
    old = torch.log(torch.tensor([0.25, 0.4, 0.5, 0.3], dtype=torch.float64))
    new = old + torch.log(torch.tensor([2.0, 0.5, 1.0, 1.15], dtype=torch.float64))  # ratios 2, 0.5, 1, 1.15
    _, kl, clipfrac = ppo.policy_loss(new, old, torch.ones(4, dtype=torch.float64), clip_coef=0.2)
    # (ρ − 1) − log ρ: 1 − ln 2, −0.5 + ln 2, 0, 0.15 − ln 1.15
    expected_kl = ((1 - math.log(2)) + (-0.5 + math.log(2)) + 0 + (0.15 - math.log(1.15))) / 4
    assert kl.item() == pytest.approx(expected_kl)
    assert ppo.policy_loss(new[:2], old[:2], torch.ones(2, dtype=torch.float64), 0.2)[1].item() == pytest.approx(0.25)
    assert clipfrac.item() == 0.5  # ratios 2 and 0.5 lie outside [0.8, 1.2]


def test_clipped_value_loss_takes_the_larger_error_where_the_clip_binds():
    v_old = torch.tensor([1.0, 0.0, 1.0, 0.0])
    v = torch.tensor([1.9, -1.0, 1.1, 2.0], requires_grad=True)
    returns = torch.tensor([3.0, -2.0, 0.0, 0.0])
    # per sample, V clipped to V_old ± 0.2: 1.2, -0.2, 1.1, 0.2
    unclipped = [(1.9 - 3) ** 2, (-1 + 2) ** 2, (1.1 - 0) ** 2, (2 - 0) ** 2]   # 1.21, 1, 1.21, 4
    clipped = [(1.2 - 3) ** 2, (-0.2 + 2) ** 2, (1.1 - 0) ** 2, (0.2 - 0) ** 2]  # 3.24, 3.24, 1.21, 0.04
    loss = ppo.value_loss(v, v_old, returns, clip_coef=0.2)
    assert loss.item() == pytest.approx(np.mean(np.maximum(unclipped, clipped)))
    assert ppo.value_loss(v, v_old, returns).item() == pytest.approx(np.mean(unclipped))
    loss.backward()
    # samples 0 and 1 take the clipped error, whose V is constant there: no gradient; 2 and 3: 2(V − R)/n
    assert v.grad.tolist() == pytest.approx([0.0, 0.0, 2 * 1.1 / 4, 2 * 2.0 / 4])


def test_entropy_and_log_probabilities_by_hand():
    logits = torch.tensor([[0.0, math.log(3.0)], [2.0, 2.0]])  # probabilities (1/4, 3/4) and (1/2, 1/2)
    logprob, per_sample = ppo.logprobs_and_entropy(logits, torch.tensor([1, 0]))
    assert logprob.tolist() == pytest.approx([math.log(0.75), math.log(0.5)])
    h0 = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    assert per_sample.tolist() == pytest.approx([h0, math.log(2.0)])
    assert ppo.entropy(per_sample).item() == pytest.approx((h0 + math.log(2.0)) / 2)


def test_explained_variance_by_hand():
    predicted, target = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 4.0])
    # Var(target − predicted) = Var(0, 0, 1) = 1/3, Var(target) = 7/3 (both with n − 1): 1 − 1/7
    assert ppo.explained_variance(predicted, target) == pytest.approx(6 / 7)
    assert ppo.explained_variance(target, target) == 1.0
    assert ppo.explained_variance(torch.zeros(3), target) == pytest.approx(0.0, abs=1e-7)
    assert math.isnan(ppo.explained_variance(predicted, torch.ones(3)))


def _reference_update(model, optimizer, batch, *, update_epochs, minibatch_size, clip_coef, clip_vloss, norm_adv,
                      ent_coef, vf_coef, max_grad_norm, target_kl=None, norm_adv_scope="minibatch"):
    """PPO's update written out a second way, from the paper's formulas (Spinning Up's form of the clip,
    gradient clipping by hand), for ppo.update to be checked against. Returns its per-minibatch stats."""
    n = len(batch["b_actions"])
    standardise = lambda a: (a - a.mean()) / (a.std() + 1e-8)  # noqa: E731
    all_advantages = standardise(batch["b_advantages"]) if norm_adv and norm_adv_scope == "batch" \
        else batch["b_advantages"]
    params = list(model.parameters())
    stats = []
    for _ in range(update_epochs):
        order = torch.randperm(n)
        for start in range(0, n, minibatch_size):
            idx = order[start:start + minibatch_size]
            logits, v = model(batch["b_ego"][idx], batch["b_others"][idx], batch["b_mask"][idx])
            log_p = torch.log_softmax(logits, -1)
            logprob = log_p[torch.arange(len(idx)), batch["b_actions"][idx]]
            ent = -(log_p.exp() * log_p).sum(-1).mean()
            a = all_advantages[idx]
            if norm_adv and norm_adv_scope == "minibatch":
                a = standardise(a)
            ratio = torch.exp(logprob - batch["b_logprobs"][idx])
            bound = torch.where(a >= 0, (1 + clip_coef) * a, (1 - clip_coef) * a)  # g(ε, A)
            surrogate = torch.where(ratio * a < bound, ratio * a, bound)
            err = (v - batch["b_returns"][idx]) ** 2
            if clip_vloss:
                v_old = batch["b_values"][idx]
                v_clip = torch.maximum(torch.minimum(v, v_old + clip_coef), v_old - clip_coef)
                err = torch.maximum(err, (v_clip - batch["b_returns"][idx]) ** 2)
            kl = (ratio - 1 - torch.log(ratio)).mean().item()
            if target_kl is not None and kl > target_kl:
                return stats, True
            loss = -surrogate.mean() + vf_coef * err.mean() - ent_coef * ent
            optimizer.zero_grad()
            loss.backward()
            norm = math.sqrt(sum(float((p.grad ** 2).sum()) for p in params))
            if norm > max_grad_norm:
                for p in params:
                    p.grad *= max_grad_norm / (norm + 1e-6)
            optimizer.step()
            stats.append({"policy_loss": -surrogate.mean().item(), "value_loss": err.mean().item(),
                          "entropy": ent.item(), "approx_kl": kl,
                          "clipfrac": ((ratio - 1).abs() > clip_coef).float().mean().item()})
    return stats, False


def _ppo_batch(model=None, n=48, seed=3):
    """A batch of MatchTask-shaped samples; b_logprobs the model's own (on-policy) when a model is given,
    else random ones (so that the clip binds from the first step)."""
    g = torch.Generator().manual_seed(seed)
    batch = {"b_ego": torch.randn(n, 6, generator=g), "b_others": torch.randn(n, MatchTask.M, 6, generator=g),
             "b_mask": (torch.rand(n, MatchTask.M, generator=g) > 0.3).float(),
             "b_actions": torch.randint(0, MatchTask.N_ACTIONS, (n,), generator=g),
             "b_logprobs": torch.log(0.05 + 0.9 * torch.rand(n, generator=g)),
             "b_values": torch.randn(n, generator=g), "b_returns": 2 * torch.randn(n, generator=g),
             "b_advantages": 1.0 + 2.0 * torch.randn(n, generator=g)}
    if model is not None:
        with torch.no_grad():
            logits, _ = model(batch["b_ego"], batch["b_others"], batch["b_mask"])
            batch["b_logprobs"] = torch.log_softmax(logits, -1)[torch.arange(n), batch["b_actions"]]
    return batch


PPO_BASE = dict(update_epochs=2, minibatch_size=16, clip_coef=0.2, clip_vloss=False, norm_adv=True, ent_coef=0.0,
                vf_coef=0.5, max_grad_norm=100.0)


def _both_updates(batch, **settings):
    """(weights, stats) of ppo.update and of _reference_update from the same network, optimizer and shuffles."""
    from perceiver import DecisionPerceiver

    results = []
    for update in (ppo.update, _reference_update):
        torch.manual_seed(0)
        model = DecisionPerceiver(MatchTask.N_ACTIONS, **TINY)
        optimizer = torch.optim.SGD(model.parameters(), lr=0.05)  # SGD: no Adam rescaling of tiny differences
        torch.manual_seed(1)
        stats = update(model, optimizer, batch, **{**PPO_BASE, **settings})
        results.append(([p.detach().clone() for p in model.parameters()], stats))
    return results


def _close(a, b):
    return all(torch.allclose(x, y, rtol=1e-4, atol=1e-6) for x, y in zip(a, b))


@pytest.mark.parametrize("change", [
    {}, {"ent_coef": 0.05}, {"vf_coef": 2.0}, {"max_grad_norm": 0.05}, {"clip_vloss": True},
    {"norm_adv": False}, {"norm_adv_scope": "batch"}, {"clip_coef": 0.05},
], ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()) or "base")
def test_update_equals_a_second_implementation_and_every_setting_takes_effect(change):
    batch = _ppo_batch()
    (weights, stats), (ref_weights, (ref_stats, _)) = _both_updates(batch, **change)
    assert _close(weights, ref_weights)
    assert stats["minibatch_steps"] == len(ref_stats) == 2 * 3 and not stats["stopped_early"]
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
        assert stats[key] == pytest.approx(np.mean([s[key] for s in ref_stats]), rel=1e-4, abs=1e-6), key
    assert stats["explained_variance"] == pytest.approx(ppo.explained_variance(batch["b_values"], batch["b_returns"]))
    if change:  # the setting changes the result: a code path that ignored it would equal the base run
        (base_weights, _), _ = _both_updates(batch)
        assert not _close(weights, base_weights)


def test_update_stops_at_the_first_minibatch_over_target_kl():
    from perceiver import DecisionPerceiver

    torch.manual_seed(0)
    batch = _ppo_batch(DecisionPerceiver(MatchTask.N_ACTIONS, **TINY))  # on-policy: KL 0 at the first step
    settings = dict(update_epochs=2, minibatch_size=8)  # 6 minibatches an epoch
    _, (_, (ref_stats, _)) = _both_updates(batch, **settings)
    kls = [s["approx_kl"] for s in ref_stats]
    assert kls[0] == pytest.approx(0.0, abs=1e-7) and max(kls[1:4]) > 0
    target = 0.999 * max(kls[1:4])
    stop_at = next(k for k, kl in enumerate(kls) if kl > target)  # the minibatch not stepped
    assert 1 <= stop_at <= 3  # with minibatches after it in the same epoch
    forwards = []
    original_forward = DecisionPerceiver.forward

    def counting_forward(self, *inputs):
        forwards.append(1)
        return original_forward(self, *inputs)

    DecisionPerceiver.forward = counting_forward
    try:
        (weights, stats), (ref_weights, (stepped, stopped)) = _both_updates(batch, target_kl=target, **settings)
    finally:
        DecisionPerceiver.forward = original_forward
    assert stopped and len(stepped) == stop_at
    assert stats["stopped_early"] and stats["minibatch_steps"] == stop_at
    assert _close(weights, ref_weights)
    # the whole update stops there: stop_at + 1 forward passes each, not one more minibatch after it
    assert len(forwards) == 2 * (stop_at + 1)
    assert stats["approx_kl"] == pytest.approx(np.mean(kls[:stop_at]), abs=1e-7)  # the stepped minibatches only


class MatchTask(gym.Env):
    """The project's Dict observation; ego[:3] one-hot shows the rewarded action (reward 1), any other
    action ends the episode (terminated). 10 steps at most (then truncated): optimum 10, chance ~0.5."""

    N_ACTIONS, M, HORIZON = 3, 4, 10

    def __init__(self):
        m = self.M
        self.observation_space = gym.spaces.Dict({
            "ego": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
            "others": gym.spaces.Box(-np.inf, np.inf, (m, 6), np.float32),
            "mask": gym.spaces.Box(0.0, 1.0, (m,), np.float32),
        })
        self.action_space = gym.spaces.Discrete(self.N_ACTIONS)

    def _obs(self):
        ego = np.zeros(6, np.float32)
        ego[self.target] = 1.0
        ego[5] = self.t / self.HORIZON  # the step counter, so values differ along an episode
        n = int(self.np_random.integers(0, self.M + 1))
        others = np.zeros((self.M, 6), np.float32)
        others[:n] = self.np_random.normal(size=(n, 6))
        mask = (np.arange(self.M) < n).astype(np.float32)
        return {"ego": ego, "others": others, "mask": mask}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.target = int(self.np_random.integers(self.N_ACTIONS))
        return self._obs(), {}

    def step(self, action):
        correct = int(action) == self.target
        self.t += 1
        self.target = int(self.np_random.integers(self.N_ACTIONS))
        terminated = not correct
        truncated = self.t >= self.HORIZON and not terminated
        return self._obs(), float(correct), terminated, truncated, {"early_termination": terminated}


def _match_vec_env(n_envs, seed):
    vec = gym.vector.SyncVectorEnv([MatchTask for _ in range(n_envs)],
                                   autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = vec.reset(seed=seed)
    return vec, obs


def _greedy_return(model, episodes=20, seed=123):
    env, returns = MatchTask(), []
    env.reset(seed=seed)
    for _ in range(episodes):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                logits, _ = model(*(torch.as_tensor(obs[k])[None] for k in ppo.OBS_KEYS))
            obs, reward, terminated, truncated, _ = env.step(int(logits.argmax()))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def _updated_weights(batch, **settings):
    """The tiny DecisionPerceiver's weights after one ppo.update on `batch` (same init, same shuffles)."""
    from perceiver import DecisionPerceiver

    torch.manual_seed(0)
    model = DecisionPerceiver(MatchTask.N_ACTIONS, **TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    torch.manual_seed(1)
    ppo.update(model, optimizer, batch, update_epochs=2, clip_coef=0.2, clip_vloss=False, ent_coef=0.0,
               vf_coef=0.5, max_grad_norm=10.0, **settings)
    return [p.detach().clone() for p in model.parameters()]


def test_advantages_are_normalised_per_minibatch_or_once_per_batch():
    n, generator = 24, torch.Generator().manual_seed(3)
    batch = {"b_ego": torch.randn(n, 6, generator=generator),  # MatchTask's observation shapes
             "b_others": torch.randn(n, MatchTask.M, 6, generator=generator),
             "b_mask": (torch.rand(n, MatchTask.M, generator=generator) > 0.3).float(),
             "b_actions": torch.randint(0, MatchTask.N_ACTIONS, (n,), generator=generator),
             "b_logprobs": torch.full((n,), -np.log(3.0)), "b_values": torch.randn(n, generator=generator),
             "b_returns": torch.randn(n, generator=generator),
             "b_advantages": 2.0 + 3.0 * torch.randn(n, generator=generator)}  # far from zero mean
    advantages = batch["b_advantages"]
    by_hand = {**batch, "b_advantages": (advantages - advantages.mean()) / (advantages.std() + 1e-8)}
    reference = _updated_weights(by_hand, minibatch_size=8, norm_adv=False)
    per_batch = _updated_weights(batch, minibatch_size=8, norm_adv=True, norm_adv_scope="batch")
    per_minibatch = _updated_weights(batch, minibatch_size=8, norm_adv=True)  # the default scope
    assert all(torch.equal(a, b) for a, b in zip(per_batch, reference))
    assert not all(torch.allclose(a, b) for a, b in zip(per_minibatch, reference))
    # one minibatch holding the whole batch: the two scopes are the same normalisation (up to the
    # order of summation: the minibatch's mean and std are summed in the shuffled order)
    whole = [_updated_weights(batch, minibatch_size=n, norm_adv=True, norm_adv_scope=scope)
             for scope in ppo.NORM_ADV_SCOPES]
    assert all(torch.allclose(a, b, rtol=0, atol=1e-5) for a, b in zip(*whole))
    assert torch.equal(batch["b_advantages"], advantages)  # the caller's batch is left as it was
    # a last minibatch of one sample (25 = 3 * 8 + 1) keeps its advantage as it is (Stable-Baselines3's
    # rule) rather than 0/0 = NaN, which would stop the update with NonFiniteError
    assert torch.equal(ppo.normalise(torch.tensor([3.0])), torch.tensor([3.0]))
    _updated_weights({k: torch.cat([v, v[:1]]) for k, v in batch.items()}, minibatch_size=8, norm_adv=True)
    with pytest.raises(ValueError, match="norm_adv_scope must be one of \\('minibatch', 'batch'\\), got 'epoch'"):
        _updated_weights(batch, minibatch_size=8, norm_adv=True, norm_adv_scope="epoch")


def test_ppo_learns_a_task_shown_in_the_ego_features():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    from perceiver import DecisionPerceiver

    model = DecisionPerceiver(MatchTask.N_ACTIONS, **TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3, eps=1e-5)
    vec, obs = _match_vec_env(4, seed=0)
    buffer = ppo.RolloutBuffer(32, 4, vec.single_observation_space)
    tracker = ppo.EpisodeTracker(4)
    returns = []
    for update in range(30):  # 30 x 128 = 3840 steps
        obs, episodes = ppo.collect_rollout(vec, model, buffer, obs, tracker)
        adv, ret = ppo.compute_gae(buffer.rewards, buffer.values, buffer.next_values, buffer.terminations,
                                   buffer.episode_ends, 0.95, 0.95)
        stats = ppo.update(model, optimizer, buffer.flatten(adv, ret), update_epochs=10, minibatch_size=32,
                           clip_coef=0.2, clip_vloss=False, norm_adv=True, ent_coef=0.0, vf_coef=0.5,
                           max_grad_norm=0.5)
        returns += [e["return"] for e in episodes]
        assert np.isfinite(stats["policy_loss"]) and stats["minibatch_steps"] == 40
    # chance: 1/3 + 1/9 + ... = 0.5; optimum 10
    assert np.mean(returns[:20]) < 2.0
    assert np.mean(returns[-20:]) > 5.0  # sampled actions, still exploring
    assert _greedy_return(model) >= 7.0  # seeds 0-5 give 7.45-10 after these 30 updates; chance is 0.5


def test_episode_tracker_sums_each_episode_and_starts_the_next_from_zero():
    """Returns and lengths per env, reset where an episode ends; early_termination and crashed from the
    final info where the env reported them (its `_key` mask), else terminated and False."""
    tracker = ppo.EpisodeTracker(2)
    no = np.array([False, False])
    assert tracker.step(np.array([1.0, 2.0]), no, no, {}) == []
    final_info = {"early_termination": np.array([True, False]), "_early_termination": np.array([True, False]),
                  "crashed": np.array([True, False]), "_crashed": np.array([True, False])}
    ended = tracker.step(np.array([0.5, 3.0]), np.array([True, False]), no, {"final_info": final_info})
    assert ended == [{"return": 1.5, "length": 2, "early_termination": True, "crashed": True}]
    ended = tracker.step(np.array([4.0, 1.0]), np.array([True, False]), np.array([False, True]), {})
    assert ended == [{"return": 4.0, "length": 1, "early_termination": True, "crashed": False},
                     {"return": 6.0, "length": 3, "early_termination": False, "crashed": False}]
    assert tracker.returns.tolist() == [0.0, 0.0] and tracker.lengths.tolist() == [0, 0]


class _StepValue(torch.nn.Module):
    """V(s) = 100 * ego[5] + 1 (ego[5] the task's step counter: 1 after the last step, 0 on a reset, so no
    two of the values compared below coincide); right 91% of the time, so episodes end both ways."""

    def forward(self, ego, others, mask):
        return 3 * ego[:, :MatchTask.N_ACTIONS], 100 * ego[:, 5] + 1


def test_rollout_bootstraps_truncation_from_final_obs_and_not_terminations():
    vec, obs = _match_vec_env(3, seed=1)
    buffer = ppo.RolloutBuffer(40, 3, vec.single_observation_space)
    ppo.collect_rollout(vec, _StepValue(), buffer, obs, ppo.EpisodeTracker(3))
    ends, terms = buffer.episode_ends.bool(), buffer.terminations.bool()
    truncs = ends & ~terms
    assert truncs.any() and terms.any()
    # at a truncation the final observation is step 10 of 10 -> V = 101, the reset one would give 1
    assert torch.all(buffer.next_values[truncs] == 101.0)
    # at a termination next_values holds the next episode's first value (the reset observation's 1), and
    # compute_gae's (1 - term_t) is what drops it: zeroing it first changes no advantage
    assert torch.all(buffer.next_values[terms] == 1.0)
    going_on = ~ends[:-1]
    assert torch.equal(buffer.next_values[:-1][going_on], buffer.values[1:][going_on])
    gae = [ppo.compute_gae(buffer.rewards, buffer.values, next_values, buffer.terminations, buffer.episode_ends,
                           gamma=0.9, gae_lambda=0.8)[0]
           for next_values in (buffer.next_values, torch.where(terms, 0.0, buffer.next_values))]
    assert torch.equal(*gae)


class _ObsDeterminedPolicy(torch.nn.Module):
    """Acts on the one-hot target, but wrongly where others[0, 0] > 1 (so episodes end both ways); the
    logits are so large that sampling is certain, so two rollouts that draw from the RNG one after the
    other act alike."""

    def forward(self, ego, others, mask):
        target = ego[:, :MatchTask.N_ACTIONS]
        wrong = (others[:, 0, 0] > 1.0).unsqueeze(-1)
        logits = 200 * torch.where(wrong, target.roll(1, dims=-1), target)
        return logits, 100 * ego[:, 5] + others[:, :, 0].sum(-1)


def _match_async_vec_env(n_envs, seed):
    vec = gym.vector.AsyncVectorEnv([MatchTask for _ in range(n_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = vec.reset(seed=seed)
    return vec, obs


def test_rollout_in_worker_processes_equals_the_rollout_in_this_process():
    """The same 4 envs, stepped in worker processes or in this process, fill the buffer identically."""
    policy = _ObsDeterminedPolicy()
    single, obs_single = _match_vec_env(4, seed=5)
    workers, obs_workers = _match_async_vec_env(4, seed=5)
    try:
        buffers = [ppo.RolloutBuffer(12, 4, single.single_observation_space) for _ in range(2)]
        trackers = [ppo.EpisodeTracker(4) for _ in range(2)]
        for _ in range(3):  # episodes run across rollouts
            obs_single, episodes_single = ppo.collect_rollout(single, policy, buffers[0], obs_single, trackers[0])
            obs_workers, episodes_workers = ppo.collect_rollout(workers, policy, buffers[1], obs_workers, trackers[1])
            for name in ("actions", "logprobs", "rewards", "values", "next_values", "terminations", "episode_ends"):
                assert torch.equal(getattr(buffers[0], name), getattr(buffers[1], name)), name
            for k in ppo.OBS_KEYS:
                assert torch.equal(buffers[0].obs[k], buffers[1].obs[k])
                assert np.array_equal(obs_single[k], obs_workers[k])
            key = lambda e: (e["length"], e["return"], e["early_termination"])
            assert sorted(episodes_single, key=key) == sorted(episodes_workers, key=key)
        assert buffers[0].terminations.any() and (buffers[0].episode_ends > buffers[0].terminations).any()
        assert np.array_equal(trackers[0].returns, trackers[1].returns)
    finally:
        for vec in (single, workers):
            vec.close()


# ==================================================================================================
# train.py
# ==================================================================================================


def _args(tmp_path, **overrides):
    settings = dict(env="highway-fast", n_envs=2, num_steps=16, total_timesteps=64, eval_every=32,
                    eval_episodes=0, async_envs=False, progress=False, torch_threads=1,
                    minibatch_size=16, update_epochs=2, run_dir=str(tmp_path / "run"), **TINY)
    settings.update(overrides)
    return train.Args(**settings)


def _usage_error(capsys, *argv) -> bool:
    """train.main(argv) exits with argparse's usage error (status 2), i.e. a message and no traceback."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        train.main(list(argv))
    return exit_info.value.code == 2


def _run_script(script, *argv, timeout=240):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, script, *map(str, argv)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=env)


def _run_cli(*argv, timeout=240):
    return _run_script("train.py", *argv, timeout=timeout)


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (name)": state, ppid, ...
        except OSError:
            continue
        if int(fields[1]) == pid:
            children.append(int(stat.parent.name))
    return children


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_and_signal(script: str, argv: list, ready, signum, timeout=240):
    """Start `python script argv`, wait until ready(process) holds, send `signum`; returns
    (exit code, stderr, the process's children when the signal was sent)."""
    # SIGINT handled by default in the child, as in a terminal: pytest started as a background job
    # (`pytest &` from a script) inherits SIGINT ignored, and train.py leaves an ignored SIGINT ignored
    process = subprocess.Popen([sys.executable, script, *argv], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + timeout
        while not ready(process):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, f"{script} never got ready"
            time.sleep(0.2)
        children = _children(process.pid)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=timeout)
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode, stderr, children


def test_paper_defaults():
    args = train.Args(env="roundabout")
    assert (args.model, args.actions, args.n_envs, args.num_steps, args.minibatch_size, args.update_epochs) == \
        ("decision_perceiver", "nine", 24, 64, 128, 10)
    assert (args.gamma, args.gae_lambda, args.vf_coef, args.ent_coef, args.clip_coef) == (0.95, 0.95, 0.25, 0.0, 0.2)
    assert (args.learning_rate, args.max_grad_norm, args.eval_every, args.eval_episodes) == (3e-4, 0.5, 100_000, 200)
    args_r, _ = train.prepare(train.Args(env="roundabout", run_dir="unused"))
    args_h, _ = train.prepare(train.Args(env="highway", run_dir="unused"))
    assert (args_r.total_timesteps, args_h.total_timesteps) == (3_000_000, 1_000_000)
    flags = train.build_parser().format_help()
    for name in ("--env", "--model", "--actions", "--max-vehicles", "--n-envs", "--num-steps", "--total-timesteps",
                 "--eval-every", "--eval-episodes", "--seed", "--run-dir", "--device", "--resume", "--learning-rate",
                 "--anneal-lr", "--gamma", "--gae-lambda", "--minibatch-size", "--update-epochs", "--norm-adv",
                 "--clip-coef", "--clip-vloss", "--ent-coef", "--vf-coef", "--max-grad-norm", "--target-kl",
                 "--n-latents", "--checkpoint-minutes"):
        assert name in flags


def test_presets_change_exactly_the_settings_they_list_and_given_flags_win():
    paper_args, _ = train.prepare(train.Args(env="roundabout", run_dir="unused"))
    assert train.PRESETS["paper"] == {} and set(train.PRESETS) == set(train.PRESET_HELP)
    for name, changes in train.PRESETS.items():
        args, _ = train.prepare(train.Args(env="roundabout", preset=name, run_dir="unused"))
        differs = {k: v for k, v in dataclasses.asdict(args).items() if dataclasses.asdict(paper_args)[k] != v and k != "preset"}
        assert differs == changes, name
        assert args.preset == name and name in train.build_parser().format_help()
        for setting in changes:  # never the task: reward, episode length and observation are env_config's
            assert setting in train.PAPER_SETTINGS and setting not in ("env", "env_config", "max_vehicles")
    args, _ = train.prepare(train.Args(env="roundabout", preset="short-horizon", gamma=0.9, run_dir="unused"))
    assert args.gamma == 0.9  # a flag with another value than the paper's wins over the preset
    args, _ = train.prepare(train.Args(env="roundabout", preset="short-horizon", run_dir="unused"))
    assert args.gamma == 0.8
    # the paper's position scale is None (envs.py's 100 100), so a given 100 100 is told apart and wins
    args, _ = train.prepare(train.Args(env="highway", preset="highway", position_scale=(100.0, 100.0), run_dir="unused"))
    assert tuple(args.position_scale) == (100.0, 100.0) and args.gamma == 0.9 and args.anneal_lr


def test_position_scale_reaches_the_training_evaluation_and_test_envs(tmp_path, monkeypatch):
    """--position-scale is saved with the run, so evaluate.py rebuilds the same observation without flags."""
    scales, real_make_env = [], envs.make_env
    monkeypatch.setattr(envs, "make_env",
                        lambda *a, **k: scales.append(k.get("position_scale")) or real_make_env(*a, **k))
    run_dir = train.train(_args(tmp_path, position_scale=[100.0, 10.0], eval_episodes=1))
    assert json.loads((Path(run_dir) / "args.json").read_text())["position_scale"] == [100.0, 10.0]
    run = evaluate.load_run(run_dir)
    evaluate.run_test_episodes(run, episodes=1, n_envs=1, progress=False)
    # 2 training envs, 1 for each of the 2 evaluations (steps 32 and 64), 1 for the test
    assert len(scales) == 2 + 2 + 1 and all(scale == [100.0, 10.0] for scale in scales), scales
    rebuilt = real_make_env(run.scenario, **run.env_kwargs())
    assert list(rebuilt.unwrapped.observation_type.others_scale[:2]) == [100.0, 10.0]
    rebuilt.close()


def test_the_roundabout_is_the_papers_20_second_episode_and_the_others_keep_highway_envs():
    """The paper's roundabout returns (about 18 at about 10 m/s) need about 20 steps of reward <= 1; the
    other scenarios' returns match highway-env's own durations, which must stay exactly those."""
    from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv
    stock = {"highway": HighwayEnv, "highway-fast": HighwayEnvFast, "intersection": IntersectionEnv,
             "roundabout": RoundaboutEnv}
    assert envs.DURATION["roundabout"] == 20
    # highway-env 1.12.1's own lengths (the roundabout's 11 s is what the paper's returns rule out)
    assert envs.HIGHWAY_ENV_DURATION == {"highway": 40, "highway-fast": 30, "intersection": 13, "roundabout": 11}
    for name, cls in stock.items():
        assert envs.SCENARIO_CLASSES[name].default_config()["duration"] == envs.DURATION[name], name
        if name != "roundabout":
            assert envs.DURATION[name] == envs.HIGHWAY_ENV_DURATION[name], name
    # an episode that nothing ends early is truncated after exactly 20 policy steps
    env = envs.make_env("roundabout", seed=3)
    env.reset(seed=3)
    stop = envs.NINE_ACTIONS.index("SLOWER_LARGE")  # waits before the entrance: nothing reaches it
    for step in range(1, 30):
        _, _, terminated, truncated, _ = env.step(stop)
        if terminated or truncated:
            break
    assert (step, terminated, truncated) == (20, False, True)
    env.close()
    # train.py records the episode length it resolved; --duration and --env-config's "duration" agree or fail
    resolved = train.prepare(train.Args(env="roundabout", run_dir="unused"))[0]
    assert resolved.duration == 20 and train.prepare(train.Args(env="highway", run_dir="unused"))[0].duration == 40
    stock_roundabout = train.prepare(train.Args(env="roundabout", env_config={"duration": 11}, run_dir="unused"))[0]
    assert stock_roundabout.duration == 11
    assert checkpoint.env_kwargs_from_args(dataclasses.asdict(stock_roundabout))["config"] == {"duration": 11,
                                                                                       "accelerate": True}
    with pytest.raises(train.UsageError, match=r'--duration 11 and --env-config\'s "duration": 20 are the same'):
        train.prepare(train.Args(env="roundabout", duration=11, env_config={"duration": 20}, run_dir="unused"))
    with pytest.raises(train.UsageError, match=r"--duration must be a positive integer \(policy steps\), got 0"):
        train.prepare(train.Args(env="roundabout", duration=0, run_dir="unused"))


def test_weights_saved_under_the_old_name_of_the_policy_value_mlps_still_load():
    """Files written before the policy/value MLPs were named `policy_value` call them `heads`; they load
    into today's networks weight for weight (the committed highway policy is one)."""
    path = REPO / "policies/highway/policy.pt"
    raw = torch.load(path, weights_only=True)["model"]
    assert any(k.startswith("heads.") for k in raw) and not any(k.startswith("policy_value.") for k in raw)
    model, _ = checkpoint.load_policy(path)
    for key, tensor in raw.items():
        assert torch.equal(model.state_dict()[key.replace("heads.", "policy_value.", 1)], tensor), key
    assert checkpoint.current_names({"policy_value.x": 1, "encoder.heads.y": 2}) == {"policy_value.x": 1,
                                                                                     "encoder.heads.y": 2}


def test_table_threes_decision_perceiver_runs_repeat_the_duration_studys_20_second_runs():
    """The duration was settled with `--env-config '{"duration": 20}'`; Table III's grid trains on today's
    default `--env roundabout`. Same seeds, same task: the committed tests agree episode for episode."""
    study = ROOT / "bench/results/roundabout_duration/d20/runs"
    table = ROOT / "bench/results/tables_20s/runs"
    compared = 0
    for seed in (0, 1, 2):
        name = f"roundabout__decision_perceiver__nine__mdefault__s{seed}"
        if not (table / name / "test.json").is_file():
            continue  # not run yet
        old, new = (json.loads((d / name / "args.json").read_text()) for d in (study, table))
        assert old["env_config"] == {"duration": 20} and old.get("duration") is None and new["duration"] == 20
        tests = [json.loads((d / name / "test.json").read_text())["per_episode"] for d in (study, table)]
        assert tests[0] == tests[1], seed
        compared += 1
    assert compared >= 1


def test_the_roundabouts_duration_is_the_one_its_committed_evaluations_choose():
    """bench/roundabout_duration.py's table from the committed eval.csv files (evaluation episodes only):
    the same as committed, the one docs/design.md shows, and its choice is envs.DURATION's."""
    summary = roundabout_duration.summarise()
    assert sorted(summary["durations"]) == [11, 17, 20, 23]
    assert all(row["episodes"] == 300 and row["last_steps"] == [101_376] * 3 for row in summary["durations"].values())
    assert summary["chosen"] == envs.DURATION["roundabout"] == 20
    committed = json.loads((roundabout_duration.RESULTS / "duration.json").read_text())
    assert committed == json.loads(json.dumps(summary))  # the file is what the script computes now
    assert roundabout_duration.markdown(summary).strip() in (REPO / "docs/design.md").read_text()
    # the pooling of rows of 50 episodes is the mean and std of all their episodes together
    first, second = np.array([1.0, 2.0, 3.0]), np.array([5.0, 7.0, 9.0])
    rows = [{"velocity_mean": e.mean(), "velocity_std": e.std(), "return_mean": 2 * e.mean(), "return_std": 2 * e.std(),
             "early_termination_rate": rate} for e, rate in ((first, 0.0), (second, 0.5))]
    both = np.concatenate([first, second])
    assert roundabout_duration.pooled(rows) == pytest.approx({
        "velocity_mean": both.mean(), "velocity_std": both.std(), "return_mean": 2 * both.mean(),
        "return_std": 2 * both.std(), "early_termination_pct": 25.0})


def test_a_run_from_before_the_duration_setting_resumes_and_evaluates_on_highway_envs_11_seconds(tmp_path,
                                                                                                 monkeypatch):
    """args.json and checkpoint.pt of runs trained before "duration" existed do not name it; they ran
    roundabout-v0's 11 s, and that is what a resume, an evaluation and a replay rebuild."""
    args = _args(tmp_path, env="roundabout", total_timesteps=32, eval_every=1_000_000)
    run_dir = Path(train.train(args))
    assert json.loads((run_dir / "args.json").read_text())["duration"] == 20
    for name in ("checkpoint.pt", "policy.pt"):  # make it an old run: no "duration" anywhere
        state = torch.load(run_dir / name, weights_only=True)
        del state["args"]["duration"]
        torch.save(state, run_dir / name)
    old_args = json.loads((run_dir / "args.json").read_text())
    del old_args["duration"]
    (run_dir / "args.json").write_text(json.dumps(old_args))
    configs, real_make_env = [], envs.make_env
    monkeypatch.setattr(envs, "make_env", lambda *a, **k: configs.append(k.get("config")) or real_make_env(*a, **k))
    train.train(dataclasses.replace(args, resume=str(run_dir), run_dir=None, total_timesteps=64))
    assert configs and all(config["duration"] == 11 for config in configs), configs
    assert json.loads((run_dir / "args.json").read_text())["duration"] == 11
    for with_model in (True, False):
        run = evaluate.load_run(run_dir, with_model=with_model)
        assert run.args["duration"] == 11 and run.env_kwargs()["config"]["duration"] == 11
    # the committed 11 s runs of the tables resolve so too
    committed = evaluate.load_run(REPO / "bench/results/tables/runs/roundabout__decision_perceiver__nine__mdefault__s0__paper",
                                  with_model=False)
    assert committed.args["duration"] == 11


def test_simulator_stock_is_stock_highway_env_and_trains_the_same_network_as_fast(tmp_path, monkeypatch):
    """--simulator stock builds every env with highway-env's own code (no fastsim road) and, the trajectories
    being the same, ends in the same weights as the default fast one; args.json records which ran."""
    accelerated, real_make_env = [], envs.make_env
    monkeypatch.setattr(envs, "make_env", lambda *a, **k: accelerated.append(k["config"]["accelerate"])
                        or real_make_env(*a, **k))
    weights = {}
    for simulator in ("fast", "stock"):
        accelerated.clear()
        run_dir = Path(train.train(_args(tmp_path / simulator, simulator=simulator, eval_episodes=1,
                                         run_dir=str(tmp_path / simulator))))
        assert json.loads((run_dir / "args.json").read_text())["simulator"] == simulator
        assert accelerated and set(accelerated) == {simulator == "fast"}, accelerated
        run = evaluate.load_run(run_dir)
        env = real_make_env(run.scenario, **run.env_kwargs())
        assert isinstance(env.unwrapped.road, fastsim.FastRoad) == (simulator == "fast")
        env.close()
        weights[simulator] = checkpoint.load_policy(run_dir / "policy.pt")[0].state_dict()
    for name, tensor in weights["fast"].items():
        assert torch.equal(tensor, weights["stock"][name]), name
    # the older spelling, env_config's "accelerate", resolves to the same setting; a contradiction fails
    assert train.prepare(train.Args(env="roundabout", env_config={"accelerate": False}, run_dir="x"))[0].simulator == "stock"
    with pytest.raises(train.UsageError, match=r'--simulator stock and --env-config\'s "accelerate": true contradict'):
        train.prepare(train.Args(env="roundabout", simulator="stock", env_config={"accelerate": True}, run_dir="x"))
    old = checkpoint.args_as_trained({"env": "highway", "model": "deepset", "env_config": {"accelerate": False}})
    assert old["simulator"] == "stock" and "attention" not in old


def test_attention_plain_and_simulator_stock_run_end_to_end_through_both_clis(tmp_path, capsys):
    """train.py --attention plain trains with eq. 4 as written and records it; evaluate.py plays a run with
    either form and either simulator; a run from before --attention resolves to the folded form it used."""
    run_dir = tmp_path / "plain"
    result = _run_cli("--env", "highway-fast", "--n-envs", "2", "--num-steps", "16", "--total-timesteps", "32",
                      "--eval-every", "32", "--eval-episodes", "1", "--minibatch-size", "16", "--update-epochs", "1",
                      "--attention", "plain", "--simulator", "stock", "--run-dir", str(run_dir), "--no-progress",
                      *TINY_FLAGS)
    assert result.returncode == 0, result.stderr
    recorded = json.loads((run_dir / "args.json").read_text())
    assert (recorded["attention"], recorded["simulator"]) == ("plain", "stock")
    model, _ = checkpoint.load_policy(run_dir / "policy.pt")
    assert model.cross_attn.form == "plain"
    tested = _run_script("evaluate.py", run_dir, "--episodes", "2", "--n-envs", "1", "--attention", "folded",
                         "--simulator", "fast")
    assert tested.returncode == 0, tested.stderr
    assert json.loads((run_dir / "test.json").read_text())["episodes"] == 2
    run = evaluate.load_run(run_dir)
    evaluate.play_with(run, simulator="fast", attention="folded")
    assert run.model.cross_attn.form == "folded" and run.env_kwargs()["config"]["accelerate"] is True
    evaluate.play_with(run, simulator="stock")
    assert run.env_kwargs()["config"]["accelerate"] is False and run.model.cross_attn.form == "folded"
    # before --attention existed every DecisionPerceiver ran folded; a model without the choice refuses it
    assert checkpoint.args_as_trained({"env": "highway", "model": "decision_perceiver"})["attention"] == "folded"
    assert checkpoint.model_from_args({"env": "highway", "model": "decision_perceiver"}).cross_attn.form == "folded"
    assert _usage_error(capsys, "--env", "highway", "--model", "deepset", "--attention", "plain")
    assert "--attention does not apply to deepset (only decision_perceiver has two forms)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown attention form 'fast'; choose one of: folded, plain"):
        DecisionPerceiver(N_ACTIONS, attention="fast")


def test_envs_imports_and_steps_without_numba():
    """numba only speeds fastsim up: with it hidden, `import envs` works and the fast road still steps
    (on its numpy frames), as a user without numba gets."""
    code = ("import sys; sys.modules['numba'] = None\n"
            "import envs, fastsim\n"
            "assert fastsim.kernels.numba is None\n"
            "env = envs.make_env('roundabout', seed=0)\n"
            "env.step(0); print('stepped', type(env.unwrapped.road).__name__)\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "stepped FastRoad"


def test_the_ego_copy_is_verified_against_the_methods_as_they_read():
    """envs.py's fingerprint is that of NineActionVehicle's act, follow_road and steering_control as they
    read now (the code the lockstep tests verify the copy against), so the copy runs by default."""
    now = fastsim.methods_fingerprint(envs.NineActionVehicle, ("act", "follow_road", "steering_control"))
    assert now == envs.VERIFIED_ACT_FINGERPRINT, (
        f"NineActionVehicle's methods changed: make envs._act_without_action match them, run the lockstep "
        f"tests (-k 'identical or lockstep'), then set VERIFIED_ACT_FINGERPRINT = {now!r}")
    assert envs.NineActionVehicle in fastsim.known._REGISTERED_ACTS


_EGO_AFTER_THREE_LEFT_FULL = """
import json, warnings
warnings.simplefilter("always")
import envs
out = {}
for accelerate in (True, False):
    env = envs.make_env("highway-fast", seed=0, accelerate=accelerate)
    env.reset(seed=0)
    path = []
    for _ in range(3):
        env.step(envs.NINE_ACTIONS.index("LEFT_FULL"))
        path.append([float(v) for v in (*env.unwrapped.vehicle.position, env.unwrapped.vehicle.heading)])
    out["fast" if accelerate else "stock"] = path
import fastsim
out["copy_registered"] = envs.NineActionVehicle in fastsim.known._REGISTERED_ACTS
print(json.dumps(out))
"""


def test_an_edited_steering_control_changes_the_default_run_exactly_as_stock_highway_env(tmp_path):
    """The student's case: in a scratch copy, steering_control edited to return 0.0. With fastsim on (the
    default) the ego must then drive exactly as stock highway-env drives it with the same edit, since the
    copy no longer matches the code it was verified against; unedited, both run the copy's path."""
    shutil.copy(REPO / "envs.py", tmp_path / "envs.py")
    # __pycache__ too: numba's cache of the kernels, which stays valid since copytree keeps the sources' times
    # (a fresh folder would compile them again, ~30 s)
    shutil.copytree(REPO / "fastsim", tmp_path / "fastsim")
    source = (tmp_path / "envs.py").read_text()
    head = "    def steering_control(self, target_lane_index) -> float:\n"
    assert source.count(head) == 1
    (tmp_path / "envs.py").write_text(source.replace(head, head + "        return 0.0\n"))
    runs = {}
    for where in (REPO, tmp_path):
        result = subprocess.run([sys.executable, "-W", "always", "-c", _EGO_AFTER_THREE_LEFT_FULL], cwd=where,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        runs[where] = (json.loads(result.stdout.strip().splitlines()[-1]), result.stderr)
    edited, edited_err = runs[tmp_path]
    assert edited["fast"] == edited["stock"] and not edited["copy_registered"]
    assert "NineActionVehicle's act, follow_road, steering_control are not the code its copy was verified" in edited_err
    assert edited["fast"][-1][1] == pytest.approx(8.0)  # no steering: the ego stays in its lane (y = 8 m)
    original, original_err = runs[REPO]
    assert original["fast"] == original["stock"] and original["copy_registered"] and "verified" not in original_err
    assert original["fast"][-1][1] < 4.0  # it did change lanes to the left


def test_help_is_grouped_with_examples_and_each_default_once():
    text = train.build_parser().format_help()
    headings = [line for line in text.splitlines() if line and not line.startswith(" ") and line.endswith(":")]
    assert headings[-6:] == ["task:", "network:", "PPO:", "evaluation:", "run control:", "examples:"], headings
    assert text.count("Stable-Baselines3") == 1 and "[gamma]" in text  # the bracket convention, said once
    examples = text.split("examples:")[1]
    commands = [line.strip() for line in examples.splitlines() if line.strip().startswith("python train.py")]
    assert len(commands) == 4 and "--resume" in examples
    for command in commands:  # every example is a valid command line (argparse exits on a bad one)
        train.build_parser().parse_args(shlex.split(command)[2:])
    assert {"short-horizon", "highway"} <= {shlex.split(c)[shlex.split(c).index("--preset") + 1]
                                            for c in commands if "--preset" in c}
    entries = re.split(r"\n  (?=--)", text)  # one entry per flag, its help wrapped over several lines
    assert all(entry.count("(default") <= 1 for entry in entries), [e for e in entries if e.count("(default") > 1]
    assert "(default: 5.0)" in text and "(default: 1e6; 3e6 on roundabout)" in " ".join(text.split())


def test_cli_smoke_run_writes_checkpoint_and_eval_csv(tmp_path):
    run_dir = tmp_path / "smoke"
    result = _run_cli("--env", "highway-fast", "--n-envs", "2", "--num-steps", "32", "--total-timesteps", "128",
                      "--eval-every", "128", "--eval-episodes", "2", "--run-dir", str(run_dir), "--no-progress",
                      "--minibatch-size", "32", "--update-epochs", "2", *TINY_FLAGS)
    assert result.returncode == 0, result.stderr
    saved = checkpoint.load_checkpoint(run_dir / "checkpoint.pt")
    assert saved["format"] == "decision-perceiver/1"
    assert (saved["global_step"], saved["update"]) == (128, 2)
    assert saved["args"]["env"] == "highway-fast" and saved["args"]["n_latents"] == 2
    assert set(saved["rng"]) == {"python", "numpy", "torch"}
    model = checkpoint.model_from_args(saved["args"])
    model.load_state_dict(saved["model"])
    rows = checkpoint.read_rows(run_dir / "eval.csv")
    assert list(rows[0]) == list(checkpoint.EVAL_FIELDS)
    assert [int(r["global_step"]) for r in rows] == [128] and int(rows[0]["episodes"]) == 2
    assert 0 < float(rows[0]["velocity_mean"]) < 40
    assert json.loads((run_dir / "args.json").read_text())["total_timesteps"] == 128
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    assert not list(run_dir.glob("*.tmp"))
    # policy.pt: the same network, rebuilt from the file alone, a small fraction of the checkpoint
    policy, info = checkpoint.load_policy(run_dir / "policy.pt")
    assert info["format"] == checkpoint.POLICY_FORMAT and info["global_step"] == 128
    assert info["args"] == saved["args"] and set(info) == {"format", "model", "args", "global_step"}
    for key, tensor in saved["model"].items():
        assert torch.equal(policy.state_dict()[key], tensor), key
    assert (run_dir / "policy.pt").stat().st_size < (run_dir / "checkpoint.pt").stat().st_size / 4


def test_checkpoints_follow_the_wall_clock_too(tmp_path, monkeypatch):
    """--checkpoint-minutes: a run whose first evaluation is far away still keeps checkpoints."""
    real_update, calls = ppo.update, {"n": 0}

    def update_failing_third(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise ppo.NonFiniteError("the PPO loss is nan")
        return real_update(*args, **kwargs)

    monkeypatch.setattr(ppo, "update", update_failing_third)
    args = _args(tmp_path, total_timesteps=320, eval_every=1_000_000, checkpoint_minutes=1e-9)
    with pytest.raises(train.TrainingError, match=r"last good checkpoint \(64 steps\)"):
        train.train(args)
    assert checkpoint.load_checkpoint(Path(args.run_dir) / "checkpoint.pt")["global_step"] == 64
    assert checkpoint.load_policy(Path(args.run_dir) / "policy.pt")[1]["global_step"] == 64


def test_run_interrupted_before_its_first_evaluation_resumes_exactly(tmp_path):
    """Ctrl-C long before the first evaluation (and the wall-clock checkpoint): a checkpoint at the next
    update boundary, one line naming the run directory, exit 130; --resume continues exactly."""
    run_dir = tmp_path / "interrupted"
    flags = ["--env", "highway-fast", "--n-envs", "2", "--num-steps", "16", "--minibatch-size", "16",
             "--update-epochs", "2", "--seed", "5", "--eval-every", "1e6", "--eval-episodes", "1",
             "--total-timesteps", "1e6", "--no-progress", *TINY_FLAGS]
    code, stderr, _ = _start_and_signal("train.py", [*flags, "--run-dir", str(run_dir)],
                                        lambda process: (run_dir / "args.json").exists(), signal.SIGINT)
    assert code == 130, stderr
    saved = checkpoint.load_checkpoint(run_dir / "checkpoint.pt")
    step = saved["global_step"]
    assert step >= 32 and step % 32 == 0 and not (run_dir / "eval.csv").exists()
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert f"stopped by SIGINT after {step:,} steps" in stderr and f"--resume {run_dir}" in stderr, stderr

    resumed = train.train(train.Args(resume=str(run_dir), total_timesteps=step + 32, progress=False))
    straight = train.train(_args(tmp_path / "straight", seed=5, total_timesteps=step + 32, eval_every=1_000_000,
                                 eval_episodes=1, async_envs=True, minibatch_size=16, update_epochs=2))
    a = checkpoint.load_checkpoint(Path(straight) / "checkpoint.pt")
    b = checkpoint.load_checkpoint(Path(resumed) / "checkpoint.pt")
    assert a["global_step"] == b["global_step"] == step + 32
    for key, tensor in a["model"].items():
        assert torch.equal(tensor, b["model"][key]), key
    assert [int(r["global_step"]) for r in checkpoint.read_rows(run_dir / "eval.csv")] == [step + 32]


def test_sigterm_leaves_one_line_a_checkpoint_and_no_worker(tmp_path):
    """kill, Slurm's time limit, a cancelled task: like Ctrl-C, exit code 143, every worker gone."""
    run_dir = tmp_path / "terminated"
    flags = ["--env", "highway-fast", "--n-envs", "3", "--num-steps", "16", "--minibatch-size", "16",
             "--update-epochs", "1", "--total-timesteps", "1e6", "--no-progress", *TINY_FLAGS]
    code, stderr, workers = _start_and_signal("train.py", [*flags, "--run-dir", str(run_dir)],
                                              lambda process: (run_dir / "args.json").exists(), signal.SIGTERM)
    assert code == 143, stderr
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    assert "stopped by SIGTERM" in stderr and str(run_dir) in stderr, stderr
    assert checkpoint.load_checkpoint(run_dir / "checkpoint.pt")["global_step"] >= 48
    assert len(workers) >= 3
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in workers), "a worker process outlived train.py"


def test_the_seed_decides_the_initial_network(tmp_path, monkeypatch):
    """The seeding block seeds torch with --seed: runs of one seed start from the same weights, runs of
    two seeds from different ones (the env seeds alone would hide a fixed torch seed after an update)."""
    built = []  # the weights of every network built, as built; a run's last one is the one it trained
    build = baselines.build_model

    def recording(*args, **kwargs):
        model = build(*args, **kwargs)
        built.append({k: v.clone() for k, v in model.state_dict().items()})
        return model

    monkeypatch.setattr(baselines, "build_model", recording)

    def initial(n, seed):
        train.train(_args(tmp_path / f"run{n}", seed=seed, total_timesteps=32))
        return built[-1]
    first, same, other = (initial(n, seed) for n, seed in enumerate((0, 0, 1)))
    assert all(torch.equal(first[k], same[k]) for k in same)
    assert not all(torch.equal(first[k], other[k]) for k in other)


def test_training_is_the_same_in_this_process_and_in_any_number_of_env_workers(tmp_path):
    """3 envs stepped here, by 1 worker process or by 3: the same weights after 3 updates."""
    torch.set_num_threads(1)
    weights = []
    for n, envs_where in enumerate(({"async_envs": False}, {"async_envs": True, "env_workers": 1},
                                    {"async_envs": True, "env_workers": 3})):
        run = train.train(_args(tmp_path / str(n), n_envs=3, total_timesteps=144, seed=2, **envs_where))
        weights.append(checkpoint.load_checkpoint(Path(run) / "checkpoint.pt")["model"])
    for other in weights[1:]:
        assert all(torch.equal(weights[0][k], other[k]) for k in weights[0])


@pytest.mark.parametrize("async_envs", [False, True])  # True: worker processes
def test_resume_is_exact(tmp_path, async_envs):
    torch.set_num_threads(1)
    common = dict(total_timesteps=128, eval_every=64, eval_episodes=1, seed=3, async_envs=async_envs)
    straight = train.train(_args(tmp_path / "a", **common))
    half = train.train(_args(tmp_path / "b", **{**common, "total_timesteps": 64}))
    resumed = train.train(train.Args(resume=half, total_timesteps=128, progress=False))
    assert resumed == half
    a = checkpoint.load_checkpoint(Path(straight) / "checkpoint.pt")
    b = checkpoint.load_checkpoint(Path(resumed) / "checkpoint.pt")
    assert b["global_step"] == a["global_step"] == 128 and b["update"] == a["update"] == 4
    for key, tensor in a["model"].items():
        assert torch.equal(tensor, b["model"][key]), key
    for k in ("ego", "others", "mask"):
        assert torch.equal(a["next_obs"][k], b["next_obs"][k])
    # the same CSV, extended; its evaluations equal the straight run's
    rows = checkpoint.read_rows(Path(resumed) / "eval.csv")
    straight_rows = checkpoint.read_rows(Path(straight) / "eval.csv")
    assert [int(r["global_step"]) for r in rows] == [64, 128]
    for row, straight_row in zip(rows, straight_rows):
        assert {k: v for k, v in row.items() if k != "wall_time_s"} == \
            {k: v for k, v in straight_row.items() if k != "wall_time_s"}


def test_machine_json_records_each_session_and_a_resume_on_another_cpu_says_so(tmp_path, monkeypatch, capsys):
    """Bit-exactness holds on one kind of CPU only, so each session's machine is kept; a resume on
    another one prints a note naming both, and a resume from an earlier checkpoint forgets the
    sessions after it (their steps are trained again)."""
    run = Path(train.train(_args(tmp_path / "run", total_timesteps=32, num_steps=16)))
    here = checkpoint.machine_info()
    assert json.loads((run / "machine.json").read_text()) == [{"from_step": 0, **here}]
    assert "another machine" not in capsys.readouterr().err  # a fresh run: nothing to compare with

    train.train(train.Args(resume=str(run), total_timesteps=64, progress=False))
    assert [s["from_step"] for s in json.loads((run / "machine.json").read_text())] == [0, 32]
    assert "another machine" not in capsys.readouterr().err  # same machine: no note

    other_capability = "AVX2" if here["torch_cpu_capability"] == "AVX512" else "AVX512"
    other = {**here, "cpu": "Other CPU 9000", "torch_cpu_capability": other_capability}
    monkeypatch.setattr(checkpoint, "machine_info", lambda: dict(other))
    train.train(train.Args(resume=str(run), total_timesteps=96, progress=False))
    sessions = json.loads((run / "machine.json").read_text())
    assert [s["from_step"] for s in sessions] == [0, 32, 64] and sessions[-1] == {"from_step": 64, **other}
    err = capsys.readouterr().err
    assert (f"steps 32-64 of this run were trained on another machine (cpu {here['cpu']!r} -> 'Other CPU 9000'; "
            f"torch_cpu_capability {here['torch_cpu_capability']!r} -> {other_capability!r})") in err

    # a session starting at step 32 again (a resume from an older checkpoint) replaces those from 32 on
    assert "steps 0-32 of this run" in checkpoint.record_machine(run / "machine.json", 32)
    assert json.loads((run / "machine.json").read_text()) == [{"from_step": 0, **here}, {"from_step": 32, **other}]


def test_env_snapshot_is_compressed_and_old_uncompressed_checkpoints_still_resume_exactly(tmp_path):
    run = train.train(_args(tmp_path / "run", total_timesteps=32))
    path = Path(run) / "checkpoint.pt"
    saved = torch.load(path, weights_only=True)
    states = pickle.loads(lzma.decompress(saved.pop("env_snapshot")))
    saved["env_states"] = [pickle.dumps(state) for state in states]  # how checkpoints held them before
    assert sum(map(len, saved["env_states"])) > 3 * len(lzma.compress(pickle.dumps(states), preset=3))
    torch.save(saved, path)
    resumed = train.train(train.Args(resume=run, total_timesteps=64, progress=False))
    straight = train.train(_args(tmp_path / "straight", total_timesteps=64))
    a = checkpoint.load_checkpoint(Path(straight) / "checkpoint.pt")["model"]
    b = checkpoint.load_checkpoint(Path(resumed) / "checkpoint.pt")["model"]
    assert all(torch.equal(a[key], b[key]) for key in a)


def test_resume_with_a_different_env_or_model_is_a_clear_error(tmp_path, capsys):
    run = train.train(_args(tmp_path, total_timesteps=32, num_steps=16))
    for flags, message in ((["--env", "roundabout"], "--env roundabout does not match the run being resumed "
                                                     "(--env highway-fast)"),
                           (["--model", "decision_perceiver", "--model", "deepset"], "--model deepset does not match"),
                           (["--total-timesteps", "32"], "already has 32 steps")):
        assert _usage_error(capsys, "--resume", run, *flags) and message in capsys.readouterr().err
    with pytest.raises(train.UsageError, match="does not match"):
        train.train(train.Args(resume=run, model="deepset", total_timesteps=64))
    assert _usage_error(capsys, "--resume", str(tmp_path / "nothing-here"))
    assert f"--resume {tmp_path / 'nothing-here'}: no such run directory" in capsys.readouterr().err
    (tmp_path / "stopped").mkdir()  # train.py wrote its settings, then stopped before a checkpoint
    (tmp_path / "stopped" / "args.json").write_text("{}")
    assert _usage_error(capsys, "--resume", str(tmp_path / "stopped"))
    assert f"{tmp_path / 'stopped'}: the run stopped before its first checkpoint" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    assert _usage_error(capsys, "--resume", str(tmp_path / "other"))
    assert f"{tmp_path / 'other'}: not a run directory of train.py" in capsys.readouterr().err
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "junk" / "checkpoint.pt")
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a train.py checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "foreign.pt")


@pytest.mark.parametrize("argv, message", [
    (["--env", "motorway"], "invalid choice: 'motorway' (choose from 'highway', 'highway-fast', 'intersection', 'roundabout')"),
    (["--env", "roundabout", "--model", "mlp"], "invalid choice: 'mlp' (choose from 'deepset', 'lffds', "
                                                "'ego_attention', 'decision_perceiver')"),
    (["--env", "roundabout", "--actions", "seven"], "invalid choice: 'seven' (choose from 'nine', 'five')"),
    (["--env", "roundabout", "--total-timesteps", "0"], "--total-timesteps must be a positive integer"),
    (["--env", "roundabout", "--n-envs", "-2"], "--n-envs must be a positive integer"),
    (["--env", "roundabout", "--n-envs", "4", "--env-workers", "5"], "--env-workers must be from 1 to --n-envs (4), got 5"),
    (["--env", "roundabout", "--num-steps", "0"], "--num-steps must be a positive integer"),
    (["--env", "roundabout", "--eval-every", "0"], "--eval-every must be a positive integer"),
    (["--env", "roundabout", "--total-timesteps", "1.5"], "not an integer"),
    (["--env", "roundabout", "--model", "deepset", "--n-latents", "2"], "--n-latents does not apply to deepset"),
    (["--model", "deepset"], "--env is required"),
    (["--env", "roundabout", "--preset", "fast"],
     "invalid choice: 'fast' (choose from 'paper', 'short-horizon', 'highway')"),
    (["--env", "highway", "--preset", "highway", "--gamma", "0.95"],
     "--gamma 0.95 is the paper's value, which --preset highway changes to --gamma 0.9"),
    (["--env", "highway", "--preset", "highway", "--no-anneal-lr"],
     "--no-anneal-lr is the paper's value, which --preset highway changes to --anneal-lr"),
    # the preset's other setting, --position-scale, not given: the check goes on to the next mistake
    (["--env", "highway", "--preset", "highway", "--total-timesteps", "0"],
     "--total-timesteps must be a positive integer"),
    (["--env", "roundabout", "--preset", "short-horizon", "--gamma", "0.95"],
     "--gamma 0.95 is the paper's value, which --preset short-horizon changes to --gamma 0.8"),
    (["--env", "highway", "--position-scale", "100", "0"],
     "--position-scale must be two positive numbers X Y (metres), got [100.0, 0.0]"),
    (["--env", "highway", "--position-scale", "100"], "argument --position-scale: expected 2 arguments"),
    (["--env", "highway", "--norm-adv-scope", "epoch"],
     "invalid choice: 'epoch' (choose from 'minibatch', 'batch')"),
    (["--env", "highway", "--norm-adv-scope", "batch", "--no-norm-adv"],
     "--norm-adv-scope batch needs --norm-adv (it is off)"),
    (["--env", "highway", "--position-scale", "100", "10", "--env-config", '{"position_scale": [100, 10]}'],
     "--position-scale and --env-config's \"position_scale\" are the same setting: give one"),

    (["--env", "roundabout", "--gamma", "1.5"], "--gamma must be in [0, 1], got 1.5"),
    (["--env", "roundabout", "--gamma", "-0.1"], "--gamma must be in [0, 1], got -0.1"),
    (["--env", "roundabout", "--gae-lambda", "1.01"], "--gae-lambda must be in [0, 1], got 1.01"),
    (["--env", "roundabout", "--learning-rate", "0"], "--learning-rate must be positive, got 0.0"),
    (["--env", "roundabout", "--learning-rate", "nan"], "--learning-rate must be positive, got nan"),
    (["--env", "roundabout", "--learning-rate", "inf"], "--learning-rate must be positive, got inf"),
    (["--env", "roundabout", "--clip-coef", "-0.2"], "--clip-coef must be positive, got -0.2"),
    (["--env", "roundabout", "--max-grad-norm", "0"], "--max-grad-norm must be positive, got 0.0"),
    (["--env", "roundabout", "--ent-coef", "-0.01"], "--ent-coef must be >= 0, got -0.01"),
    (["--env", "roundabout", "--vf-coef", "nan"], "--vf-coef must be >= 0, got nan"),
    (["--env", "roundabout", "--target-kl", "0"], "--target-kl must be positive, got 0.0"),
    (["--env", "roundabout", "--minibatch-size", "0"], "--minibatch-size must be a positive integer, got 0"),
    (["--env", "roundabout", "--update-epochs", "0"], "--update-epochs must be a positive integer, got 0"),
    (["--env", "roundabout", "--torch-threads", "0"], "--torch-threads must be a positive integer, got 0"),
    (["--env", "roundabout", "--eval-envs", "0"], "--eval-envs must be a positive integer, got 0"),
    (["--env", "roundabout", "--max-vehicles", "0"], "--max-vehicles must be a positive integer, got 0"),
    (["--env", "roundabout", "--hidden", "-4"], "--hidden must be a positive integer, got -4"),
    (["--env", "roundabout", "--eval-episodes", "-1"], "--eval-episodes must be >= 0 (0: no evaluation), got -1"),
    (["--env", "roundabout", "--gamma", "high"], "not a number: 'high'"),
    (["--env", "roundabout", "--env-config", "[1, 2]"],
     "argument --env-config: must be a JSON object, e.g. '{\"vehicles_count\": 30}'"),
    (["--env", "roundabout", "--env-config", "{vehicles_count: 3}"], "argument --env-config: not valid JSON"),
    (["--env", "roundabout", "--latent-dim", "18", "--n-heads", "4"],
     "cannot build decision_perceiver with these sizes: latent_dim must be a multiple of n_heads, got 18 and 4"),
    (["--env", "roundabout", "--device", "tpu"], "--device tpu: "),
])
def test_bad_input_is_a_usage_error_without_traceback(argv, message, capsys):
    assert _usage_error(capsys, *argv, "--run-dir", "/nonexistent/never-created")
    err = capsys.readouterr().err
    assert message in err and err.startswith("train.py: error: "), err
    assert err.count("\n") == 1 and err.rstrip().endswith("(train.py --help lists every flag)"), err


def test_a_non_object_env_config_is_a_usage_error_from_args_too(tmp_path):
    with pytest.raises(train.UsageError, match=r"^--env-config must be a JSON object$"):
        train.train(_args(tmp_path, env_config=[("vehicles_count", 3)]))
    assert not (tmp_path / "run").exists()


def test_a_usage_error_prints_one_line_through_the_real_command_line():
    result = _run_cli("--env", "roundabout", "--total-timesteps", "-5")
    assert result.returncode == 2
    assert result.stderr == ("train.py: error: --total-timesteps must be a positive integer, got -5 "
                             "(train.py --help lists every flag)\n")


_REAL_UPDATE = ppo.update


def _record_updates(monkeypatch, signal_after=None, signals=1):
    """Wrap ppo.update as train.py calls it: record the learning rate each update gets, and after update
    number `signal_after` send this process SIGTERM `signals` times (the second one lands mid-update)."""
    learning_rates = []

    def recording(model, optimizer, batch, **settings):
        learning_rates.append(optimizer.param_groups[0]["lr"])
        if len(learning_rates) == signal_after and signals == 2:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)  # the second: KeyboardInterrupt here, mid-update
        stats = _REAL_UPDATE(model, optimizer, batch, **settings)
        if len(learning_rates) == signal_after and signals == 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return stats

    monkeypatch.setattr(ppo, "update", recording)
    return learning_rates


def _weights(run_dir) -> dict:
    return checkpoint.load_checkpoint(Path(run_dir) / "checkpoint.pt")["model"]


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


def test_training_env_i_starts_from_the_reset_of_seed_plus_i(tmp_path, monkeypatch):
    """The seeding block's contract: train.py's env i begins with the episode of reset(seed=args.seed + i)."""
    first_obs = []
    real_collect = ppo.collect_rollout

    def recording(envs_, model, buffer, next_obs, *rest, **kwargs):
        first_obs.append({k: v.copy() for k, v in next_obs.items()})
        return real_collect(envs_, model, buffer, next_obs, *rest, **kwargs)

    monkeypatch.setattr(ppo, "collect_rollout", recording)
    train.train(_args(tmp_path, env="roundabout", seed=3, total_timesteps=32, num_steps=16))
    for i in range(2):
        expected, _ = envs.make_env("roundabout").reset(seed=3 + i)
        for key in ppo.OBS_KEYS:
            assert np.array_equal(first_obs[0][key][i], expected[key]), (i, key)
    other, _ = envs.make_env("roundabout").reset(seed=0)
    assert not np.array_equal(first_obs[0]["others"][0], other["others"]), "the check needs seeds that differ"


def test_annealed_learning_rate_falls_linearly_per_update_and_continues_after_a_resume(tmp_path, monkeypatch):
    settings = dict(anneal_lr=True, learning_rate=1e-3, total_timesteps=128)  # 4 updates of 2 x 16 steps
    expected = [1e-3 * (1 - update / 4) for update in range(4)]  # 1e-3, 7.5e-4, 5e-4, 2.5e-4
    learning_rates = _record_updates(monkeypatch)
    straight = train.train(_args(tmp_path / "straight", **settings))
    assert learning_rates == pytest.approx(expected, rel=1e-12)

    before_stop = _record_updates(monkeypatch, signal_after=2)
    with pytest.raises(train.Interrupted, match="stopped by SIGTERM after 64 steps"):
        train.train(_args(tmp_path / "stopped", **settings))
    assert before_stop == pytest.approx(expected[:2], rel=1e-12)
    after_resume = _record_updates(monkeypatch)
    resumed = train.train(train.Args(resume=str(tmp_path / "stopped" / "run"), progress=False))
    assert after_resume == pytest.approx(expected[2:], rel=1e-12)  # the schedule of the 128-step budget
    assert _same_weights(_weights(straight), _weights(resumed))

    constant = _record_updates(monkeypatch)
    train.train(_args(tmp_path / "constant", **{**settings, "anneal_lr": False}))
    assert constant == [1e-3] * 4


def test_a_run_stopped_between_evaluations_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    settings = dict(total_timesteps=160, eval_every=64, eval_episodes=1, seed=4)  # evaluations at 64, 128, 160
    _record_updates(monkeypatch, signal_after=3)  # stopped at 96: after the first evaluation, before the second
    with pytest.raises(train.Interrupted, match="stopped by SIGTERM after 96 steps"):
        train.train(_args(tmp_path / "stopped", **settings))
    run_dir = tmp_path / "stopped" / "run"
    assert checkpoint.load_checkpoint(run_dir / "checkpoint.pt")["global_step"] == 96
    assert [int(r["global_step"]) for r in checkpoint.read_rows(run_dir / "eval.csv")] == [64]
    _record_updates(monkeypatch)
    resumed = train.train(train.Args(resume=str(run_dir), progress=False))
    straight = train.train(_args(tmp_path / "straight", **settings))
    assert _same_weights(_weights(straight), _weights(resumed))
    drop_time = lambda rows: [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]  # noqa: E731
    rows = checkpoint.read_rows(Path(resumed) / "eval.csv")
    assert [int(r["global_step"]) for r in rows] == [64, 128, 160]
    assert drop_time(rows) == drop_time(checkpoint.read_rows(Path(straight) / "eval.csv"))


def test_train_csv_logs_each_update_and_a_resume_continues_it_as_the_straight_run(tmp_path, monkeypatch):
    """train.csv (the training curve of the paper's Fig. 5): one row per update, with the mean return,
    length and early termination of the training episodes that update's rollout ended (empty when it
    ended none), and the update's losses and learning rate. A resume drops the rows written after its
    checkpoint and a row cut short, so the file ends as the uninterrupted run's."""
    settings = dict(total_timesteps=160, eval_every=64, eval_episodes=0, seed=4, anneal_lr=True)
    ended, losses = [], []
    real_collect, real_update = ppo.collect_rollout, ppo.update

    def collecting(*args, **kwargs):
        next_obs, episodes = real_collect(*args, **kwargs)
        ended.append(episodes)
        return next_obs, episodes

    def updating(*args, **kwargs):
        losses.append(real_update(*args, **kwargs))
        return losses[-1]

    monkeypatch.setattr(ppo, "collect_rollout", collecting)
    monkeypatch.setattr(ppo, "update", updating)
    straight = Path(train.train(_args(tmp_path / "straight", **settings)))
    rows = checkpoint.read_rows(straight / "train.csv")
    assert list(rows[0]) == list(checkpoint.TRAIN_FIELDS)
    assert [(int(r["global_step"]), int(r["update"])) for r in rows] == [(32 * i, i) for i in range(1, 6)]
    assert any(ended)
    for row, episodes, stats in zip(rows, ended, losses, strict=True):
        assert int(row["episodes"]) == len(episodes)
        if episodes:
            assert float(row["return_mean"]) == np.mean([e["return"] for e in episodes])
            assert float(row["length_mean"]) == np.mean([e["length"] for e in episodes])
            assert float(row["early_termination_rate"]) == np.mean([e["early_termination"] for e in episodes])
        else:
            assert row["return_mean"] == row["length_mean"] == row["early_termination_rate"] == ""
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
            assert float(row[key]) == stats[key], key
        assert float(row["learning_rate"]) == 3e-4 * (1 - (int(row["update"]) - 1) / 5)  # the lr of this update
    assert [float(r["wall_time_s"]) for r in rows] == sorted(float(r["wall_time_s"]) for r in rows)
    # an update whose rollout ended no episode (here every one did) leaves the episode columns empty
    (tmp_path / "quiet").mkdir()
    log = train.RunLog(tmp_path / "quiet", train.Args(total_timesteps=64, progress=False), 0, 32)
    log.update(32, 1, losses[0], [], 3e-4, 1.0)
    log.close()
    quiet = checkpoint.read_rows(tmp_path / "quiet" / "train.csv")
    assert quiet[0]["episodes"] == "0" and quiet[0]["return_mean"] == quiet[0]["early_termination_rate"] == ""

    monkeypatch.setattr(ppo, "collect_rollout", real_collect)
    _record_updates(monkeypatch, signal_after=3)  # stopped, with a checkpoint, at 96 steps
    with pytest.raises(train.Interrupted):
        train.train(_args(tmp_path / "stopped", **settings))
    run_dir = tmp_path / "stopped" / "run"
    # a crash after the checkpoint: the next update's row landed, the one after it only in part ("16" of
    # "160,5,..." reads as step 16)
    with open(run_dir / "train.csv", "a") as handle:
        handle.write(",".join(rows[3][k] for k in checkpoint.TRAIN_FIELDS) + "\n16")
    _record_updates(monkeypatch)
    resumed = Path(train.train(train.Args(resume=str(run_dir), progress=False)))
    drop_time = lambda rows: [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]  # noqa: E731
    assert drop_time(checkpoint.read_rows(resumed / "train.csv")) == drop_time(rows)


def test_evaluations_leave_the_training_trajectory_alone(tmp_path, monkeypatch):
    settings = dict(total_timesteps=96, eval_every=32, seed=2, eval_envs=2)
    real_evaluate = evaluate.evaluate_policy

    def drawing_evaluation(*args, **kwargs):  # an evaluation that samples (e.g. --sample) draws from every RNG
        random.random(), np.random.rand(), torch.rand(1)
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(evaluate, "evaluate_policy", drawing_evaluation)
    evaluated = train.train(_args(tmp_path / "evaluated", eval_episodes=2, **settings))
    plain = train.train(_args(tmp_path / "plain", eval_episodes=0, **settings))
    assert len(checkpoint.read_rows(Path(evaluated) / "eval.csv")) == 3
    assert not (Path(plain) / "eval.csv").exists()
    a = checkpoint.load_checkpoint(Path(evaluated) / "checkpoint.pt")
    b = checkpoint.load_checkpoint(Path(plain) / "checkpoint.pt")
    assert _same_weights(a["model"], b["model"])
    assert all(torch.equal(a["next_obs"][k], b["next_obs"][k]) for k in a["next_obs"])
    # every RNG goes on from the same state: the evaluation drew from none of them
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert torch.equal(a["rng"]["numpy"]["keys"], b["rng"]["numpy"]["keys"])
    assert a["rng"]["numpy"]["pos"] == b["rng"]["numpy"]["pos"] and a["rng"]["python"] == b["rng"]["python"]


def test_a_second_signal_stops_at_once_and_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    _record_updates(monkeypatch, signal_after=3, signals=2)  # during the third update, after the checkpoint at 64
    argv = ["--env", "highway-fast", "--n-envs", "2", "--num-steps", "16", "--minibatch-size", "16",
            "--update-epochs", "1", "--total-timesteps", "320", "--eval-every", "64", "--eval-episodes", "0",
            "--no-async-envs", "--no-progress", "--run-dir", str(tmp_path / "run"), *TINY_FLAGS]
    previous = signal.getsignal(signal.SIGTERM)
    try:
        assert train.main(argv) == 128 + signal.SIGTERM
    finally:
        signal.signal(signal.SIGTERM, previous)
    err = capsys.readouterr().err
    assert err == (f"train.py: stopped by SIGTERM at once, after 64 steps; checkpoint of 64 steps in "
                   f"{tmp_path / 'run' / 'checkpoint.pt'}; python train.py --resume {tmp_path / 'run'} "
                   f"continues the run\n")
    assert checkpoint.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["global_step"] == 64


def test_progress_bar_total_is_the_step_the_last_update_reaches():
    assert train.final_step(100, 32, 0) == 128      # 4 updates of 32 overshoot 100
    assert train.final_step(200, 32, 96) == 224     # resumed at 96
    assert train.final_step(64, 32, 64) == 64


def test_nan_loss_stops_with_a_clear_error_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    real_value_loss, calls = ppo.value_loss, {"n": 0}

    def value_loss_turning_nan(*args, **kwargs):
        calls["n"] += 1
        loss = real_value_loss(*args, **kwargs)
        return loss * float("nan") if calls["n"] > 4 else loss  # 2 updates x 2 minibatches fine, then NaN

    monkeypatch.setattr(ppo, "value_loss", value_loss_turning_nan)
    args = _args(tmp_path, total_timesteps=128, eval_every=32, num_steps=16, minibatch_size=16, update_epochs=1)
    with pytest.raises(train.TrainingError, match=r"the PPO loss is nan.*last good checkpoint \(64 steps\)"):
        train.train(args)
    saved = checkpoint.load_checkpoint(Path(args.run_dir) / "checkpoint.pt")
    assert saved["global_step"] == 64
    assert all(torch.isfinite(t).all() for t in saved["model"].values())


def test_dead_worker_is_a_clear_error_not_a_hang(tmp_path, monkeypatch):
    real_collect = ppo.collect_rollout

    def collect_after_killing_a_worker(train_envs, *args, **kwargs):
        worker = train_envs.processes[1]
        worker.kill()  # as the out-of-memory killer would
        worker.join(timeout=10)
        return real_collect(train_envs, *args, **kwargs)

    monkeypatch.setattr(ppo, "collect_rollout", collect_after_killing_a_worker)
    with pytest.raises(train.TrainingError, match=r"worker process died: worker 1 \(exit code -9\)"):
        train.train(_args(tmp_path, async_envs=True))  # returns (closing the other worker), no hang


# ==================================================================================================
# evaluate.py: test tables, curves, videos
# ==================================================================================================

HIGHWAY_FAST_STEPS = 30  # highway-fast-v0: 30 s at 1 policy step per second


class ScriptedPolicy(torch.nn.Module):
    """Always the same meta-action: a policy whose outcome is known in advance."""

    def __init__(self, scenario: str, action_name: str):
        super().__init__()
        names = envs.action_names(scenario)
        self.n_actions, self.action = len(names), names.index(action_name)

    def forward(self, ego, others, mask):
        logits = torch.zeros(ego.shape[0], self.n_actions)
        logits[:, self.action] = 1.0
        return logits, torch.zeros(ego.shape[0])


def rollout_by_hand(policy, scenario, seed, config=None):
    """One episode in a plain env, no vector env: (length, early_termination, arrived) to check the loop
    against."""
    env = envs.make_env(scenario, config=config)
    obs, _ = env.reset(seed=seed)
    length = 0
    while True:
        batch = {key: torch.as_tensor(value)[None] for key, value in obs.items()}
        logits, _ = policy(batch["ego"], batch["others"], batch["mask"] > 0.5)
        obs, _, terminated, truncated, info = env.step(int(logits.argmax()))
        length += 1
        if terminated or truncated:
            env.close()
            return length, info["early_termination"], info.get("arrived", False)


TINY_SIZES = {"decision_perceiver": {"latent_dim": 16, "n_heads": 2, "hidden": 16},
              "ego_attention": {"embed_dim": 16, "hidden": 16}, "deepset": {"hidden": 16}, "lffds": {"hidden": 16}}


def tiny_args(model="decision_perceiver", env="highway-fast", **overrides) -> dict:
    """The args dict a checkpoint holds (train.Args as a dict), for a small network."""
    return dataclasses.asdict(train.Args(env=env, model=model, seed=0, **{**TINY_SIZES[model], **overrides}))


def make_run_dir(tmp_path, name, args: dict, seed=0) -> Path:
    """A run directory as train.py leaves it: args.json and checkpoint.pt of a fresh network."""
    run_dir = tmp_path / name
    run_dir.mkdir()
    torch.manual_seed(seed)
    model = checkpoint.model_from_args(args)
    optimizer = torch.optim.Adam(model.parameters())
    saved = {"format": checkpoint.FORMAT, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "args": args, "global_step": 0, "update": 0, "rng": checkpoint.get_rng_state()}
    torch.save(saved, run_dir / "checkpoint.pt")
    (run_dir / "args.json").write_text(json.dumps(args))
    return run_dir


def write_eval_csv(run_dir: Path, velocity_level: float) -> None:
    """A plausible eval.csv: three periodic evaluations whose velocity rises from `velocity_level`."""
    with open(run_dir / "eval.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(checkpoint.EVAL_FIELDS)
        for k in range(3):
            writer.writerow([(k + 1) * 1000, 5, velocity_level + k, 1.0, 10.0 + 2 * k, 3.0, 0.5, 0.5, 12.0, 3.0 * k])


# ----------------------------------------------------------------------------------------------
# evaluate_policy: counting


def test_always_large_faster_ends_every_highway_fast_episode_early():
    # Checked beforehand: FASTER_LARGE at full speed rams the traffic ahead in 30 of 30 episodes.
    policy = ScriptedPolicy("highway-fast", "FASTER_LARGE")
    result = evaluate.evaluate_policy(policy, "highway-fast", episodes=4, seed=100, n_envs=2)
    assert result["early_termination"].all() and result["crashed"].all()
    assert (result["length"] < HIGHWAY_FAST_STEPS).all()
    # Each episode's length and outcome, as a plain single-env loop sees them from the same seed.
    by_hand = [rollout_by_hand(policy, "highway-fast", 100 + k) for k in range(4)]
    assert result["length"].tolist() == [length for length, _, _ in by_hand]
    assert result["early_termination"].tolist() == [early for _, early, _ in by_hand]


def test_intersection_arrivals_are_counted_as_a_single_env_loop_sees_them():
    policy = ScriptedPolicy("intersection", "KEEP")  # some episodes reach the exit, some crash on the way
    result = evaluate.evaluate_policy(policy, "intersection", episodes=6, seed=0, n_envs=2)
    by_hand = [rollout_by_hand(policy, "intersection", k) for k in range(6)]
    assert result["arrived"].tolist() == [arrived for _, _, arrived in by_hand]
    assert result["early_termination"].tolist() == [early for _, early, _ in by_hand]
    assert result["arrived"].any() and not result["arrived"].all()
    assert not (result["arrived"] & result["early_termination"]).any()  # reaching the exit ends it on time
    assert evaluate.summarize(result)["arrival_rate"] == sum(a for _, _, a in by_hand) / 6


def test_an_episode_that_runs_to_the_time_limit_is_not_early():
    # The counterpart: an empty road cannot be crashed on, so all episodes end by the time limit.
    policy = ScriptedPolicy("highway-fast", "KEEP")
    result = evaluate.evaluate_policy(policy, "highway-fast", episodes=3, seed=0, n_envs=2,
                                      env_config={"vehicles_count": 0})
    assert not result["early_termination"].any() and not result["crashed"].any()
    assert (result["length"] == HIGHWAY_FAST_STEPS).all()
    np.testing.assert_allclose(result["velocity"], 25.0, atol=0.5)  # KEEP holds the initial 25 m/s
    summary = evaluate.summarize(result)
    assert summary["early_termination_rate"] == 0.0 and summary["length_mean"] == HIGHWAY_FAST_STEPS


@pytest.mark.parametrize("greedy", [True, False])
def test_results_do_not_depend_on_the_number_of_workers(greedy):
    torch.manual_seed(0)
    model = DecisionPerceiver(envs.n_actions("highway-fast"), latent_dim=16, hidden=16, n_heads=2)
    one = evaluate.evaluate_policy(model, "highway-fast", episodes=5, seed=7, n_envs=1, greedy=greedy)
    two = evaluate.evaluate_policy(model, "highway-fast", episodes=5, seed=7, n_envs=2, greedy=greedy)
    for key in one:
        np.testing.assert_array_equal(one[key], two[key], err_msg=key)


def test_episode_k_of_an_evaluation_is_episode_0_of_one_seeded_k_later():
    """Each episode has its own env seed and, when sampling, its own generator (seed + k): so episodes do
    not share their random draws, and any one of them can be replayed alone."""
    torch.manual_seed(0)
    model = DecisionPerceiver(envs.n_actions("highway-fast"), latent_dim=16, hidden=16, n_heads=2)
    three = evaluate.evaluate_policy(model, "highway-fast", episodes=3, seed=7, n_envs=1, greedy=False)
    for k in (1, 2):
        alone = evaluate.evaluate_policy(model, "highway-fast", episodes=1, seed=7 + k, n_envs=1, greedy=False)
        for key in three:
            np.testing.assert_array_equal(three[key][k:k + 1], alone[key], err_msg=f"episode {k}: {key}")


def test_summarize_gives_means_stds_and_rates():
    episodes = {"velocity": np.array([10.0, 20.0]), "return": np.array([1.0, 3.0]), "length": np.array([4, 6]),
                "early_termination": np.array([True, False]), "crashed": np.array([True, False]),
                "arrived": np.array([False, False])}
    summary = evaluate.summarize(episodes)
    assert summary == {"velocity_mean": 15.0, "velocity_std": 5.0, "return_mean": 2.0, "return_std": 1.0,
                       "early_termination_rate": 0.5, "crash_rate": 0.5, "length_mean": 5.0,
                       "length_std": 1.0, "arrival_rate": 0.0}


# ----------------------------------------------------------------------------------------------
# the command line on run directories: metrics, JSON, CSV, table


def parse_markdown_table(text: str) -> list[list[str]]:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    rows = [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines]
    assert all(line.startswith("|") and line.endswith("|") for line in lines)
    assert all(re.fullmatch(r"-+:?|:?-+:?", cell) for cell in rows[1]), "second line is the separator"
    assert len({len(row) for row in rows}) == 1, "every row has the header's number of cells"
    return [rows[0]] + rows[2:]


def test_a_longer_test_record_covers_a_shorter_one_of_the_same_test_only():
    """evaluate.py keeps an earlier test.json rather than replace it with fewer episodes of the same
    test: the same network (env, model, actions, M, step), greedy or not, the same first seed."""
    record = {"env": "roundabout", "model": "decision_perceiver", "actions": "nine", "max_vehicles": 10,
              "global_step": 101_376, "greedy": True, "episodes": 200, "test_seeds": [20000, 20199],
              "per_episode": {"velocity": [9.0] * 200, "return": [10.0] * 200}}
    shorter = {**record, "episodes": 20, "test_seeds": [20000, 20019],
               "per_episode": {k: v[:20] for k, v in record["per_episode"].items()}}
    assert evaluate.covers(record, shorter)
    assert not evaluate.covers(shorter, record) and not evaluate.covers(record, record)  # not more episodes
    for key, other in (("env", "highway"), ("model", "lffds"), ("actions", "five"), ("max_vehicles", 5),
                       ("global_step", 201_216), ("greedy", False), ("test_seeds", [20001, 20020])):
        assert not evaluate.covers({**record, key: other}, shorter), key
    assert not evaluate.covers({**record, "per_episode": {"velocity": [9.0] * 200}}, shorter)  # a metric missing
    assert not evaluate.covers(None, shorter) and not evaluate.covers({"episodes": 500}, shorter)


def test_fresh_models_give_valid_metrics_table_json_and_csv(tmp_path, capsys):
    runs = [make_run_dir(tmp_path, "dp", tiny_args("decision_perceiver")),
            make_run_dir(tmp_path, "ds", tiny_args("deepset"))]
    out = tmp_path / "report"
    assert evaluate.main([str(r) for r in runs] + ["--episodes", "3", "--n-envs", "2", "--out", str(out)]) == 0

    for run in runs:
        test = json.loads((run / "test.json").read_text())
        assert test["episodes"] == 3 and test["test_seeds"] == [evaluate.TEST_SEED_OFFSET, evaluate.TEST_SEED_OFFSET + 2]
        assert 0.0 <= test["velocity_mean"] <= 45.0 and test["velocity_std"] >= 0.0
        assert 1 <= test["length_mean"] <= HIGHWAY_FAST_STEPS
        for rate in ("early_termination_rate", "crash_rate", "arrival_rate"):
            assert 0.0 <= test[rate] <= 1.0
        assert test["arrival_rate"] == 0.0  # no arrival outside the intersection
        assert len(test["per_episode"]["velocity"]) == 3
        with open(run / "test.csv", newline="") as handle:
            (row,) = list(csv.DictReader(handle))
        assert float(row["velocity_mean"]) == pytest.approx(test["velocity_mean"])
        with open(run / "test_episodes.csv", newline="") as handle:
            assert len(list(csv.DictReader(handle))) == 3

    table = parse_markdown_table((out / "results.md").read_text())
    assert table[0][:3] == ["Scenario", "Model", "Episodes"]
    assert [row[1] for row in table[1:]] == ["DeepSet", "DecisionPerceiver"]  # the paper's row order
    assert table[1][0] == "highway-fast" and table[2][0] == ""               # grouped per scenario
    velocity_cells = [row[table[0].index("Velocity [m/s] ↑")] for row in table[1:]]
    assert all(re.fullmatch(r"(\*\*|<u>)?\d+\.\d\d(\*\*|</u>)? ± \d+\.\d\d", cell) for cell in velocity_cells)
    assert "Arrival [%] ↑" not in table[0]  # only with an intersection run
    assert (out / "results.md").read_text() in capsys.readouterr().out
    assert len(json.loads((out / "results.json").read_text())) == 2


def test_crash_causes_replays_the_tests_crashes_and_only_those_with_only_crashed(tmp_path):
    # An untrained greedy network on a short, sparse highway-fast crashes in some of its test episodes.
    short_sparse = {"vehicles_count": 5, "duration": 10}
    run = make_run_dir(tmp_path, "dp", tiny_args("decision_perceiver", env_config=short_sparse), seed=0)
    assert evaluate.main([str(run), "--episodes", "6", "--n-envs", "2", "--out", str(tmp_path / "report")]) == 0
    with open(run / "test_episodes.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    crashed = [int(row["episode"]) for row in rows if row["crashed"] == "True"]
    assert 0 < len(crashed) < 6, "the check needs crashed and uncrashed episodes"

    full, only = tmp_path / "full.json", tmp_path / "only.json"
    assert _run_script("bench/crash_causes.py", run, "--episodes", 6, "--out", full).returncode == 0
    assert _run_script("bench/crash_causes.py", run, "--episodes", 6, "--only-crashed", "--out", only).returncode == 0
    full_row, = json.loads(full.read_text())["rows"]
    only_row, = json.loads(only.read_text())["rows"]
    assert full_row["crashes_match_test_episodes_csv"] is True and only_row["crashes_match_test_episodes_csv"] is True
    assert [c["episode"] for c in full_row["per_crash"]] == crashed
    assert only_row["per_crash"] == full_row["per_crash"]  # same crashes, same geometry, same sideways movers
    assert sum(full_row["moved_sideways"].values()) == len(crashed)

    # A test file that no longer matches the policy stops the replay, naming the episode.
    survivor = next(k for k in range(6) if k not in crashed)
    rows[survivor]["crashed"] = "True"
    with open(run / "test_episodes.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    result = _run_script("bench/crash_causes.py", run, "--episodes", 6, "--only-crashed", "--out", only)
    assert result.returncode != 0
    assert f"test episodes [{survivor}] crashed in evaluate.py's test but not in this replay" in result.stderr

    (run / "test_episodes.csv").unlink()
    result = _run_script("bench/crash_causes.py", run, "--only-crashed", "--out", only)
    assert result.returncode != 0 and "--only-crashed needs" in result.stderr and "test_episodes.csv" in result.stderr


def test_crash_causes_tells_a_lane_change_from_lane_keeping():
    # A vehicle counts as moving sideways when its heading is over 1 degree off the road: a lane change
    # must cross that line, and lane keeping, before and after it, must stay under it.
    env = envs.make_env("highway-fast", config={"vehicles_count": 0, "initial_lane_id": 1}, seed=0)
    env.reset(seed=0)
    names = envs.action_names("highway-fast", "nine")
    ego = env.unwrapped.vehicle
    sideways = []
    for action in ["KEEP"] * 3 + ["LEFT_FULL"] + ["KEEP"] * 6:
        env.step(names.index(action))
        sideways.append(crash_causes.moving_sideways(ego))
    assert sideways[:3] == [False] * 3 and sideways[3] and sideways[-2:] == [False, False]
    assert ego.lane_index[2] == 0  # the lane change happened
    assert crash_causes.who_moved_sideways(True, False) == "ego"
    assert crash_causes.who_moved_sideways(False, True) == "other vehicle"


def _write_test(run_dir: Path, per_episode: dict) -> None:
    """test.json as evaluate.py writes it, from per-episode outcomes."""
    arrays = {key: np.asarray(values) for key, values in per_episode.items()}
    args = json.loads((run_dir / "args.json").read_text())
    test = {"env": args["env"], "model": args["model"], "actions": "nine", "max_vehicles": 15, "train_seed": 0,
            "global_step": 1000, "episodes": len(per_episode["velocity"]), "test_seeds": [20_000, 20_003],
            "greedy": True, **evaluate.summarize(arrays), "per_episode": per_episode}
    (run_dir / "test.json").write_text(json.dumps(test))


def test_the_table_gives_means_stds_rates_and_arrivals_as_computed_by_hand(tmp_path, capsys):
    dp = make_run_dir(tmp_path, "dp", tiny_args("decision_perceiver", env="intersection"))
    ds = make_run_dir(tmp_path, "ds", tiny_args("deepset", env="intersection"))
    _write_test(dp, {"velocity": [5.0, 7.0, 9.0], "return": [1.0, 2.0, 6.0], "length": [3, 10, 8],
                     "early_termination": [True, False, False], "crashed": [True, False, False],
                     "arrived": [False, True, True]})
    _write_test(ds, {"velocity": [4.0, 4.0, 4.0, 8.0], "return": [2.0] * 4, "length": [5] * 4,
                     "early_termination": [False] * 4, "crashed": [False] * 4,
                     "arrived": [True, False, False, False]})
    out = tmp_path / "report"
    assert evaluate.main([str(dp), str(ds), "--plots-only", "--out", str(out)]) == 0
    header, *rows = parse_markdown_table((out / "results.md").read_text())
    assert header == ["Scenario", "Model", "Episodes", "Velocity [m/s] ↑", "Return ↑", "Early term. [%] ↓",
                      "Crash [%] ↓", "Length [steps]", "Arrival [%] ↑"]
    # by hand: std over episodes with ddof 0; a rate's std is sqrt(p (1 − p)); best bold, second underlined
    # (early termination and crashes: lower is better); length is not ranked
    third = 100 * math.sqrt(1 / 3 * 2 / 3)  # 47.14
    assert rows == [
        ["intersection", "DeepSet", "4", f"<u>5.00</u> ± {math.sqrt(3):.2f}", "<u>2.00</u> ± 0.00",
         "**0.0** ± 0.0", "**0.0** ± 0.0", "5.0 ± 0.0", f"<u>25.0</u> ± {100 * math.sqrt(0.25 * 0.75):.1f}"],
        ["", "DecisionPerceiver", "3", f"**7.00** ± {math.sqrt(8 / 3):.2f}", f"**3.00** ± {math.sqrt(14 / 3):.2f}",
         f"<u>33.3</u> ± {third:.1f}", f"<u>33.3</u> ± {third:.1f}", f"7.0 ± {math.sqrt(26 / 3):.1f}",
         f"**66.7** ± {third:.1f}"],
    ]
    capsys.readouterr()


def test_a_real_training_run_is_tested_and_plotted(tmp_path):
    # train.py's own files, end to end: a few PPO updates with two periodic evaluations.
    run_dir = train.train(train.Args(**{**tiny_args("deepset"), "n_envs": 2, "num_steps": 8,
                                        "total_timesteps": 32, "eval_every": 16, "eval_episodes": 2,
                                        "progress": False, "run_dir": str(tmp_path / "run")}))
    out = tmp_path / "report"
    (Path(run_dir) / "checkpoint.pt").unlink()  # the small policy.pt is all evaluate.py needs
    assert evaluate.main([run_dir, "--episodes", "2", "--n-envs", "2", "--out", str(out)]) == 0
    test = json.loads((Path(run_dir) / "test.json").read_text())
    assert test["global_step"] == 32 and test["model"] == "deepset" and test["episodes"] == 2
    assert (out / "velocity_curves.png").stat().st_size > 0


def test_step_axis_labels_are_compact():
    labels = [evaluate.format_steps(x) for x in (0, 500, 20_000, 25_000, 12_500, 1_500_000, 3e6)]
    assert labels == ["0", "500", "20k", "25k", "12.5k", "1.5M", "3M"]


def test_evaluate_runs_star_after_an_earlier_report(tmp_path, capsys):
    """The default report folder sits among the runs; a later `evaluate.py runs/*/` skips it with a
    note, as any directory that holds no network (a run stopped before its first checkpoint)."""
    runs = tmp_path / "runs"
    runs.mkdir()
    first = [make_run_dir(runs, "a", tiny_args("deepset")), make_run_dir(runs, "b", tiny_args())]
    assert evaluate.main([str(r) for r in first] + ["--episodes", "1", "--n-envs", "1"]) == 0
    assert (runs / "report" / "results.md").is_file()
    stopped = runs / "stopped"
    stopped.mkdir()
    (stopped / "args.json").write_text(json.dumps(tiny_args()))
    capsys.readouterr()
    every = [f"{directory}/" for directory in sorted(runs.iterdir())]  # what runs/*/ expands to
    assert evaluate.main(every + ["--episodes", "1", "--n-envs", "1"]) == 0
    err = capsys.readouterr().err
    assert f"skipped {runs / 'report'}: a report folder of evaluate.py, not a run" in err, err
    assert f"skipped {stopped}: the run stopped before its first checkpoint" in err, err
    assert len(parse_markdown_table((runs / "report" / "results.md").read_text())) == 3
    assert evaluate.main([str(stopped), "--episodes", "1"]) == 2  # alone, it is an error
    assert "the run stopped before its first checkpoint" in capsys.readouterr().err


def test_evaluate_stops_on_sigterm_with_one_line_and_no_worker(tmp_path):
    run_dir = make_run_dir(tmp_path, "dp", tiny_args())
    code, stderr, workers = _start_and_signal(
        "evaluate.py", [str(run_dir), "--episodes", "1000", "--n-envs", "2"],
        lambda process: len(_children(process.pid)) >= 2, signal.SIGTERM)
    assert code == 143, stderr
    # stderr also holds the announcement of the test and its progress bar; from the stop, one line
    assert "Traceback" not in stderr and stderr.count("stopped by") == 1, stderr
    assert stderr.rstrip("\n").splitlines()[-1].startswith("evaluate.py: stopped by SIGTERM"), stderr
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert workers and not any(_alive(pid) for pid in workers), "a worker process outlived evaluate.py"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed one, on purpose
def test_a_stop_signal_swallowed_in_a_weakref_callback_still_stops_the_evaluation(monkeypatch):
    # CI once saw SIGTERM's KeyboardInterrupt raised inside a weakref callback, where Python prints
    # "Exception ignored" and goes on: the evaluation then ran to the end and exited 0.
    monkeypatch.setattr(evaluate, "_stop_signal", None)

    class Collected:
        pass

    doomed = Collected()
    watcher = weakref.ref(doomed, lambda _ref: evaluate.stop_on_signal(signal.SIGTERM, None))
    del doomed  # the callback raises; Python reports it on stderr and carries on
    assert watcher() is None
    model = checkpoint.model_from_args(tiny_args())
    with pytest.raises(KeyboardInterrupt) as stopped:
        evaluate.evaluate_policy(model, "highway-fast", episodes=1, n_envs=1)
    assert stopped.value.args == (signal.SIGTERM,)


def test_best_is_bold_and_second_underlined_in_the_right_direction():
    assert evaluate._rank_marks([1.0, 3.0, 3.0, 2.0], "higher") == ["", "best", "best", "second"]
    assert evaluate._rank_marks([0.0, 8.8, 0.0, 18.0], "lower") == ["best", "second", "best", ""]
    assert evaluate._rank_marks([5.0, 5.0], "lower") == ["best", "best"]
    assert evaluate._rank_marks([5.0], "higher") == [""]  # a lone row ranks against nothing

    def run(model, velocity, early):
        test = {"episodes": 10, "velocity_mean": velocity, "velocity_std": 1.0, "return_mean": 1.0,
                "return_std": 0.0, "early_termination_rate": early, "crash_rate": early,
                "length_mean": 5.0, "length_std": 0.0, "arrival_rate": 0.0}
        return evaluate.Run(Path(model), {"env": "highway", "model": model}, test=test)

    runs = [run("deepset", 27.5, 0.088), run("ego_attention", 29.08, 0.0), run("decision_perceiver", 29.25, 0.0)]
    evaluate.label_runs(runs)
    table = parse_markdown_table(evaluate.markdown_table(evaluate.sort_runs(runs)))
    header, rows = table[0], {row[1]: row for row in table[1:]}
    velocity, early = header.index("Velocity [m/s] ↑"), header.index("Early term. [%] ↓")
    assert rows["DecisionPerceiver"][velocity].startswith("**29.25**")
    assert rows["Ego-attention"][velocity].startswith("<u>29.08</u>")
    assert rows["DeepSet"][velocity].startswith("27.50")
    assert rows["DecisionPerceiver"][early].startswith("**0.0**") and rows["Ego-attention"][early].startswith("**0.0**")
    assert rows["DeepSet"][early].startswith("<u>8.8</u>")


# ----------------------------------------------------------------------------------------------
# plots


def test_plots_are_written_from_the_runs_files(tmp_path):
    runs = []
    for name, model, actions, max_vehicles, level in [("dp9", "decision_perceiver", "nine", 5, 25.0),
                                                      ("dp5", "decision_perceiver", "five", 5, 23.0),
                                                      ("dp9m10", "decision_perceiver", "nine", 10, 22.0),
                                                      ("ds9", "deepset", "nine", 5, 24.0)]:
        run_dir = tmp_path / name
        run_dir.mkdir()
        args = {"env": "highway", "model": model, "actions": actions, "max_vehicles": max_vehicles, "seed": 0}
        (run_dir / "args.json").write_text(json.dumps(args))
        write_eval_csv(run_dir, level)
        test = {**args, "episodes": 5, "velocity_mean": level, "velocity_std": 1.0, "return_mean": 1.0,
                "return_std": 0.5, "early_termination_rate": 0.2, "crash_rate": 0.2, "length_mean": 9.0,
                "length_std": 1.0, "arrival_rate": 0.0}
        (run_dir / "test.json").write_text(json.dumps(test))
        runs.append(run_dir)
    # dp9 logged its training curve: Fig. 5 draws that (an update that ended no episode left out), dp5's
    # line is its evaluations, labelled so; ds9 has one action set, so it is no part of the ablation
    for update, value in ((1, "3.0"), (2, ""), (3, "5.0")):
        checkpoint.append_row(tmp_path / "dp9" / "train.csv", checkpoint.TRAIN_FIELDS,
                              {"global_step": 32 * update, "update": update, "return_mean": value,
                               "length_mean": value and 9.0, "early_termination_rate": value and 0.5})
    loaded = [evaluate.load_run(r, with_model=False) for r in runs]
    evaluate.label_runs(loaded)
    lines = dict(evaluate.action_ablation_panels(loaded)["highway"])
    assert len(lines) == 3 and not any("DeepSet" in label for label in lines), list(lines)
    (dp9,) = [columns for label, columns in lines.items() if "A_new" in label and "M=5" in label]
    assert dp9["global_step"].tolist() == [32, 96] and dp9["return_mean"].tolist() == [3.0, 5.0]
    assert sum(label.endswith("(evaluations)") for label in lines) == 2
    out = tmp_path / "report"
    # --plots-only: no checkpoint needed, no episodes run; the table comes from the test.json files
    assert evaluate.main([str(r) for r in runs] + ["--plots-only", "--out", str(out)]) == 0
    for name in ("velocity_curves.png", "action_ablation_return.png", "scalability_velocity.png"):
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000, name
    assert len(parse_markdown_table((out / "results.md").read_text())) == 1 + len(runs)


def test_no_action_ablation_plot_when_the_runs_share_an_action_set(tmp_path):
    run_dir = tmp_path / "only"
    run_dir.mkdir()
    (run_dir / "args.json").write_text(json.dumps({"env": "roundabout", "model": "deepset", "actions": "nine"}))
    write_eval_csv(run_dir, 8.0)
    out = tmp_path / "report"
    assert evaluate.main([str(run_dir), "--plots-only", "--out", str(out)]) == 0
    assert (out / "velocity_curves.png").stat().st_size > 0
    assert not (out / "action_ablation_return.png").exists()


# ----------------------------------------------------------------------------------------------
# videos and attention lines


def test_frame_is_not_blank_and_vehicles_sit_where_the_transform_puts_them():
    env = envs.make_env("highway-fast", render_mode="rgb_array")
    obs, _ = env.reset(seed=3)
    frame = env.render()
    surface = env.unwrapped.viewer.sim_surface
    assert frame.ndim == 3 and frame.std() > 5 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 3
    ego = np.asarray(env.unwrapped.vehicle.position)
    road_grey = np.array([100, 100, 100])
    x, y = surface.vec2pix(ego)
    assert not np.array_equal(frame[y, x], road_grey), "the ego is drawn at its pixel"
    nearest = obs["others"][0, :2] * envs.OTHERS_SCALE[:2] + ego
    x, y = surface.vec2pix(nearest)
    assert 0 <= x < frame.shape[1] and 0 <= y < frame.shape[0]
    assert not np.array_equal(frame[y, x], road_grey), "the nearest observed vehicle is drawn at its pixel"
    env.close()


@pytest.mark.parametrize("model_class", [DecisionPerceiver, EgoAttention])
def test_attention_lines_change_the_frames(model_class):
    torch.manual_seed(0)
    model = model_class(envs.n_actions("highway-fast"))
    env = envs.make_env("highway-fast", render_mode="rgb_array")
    with_lines = evaluate.record_episode(model, env, seed=20_000, max_steps=2)
    without = evaluate.record_episode(model, env, seed=20_000, max_steps=2, draw=False)
    env.close()
    assert len(with_lines) == len(without) == 3  # the first frame and one per policy step
    assert with_lines[0].shape == without[0].shape
    changed = np.any(with_lines[0] != without[0], axis=-1)
    assert changed.sum() > 100
    # the changed pixels are the blue of the lines
    blue = with_lines[0][changed].astype(int)
    assert (blue[:, 2] > blue[:, 0]).mean() > 0.9


def test_models_without_attention_draw_no_lines():
    model = DeepSet(envs.n_actions("highway-fast"))
    obs = {"ego": np.zeros(6, np.float32), "others": np.zeros((3, 6), np.float32), "mask": np.ones(3, np.float32)}
    assert evaluate.attention_to_others(model, obs) is None


def test_video_option_writes_a_gif_from_the_checkpoint(tmp_path):
    import imageio.v3 as iio

    run_dir = make_run_dir(tmp_path, "dp", tiny_args())
    run = evaluate.load_run(run_dir)
    (path,) = evaluate.record_videos(run, 1, max_steps=3)
    frames = iio.imread(path, index=None)
    assert path.parent == run_dir / "videos" and path.suffix == ".gif"
    assert frames.shape[0] >= 2 and frames.std() > 5


# ----------------------------------------------------------------------------------------------
# bad input: one line on stderr, exit code 2


def test_missing_run_directory_is_a_one_line_error_from_the_command_line(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), str(tmp_path / "nowhere")],
                            capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "nowhere" in result.stderr and "no such run directory" in result.stderr


def bad_checkpoint_dirs(tmp_path):
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "checkpoint.pt").write_bytes(b"\x00not a torch file at all")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    torch.save({"state_dict": {"w": torch.zeros(2)}, "epoch": 3}, foreign / "checkpoint.pt")
    mismatched = make_run_dir(tmp_path, "mismatched", tiny_args("deepset"))
    saved = torch.load(mismatched / "checkpoint.pt", weights_only=False)
    saved["args"]["model"] = "ego_attention"  # the weights no longer fit the network it names
    torch.save(saved, mismatched / "checkpoint.pt")
    empty = tmp_path / "empty"
    empty.mkdir()
    return {"corrupt": corrupt, "foreign": foreign, "mismatched": mismatched, "empty": empty}


def test_bad_checkpoints_are_one_line_errors(tmp_path, capsys):
    for name, run_dir in bad_checkpoint_dirs(tmp_path).items():
        assert evaluate.main([str(run_dir), "--episodes", "1"]) == 2, name
        error = capsys.readouterr().err
        assert error.startswith("evaluate.py: error: ") and error.count("\n") == 1, (name, error)
        assert name in error, (name, error)
        assert not (run_dir / "test.json").exists()


# ==================================================================================================
# grid.py: the experiment grid, local and on Ray
# ==================================================================================================


TINY_GRID = [
    "--scenarios", "roundabout", "--models", "deepset", "decision_perceiver", "--no-ablations",
    "--total-timesteps", "64", "--n-envs", "1", "--eval-every", "64", "--eval-episodes", "2", "--test-episodes", "2",
    "--train-args", "--num-steps 32 --minibatch-size 32 --update-epochs 1 --hidden 16 --no-async-envs",
    "--no-progress",
]


def test_grid_lists_the_papers_runs_once_each():
    specs = grid.build_grid(grid.BUDGETS["paper"], seeds=(0, 1))
    names = [spec.name for spec in specs]
    assert len(names) == len(set(names))
    per_seed = 4 * 3 + 1 + 3  # main; five actions (nine is a main run); M = 5, 15, 20 (10 is the default)
    assert len(specs) == 2 * per_seed
    shared = next(s for s in specs if s.name == "highway__decision_perceiver__nine__mdefault__s0")
    assert shared.groups == ("main", "actions", "scalability")
    # the paper's settings as a group of their own, where the budget's preset already is the paper's: the
    # main runs, not a second copy of each
    budget = dataclasses.replace(grid.BUDGETS["paper"], paper_settings_scenarios=("roundabout",))
    roundabout = [s for s in grid.build_grid(budget, seeds=(0,)) if s.env == "roundabout"]
    assert [(s.model, s.groups, s.preset) for s in roundabout] == [(m, ("main", "paper-settings"), None) for m in grid.MODELS]


def test_grid_budgets_train_with_train_pys_presets():
    for name, env, preset in (("paper", "roundabout", "paper"), ("paper", "highway", "paper"),
                              ("small", "roundabout", "short-horizon"), ("small", "highway-fast", "highway"),
                              ("small", "intersection", "short-horizon")):
        budget = grid.budget_from_args(grid.parse_args(["--budget", name]))
        assert set(budget.presets) == set(envs.SCENARIOS) and budget.presets[env] == preset in train.PRESETS
        command = grid.train_command(grid.RunSpec(env, "deepset"), budget, Path("unused"))
        assert command[command.index("--preset") + 1] == preset
        parsed = train.build_parser().parse_args(command[2:])  # what train.py will see
        assert parsed.preset == preset
    override = grid.budget_from_args(grid.parse_args(["--budget", "small", "--preset", "paper"]))
    assert override.presets == dict.fromkeys(envs.SCENARIOS, "paper")
    assert override.steps == grid.BUDGETS["small"].steps
    small = grid.build_grid(grid.BUDGETS["small"])
    assert len(small) == 2 * 4 + 1 + 2  # main; five actions; M = 5, 20 on highway-fast
    with pytest.raises(SystemExit):
        grid.parse_args(["--preset", "fastest"])


def _expected_run(env, model, seed, preset, steps, eval_every, eval_episodes, actions="nine", m=None, suffix=""):
    """One run of a grid as the README describes it: its directory name and the train.py settings it gets."""
    name = f"{env}__{model}__{actions}__{'mdefault' if m is None else f'm{m}'}__s{seed}{suffix}"
    return name, dict(env=env, model=model, actions=actions, seed=seed, preset=preset, total_timesteps=steps,
                      n_envs=24, eval_every=eval_every, eval_episodes=eval_episodes, max_vehicles=m)


GRID_MODELS = ("deepset", "lffds", "ego_attention", "decision_perceiver")


def _expected_grid(budget):
    """The runs of each budget, written out from the README's budget table (not from grid.py)."""
    runs = []
    if budget == "tables":
        main = (("roundabout", "short-horizon", 100_000, 25_000), ("intersection", "short-horizon", 200_000, 50_000),
                ("highway", "highway", 100_000, 25_000))
        for env, preset, steps, every in main:
            runs += [_expected_run(env, model, seed, preset, steps, every, 50) for seed in (0, 1, 2)
                     for model in GRID_MODELS]
            if env == "roundabout":  # the paper's settings too
                runs += [_expected_run(env, model, seed, "paper", steps, every, 50, suffix="__paper")
                         for seed in (0, 1, 2) for model in GRID_MODELS]
        runs += [_expected_run("highway", "decision_perceiver", seed, "highway", 100_000, 25_000, 50, actions="five")
                 for seed in (0, 1, 2)]
        runs += [_expected_run("highway", "decision_perceiver", seed, "highway", 100_000, 25_000, 50, m=m)
                 for seed in (0, 1) for m in (5, 15, 20)]
    elif budget == "small":
        runs += [_expected_run(env, model, 0, preset, 100_000, 25_000, 50)
                 for env, preset in (("roundabout", "short-horizon"), ("highway-fast", "highway"))
                 for model in GRID_MODELS]
        runs += [_expected_run("highway-fast", "decision_perceiver", 0, "highway", 100_000, 25_000, 50, actions="five")]
        runs += [_expected_run("highway-fast", "decision_perceiver", 0, "highway", 100_000, 25_000, 50, m=m)
                 for m in (5, 20)]
    else:  # paper
        for env in ("highway", "intersection", "roundabout"):
            steps = 3_000_000 if env == "roundabout" else 1_000_000
            runs += [_expected_run(env, model, 0, "paper", steps, 100_000, 200) for model in GRID_MODELS]
        runs += [_expected_run("highway", "decision_perceiver", 0, "paper", 1_000_000, 100_000, 200, actions="five")]
        runs += [_expected_run("highway", "decision_perceiver", 0, "paper", 1_000_000, 100_000, 200, m=m)
                 for m in (5, 15, 20)]
    return runs


@pytest.mark.parametrize("budget", ["tables", "small", "paper"])
def test_grid_dry_run_lists_exactly_the_budgets_runs_and_commands(budget, tmp_path, capsys):
    out = tmp_path / "grid"
    assert grid.main(["--budget", budget, "--dry-run", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    lines = printed.out.splitlines()
    assert not out.exists()  # a dry run writes nothing
    counts, left = printed.err.splitlines()
    assert counts == f"{len(lines) // 2} runs of budget {budget!r} in {out}: {len(lines) // 2} new"
    headers, commands = lines[0::2], lines[1::2]
    expected = _expected_grid(budget)
    runs_per_scenario = collections.Counter(name.split("__")[0] for name, _ in expected)  # in the order they run
    assert left.endswith("): not timed (no finished run of the scenario yet): " + ", ".join(
        f"{env} {count:.1f} runs' worth of steps" for env, count in runs_per_scenario.items())), left
    assert [h.split()[1] for h in headers] == [name for name, _ in expected]  # the runs, in the order they run
    assert all(h.endswith(": new") for h in headers)
    defaults = train.Args()
    for (name, settings), command in zip(expected, commands):
        argv = shlex.split(command)
        assert argv[:2] == [sys.executable, "train.py"]
        parsed = vars(train.build_parser().parse_args(argv[2:]))  # what train.py will see
        assert parsed.pop("run_dir") == str(out / "runs" / name)
        assert parsed.pop("progress") is False
        assert {k: parsed.get(k, getattr(defaults, k)) for k in settings} == settings, name
        assert set(parsed) <= set(settings), name  # nothing else changes from train.py's defaults
    tests = {spec.name: grid.test_episodes_for(spec, grid.BUDGETS[budget])
             for spec in grid.build_grid(grid.BUDGETS[budget])}
    scalability_only = {name for name, _ in expected if "__m" in name and "mdefault" not in name}
    want = {"tables": (200, 200), "small": (200, 100), "paper": (500, 200)}[budget]
    assert tests == {name: want[name in scalability_only] for name, _ in expected}


def test_grid_skips_runs_whose_test_is_committed_without_a_checkpoint(tmp_path):
    budget = grid.BUDGETS["tables"]
    spec = grid.RunSpec("roundabout", "deepset", seed=1, preset="paper")
    run_dir = tmp_path / spec.name
    assert grid.run_state(spec, budget, run_dir) == "new"
    run_dir.mkdir()
    (run_dir / "test.json").write_text(json.dumps({"global_step": 100_032, "episodes": 200}))
    assert grid.run_state(spec, budget, run_dir) == "done"  # a results folder keeps no checkpoints
    (run_dir / "test.json").write_text(json.dumps({"global_step": 100_032, "episodes": 50}))
    assert grid.run_state(spec, budget, run_dir) == "new"  # the wrong test, and nothing to test again


def test_grid_summary_gives_seed_means_stds_and_the_episodes_std(tmp_path):
    budget = grid.BUDGETS["tables"]
    velocities = {grid.RunSpec("roundabout", "deepset", seed=0): [8.0, 10.0],
                  grid.RunSpec("roundabout", "deepset", seed=1): [12.0, 14.0],
                  grid.RunSpec("roundabout", "lffds", seed=0): [9.0, 11.0]}
    for spec, velocity in velocities.items():
        (tmp_path / "runs" / spec.name).mkdir(parents=True)
        per_episode = {"velocity": velocity, "return": [1.0, 3.0], "early_termination": [True, False]}
        (tmp_path / "runs" / spec.name / "test.json").write_text(json.dumps(
            {"global_step": 101_376, "episodes": 2, "per_episode": per_episode}))
    table, rows = grid.summarize_grid(list(velocities), budget, tmp_path)
    table, note = table.split("\n\n")
    assert note.startswith("Each cell: mean over seeds")
    deepset, lffds = parse_markdown_table(table)[1:]
    # DeepSet: seed means 9 and 13 -> 11 ± 2, the four episodes' std sqrt(5); LFFDS: one seed, no spread shown
    assert deepset[2:] == ["deepset", "short-horizon", "nine", "default", "2", "101,376", "11.00 ± 2.00 (ep. ± 2.24)",
                           "2.00 ± 0.00 (ep. ± 1.00)", "50.00 ± 0.00 (ep. ± 50.00)"], deepset
    assert lffds[6:9] == ["1", "101,376", "10.00 (ep. ± 1.00)"], lffds
    assert rows[0]["velocity_seed_std"] == 2.0 and rows[1]["velocity_seed_std"] == 0.0


def test_tiny_grid_on_a_local_ray_cluster_then_skips_finished_runs(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "grid"
    # Two envs a run, so a 2-core machine runs the two tasks one after the other: a Ray working_dir is a
    # fresh folder, where fastsim's kernels compile (~30 s) in the first task and the second loads them.
    tiny_grid = list(TINY_GRID)
    tiny_grid[tiny_grid.index("--n-envs") + 1] = "2"
    assert grid.main(tiny_grid + ["--out", str(out), "--ray", "--address", "local"]) == 0
    names = ["roundabout__deepset__nine__mdefault__s0", "roundabout__decision_perceiver__nine__mdefault__s0"]
    for name in names:
        run_dir = out / "runs" / name
        assert (run_dir / "checkpoint.pt").is_file() and (run_dir / "eval.csv").is_file()
        test = json.loads((run_dir / "test.json").read_text())
        assert test["episodes"] == 2 and test["global_step"] >= 64
    summary = (out / "summary.md").read_text()
    assert "deepset" in summary and "decision_perceiver" in summary
    assert (out / "report" / "results.md").is_file()
    capsys.readouterr()

    # A second call (here without Ray) finds both runs finished and trains nothing.
    before = {name: (out / "runs" / name / "checkpoint.pt").stat().st_mtime_ns for name in names}
    assert grid.main(tiny_grid + ["--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert all(f"{name}: skipped" in err for name in names)
    assert before == {name: (out / "runs" / name / "checkpoint.pt").stat().st_mtime_ns for name in names}

    # A run whose test is missing is only tested again, not retrained.
    (out / "runs" / names[0] / "test.json").unlink()
    assert grid.main(tiny_grid + ["--out", str(out)]) == 0
    assert f"{names[0]}: ran (untested" in capsys.readouterr().err
    assert (out / "runs" / names[0] / "test.json").is_file()
    assert (out / "runs" / names[0] / "checkpoint.pt").stat().st_mtime_ns == before[names[0]]


def test_grid_passes_sigterm_on_and_its_run_keeps_a_checkpoint(tmp_path):
    out = tmp_path / "grid"
    argv = [a for a in TINY_GRID if a not in ("decision_perceiver",)]
    argv[argv.index("--total-timesteps") + 1] = "1000000"  # a run that would go on for long
    run_dir = out / "runs" / "roundabout__deepset__nine__mdefault__s0"
    code, stderr, _ = _start_and_signal("grid.py", argv + ["--out", str(out), "--jobs", "1"],
                                        lambda process: (run_dir / "args.json").exists(), signal.SIGTERM)
    assert code == 143, stderr
    assert "Traceback" not in stderr and stderr.count("stopped by") == 1, stderr
    assert stderr.rstrip("\n").splitlines()[-1].startswith("grid.py: stopped by SIGTERM"), stderr
    assert checkpoint.load_checkpoint(run_dir / "checkpoint.pt")["global_step"] >= 32
    log = (out / "logs" / f"{run_dir.name}.log").read_text()
    assert "train.py: stopped by SIGTERM after" in log and "Traceback" not in log, log
    assert grid.run_state(grid.RunSpec("roundabout", "deepset"), grid.budget_from_args(grid.parse_args(argv)),
                          run_dir) == "interrupted"  # the next call resumes it


def test_ray_flag_without_ray_says_how_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(SystemExit):
        grid.parse_args(["--ray"])
    assert "--ray needs Ray: pip install -r requirements-ray.txt" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--budget", "huge"], "argument --budget: invalid choice: 'huge' (choose from 'paper', 'small', 'tables')"),
    (["--total-timesteps", "0"], "--total-timesteps must be a positive integer, got 0"),
    (["--test-episodes", "0"], "--test-episodes must be a positive integer, got 0"),
    (["--n-envs", "-1"], "--n-envs must be a positive integer, got -1"),
    (["--eval-every", "0"], "--eval-every must be a positive integer, got 0"),
    (["--jobs", "0"], "--jobs must be a positive integer, got 0"),
    (["--eval-episodes", "-1"], "--eval-episodes must be >= 0, got -1"),
    (["--scenarios", "motorway"], "argument --scenarios: invalid choice: 'motorway'"),
    (["--models", "mlp"], "argument --models: invalid choice: 'mlp'"),
    (["--preset", "fastest"], "argument --preset: invalid choice: 'fastest' (choose from 'paper', 'short-horizon', "
                              "'highway')"),
    (["--seeds", "one"], "argument --seeds: invalid int value: 'one'"),
])
def test_grid_bad_input_is_one_line_and_status_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        grid.parse_args(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("grid.py: error: ") and message in err, err
    assert err.count("\n") == 1 and err.endswith("(grid.py --help lists every flag)\n"), err


class _FakeCommands:
    """grid.run_command without training: records each command and leaves what train.py (a checkpoint of
    `steps` steps) or evaluate.py (a test.json) would, or fails with `fail`."""

    def __init__(self, monkeypatch, steps, fail=None):
        self.commands, self.steps, self.fail = [], steps, fail
        monkeypatch.setattr(grid, "run_command", self)
        monkeypatch.setattr(grid.checkpoint, "load_checkpoint", lambda path: json.loads(Path(path).read_text()))

    def __call__(self, command, log):
        self.commands.append(command)
        script = Path(command[1]).name
        if script == self.fail:
            return 1
        if script == "train.py":
            run_dir = Path(command[command.index("--resume") + 1] if "--resume" in command else
                           command[command.index("--run-dir") + 1])
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "checkpoint.pt").write_text(json.dumps({"global_step": self.steps}))
        else:
            run_dir = Path(command[2])
            test = {"global_step": json.loads((run_dir / "checkpoint.pt").read_text())["global_step"],
                    "episodes": int(command[command.index("--episodes") + 1])}
            (run_dir / "test.json").write_text(json.dumps(test))
        return 0


def test_grid_dry_run_estimates_the_training_left_from_its_own_finished_runs(tmp_path, monkeypatch, capsys):
    """Per scenario: the median training minutes of its finished runs (eval.csv's last wall_time_s) times
    the runs' worth of steps left, an interrupted run counting for the steps it lacks; a scenario with no
    finished run is not timed."""
    for model, seed, minutes in (("deepset", 0, 10.0), ("deepset", 1, 24.0), ("lffds", 0, 60.0)):
        _fake_tested_run(tmp_path, grid.RunSpec("roundabout", model, seed=seed), velocity=9.0, crashes=0,
                         minutes=minutes)  # roundabout: median 24 min (mean 31.3)
    _fake_tested_run(tmp_path, grid.RunSpec("intersection", "lffds", seed=0), velocity=7.0, crashes=0,
                     steps=201_216, minutes=40.0)
    _fake_tested_run(tmp_path, grid.RunSpec("intersection", "lffds", seed=1), velocity=7.0, crashes=0,
                     steps=100_000, minutes=999.0)  # tested short of the budget: interrupted, not a pace
    interrupted = tmp_path / "runs" / grid.RunSpec("roundabout", "deepset", seed=2).name
    interrupted.mkdir(parents=True)
    (interrupted / "checkpoint.pt").write_text(json.dumps({"global_step": 20_000}))  # a fifth done
    monkeypatch.setattr(grid.checkpoint, "load_checkpoint", lambda path: json.loads(Path(path).read_text()))
    assert grid.main(["--budget", "tables", "--dry-run", "--out", str(tmp_path)]) == 0
    counts, left = capsys.readouterr().err.splitlines()
    assert counts.endswith(": 4 done, 1 interrupted, 52 new")
    # roundabout: 24 runs, 3 done, 0.8 + 20 left at 24 min; intersection: 12 runs, 1 done, 11 left at 40 min
    # (the other seed's run has no checkpoint: all of it left); highway: 21 runs, none finished
    assert left == ("training time left (one run at a time, at the median pace of this grid's finished runs, "
                    "tests not included): about 15.7 h: roundabout 8.3 h (20.8 runs' worth of steps at 24 min a "
                    "run), intersection 7.3 h (11.0 runs' worth of steps at 40 min a run); not timed (no finished "
                    "run of the scenario yet): highway 21.0 runs' worth of steps"), left
    assert grid.time_left([], grid.BUDGETS["tables"], tmp_path, {}).endswith("tests not included): none")


def test_grid_passes_its_simulator_to_every_new_run(tmp_path, capsys):
    assert grid.main(["--budget", "small", "--scenarios", "roundabout", "--models", "deepset", "--no-ablations",
                      "--simulator", "stock", "--out", str(tmp_path), "--dry-run"]) == 0
    commands = [line for line in capsys.readouterr().out.splitlines() if "train.py" in line]
    assert commands and all(shlex.split(c)[-2:] == ["--simulator", "stock"] for c in commands), commands


def test_grid_refuses_to_mix_the_11_and_20_second_roundabouts_in_one_folder(tmp_path, capsys):
    """A grid folder of runs trained on highway-env's 11 s roundabout (their args.json name no duration)
    is not continued with the 20 s default: one line, status 2, nothing run; with --duration 11 it is."""
    out = tmp_path / "grid"
    spec = grid.RunSpec("roundabout", "deepset", seed=0)
    (out / "runs" / spec.name).mkdir(parents=True)
    (out / "runs" / spec.name / "args.json").write_text(json.dumps({"env": "roundabout", "model": "deepset"}))
    assert grid.other_task_runs([spec], out) == [f"{spec.name} has 11 s episodes, a new run 20 s"]
    assert grid.other_task_runs([spec], out, ["--duration", "11"]) == []
    assert grid.other_task_runs([spec], out, ["--env-config", '{"duration": 11}']) == []
    code = grid.main(["--budget", "small", "--scenarios", "roundabout", "--models", "deepset", "--no-ablations",
                      "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "holds runs of another episode length" in err and "11 s episodes, a new run 20 s" in err
    assert sorted(p.name for p in out.iterdir()) == ["runs"]  # no grid.json written, nothing started


def test_grid_runs_new_resumes_interrupted_retests_untested_and_skips_done_runs(tmp_path, monkeypatch, capsys):
    budget = grid.BUDGETS["tables"]
    spec = grid.RunSpec("roundabout", "lffds", seed=2)
    run_dir, log = tmp_path / "runs" / spec.name, tmp_path / "logs" / f"{spec.name}.log"
    execute = lambda: grid.execute_run(spec, budget, run_dir, log, cores=2)  # noqa: E731

    def dry_run_counts() -> str:  # what --dry-run says of the whole grid's states
        capsys.readouterr()
        assert grid.main(["--budget", "tables", "--dry-run", "--out", str(tmp_path)]) == 0
        return capsys.readouterr().err.splitlines()[0].rsplit(": ", 1)[-1]

    fake = _FakeCommands(monkeypatch, steps=50_000)  # a run that stops half way
    result = execute()
    assert result["before"] == "new" and result["status"] == "ran"
    assert fake.commands == [grid.train_command(spec, budget, run_dir), grid.test_command(spec, budget, run_dir, 2)]
    assert grid.run_state(spec, budget, run_dir) == "interrupted"  # its test.json has too few steps
    assert dry_run_counts() == "1 interrupted, 56 new"

    fake = _FakeCommands(monkeypatch, steps=101_376)
    assert execute()["before"] == "interrupted"
    assert fake.commands[0] == [sys.executable, "train.py", "--resume", str(run_dir), "--total-timesteps", "100000",
                                "--no-progress"]
    assert fake.commands[1:] == [grid.test_command(spec, budget, run_dir, 2)] and len(fake.commands) == 2
    assert grid.run_state(spec, budget, run_dir) == "done"

    (run_dir / "test.json").unlink()  # a run trained to its budget but not tested: tested, not trained
    fake = _FakeCommands(monkeypatch, steps=101_376)
    assert dry_run_counts() == "1 untested, 56 new"
    assert execute()["before"] == "untested" and fake.commands == [grid.test_command(spec, budget, run_dir, 2)]
    assert dry_run_counts() == "1 done, 56 new"

    fake = _FakeCommands(monkeypatch, steps=101_376)
    assert execute() == {"name": spec.name, "before": "done", "status": "skipped"} and fake.commands == []

    (run_dir / "test.json").unlink()
    _FakeCommands(monkeypatch, steps=101_376, fail="evaluate.py")
    failed = execute()
    assert failed["status"] == "failed" and failed["error"] == f"evaluate.py exited with 1; see {log}"
    assert log.read_text().count("$ ") == 2 + 2 + 1 + 1  # every command of every call, logged before it ran


def test_grid_main_without_ray_runs_the_grid_once_then_skips_it(tmp_path, monkeypatch, capsys):
    argv = ["--budget", "small", "--scenarios", "roundabout", "--no-ablations", "--seeds", "0", "1",
            "--out", str(tmp_path), "--no-progress"]
    reported = []
    monkeypatch.setattr(grid, "write_reports",
                        lambda specs, budget, out_dir: reported.append([s.name for s in specs]) or out_dir / "summary.md")
    fake = _FakeCommands(monkeypatch, steps=101_376)
    assert grid.main(argv) == 0
    assert len(fake.commands) == 2 * 4 * 2  # 2 seeds x 4 networks, each trained and tested
    # the summary and grid.json cover the budget's whole grid (here with seeds 0 and 1), not just this part
    whole = [spec.name for spec in grid.build_grid(grid.BUDGETS["small"], seeds=[0, 1])]
    assert reported == [whole] and len(whole) > 8
    assert json.loads((tmp_path / "grid.json").read_text())["runs"] == whole
    assert capsys.readouterr().err.count(": ran (new, ") == 8
    fake = _FakeCommands(monkeypatch, steps=101_376)
    assert grid.main(argv) == 0 and fake.commands == []
    assert capsys.readouterr().err.count(": skipped") == 8
    (tmp_path / "runs" / "roundabout__lffds__nine__mdefault__s1" / "test.json").unlink()
    assert grid.main(argv + ["--report-only"]) == 0 and fake.commands == []  # reports, runs nothing
    assert "7 of 8 runs done; summary: " in capsys.readouterr().err


# ==================================================================================================
# fastsim's vehicle copies: stock and accelerated highway-env bit-for-bit and type-for-type equal
# (every float by its bytes and its Python type, every instance attribute of every vehicle)
# ==================================================================================================

# --------------------------------------------------------------------------------------------------
# Strict comparison: values by bytes, and types
# --------------------------------------------------------------------------------------------------


def strict(x, lanes=None):
    """A comparable form of x that keeps every float's bytes and every number's type."""
    if isinstance(x, np.ndarray):
        return ("ndarray", x.dtype.str, x.shape, x.tobytes())
    if isinstance(x, (bool, int)):
        return (type(x).__name__, repr(x))  # Python ints can be too big for numpy
    if isinstance(x, (np.bool_, np.integer, float, np.floating)):
        return (type(x).__name__, np.asarray(x).tobytes())
    if isinstance(x, dict):
        return ("dict", tuple((strict(k, lanes), strict(v, lanes)) for k, v in x.items()))  # order too
    if isinstance(x, (list, tuple, collections.deque)):
        return (type(x).__name__, tuple(strict(v, lanes) for v in x))
    if x is None or isinstance(x, str):
        return x
    if lanes is not None and id(x) in lanes:
        return ("lane", lanes[id(x)])
    if isinstance(x, (Road, RoadNetwork)):
        return ("road",)  # the vehicle's back-reference: compared on its own
    if isinstance(x, Vehicle | Obstacle):
        return ("object", type(x).__name__)
    return ("other", type(x).__name__)


def road_strict(road):
    """Every instance attribute of every vehicle and object, strictly; lanes by their graph position."""
    lanes = {id(lane): i for i, lane in enumerate(road.network.lanes_list())}
    return tuple((type(o).__name__, tuple((k, strict(v, lanes)) for k, v in sorted(vars(o).items())))
                 for o in road.vehicles + road.objects)


def env_strict(env):
    u = env.unwrapped
    return (road_strict(u.road), strict(u.time), u.steps, strict(u.np_random.bit_generator.state),
            strict(u.road.np_random.get_state() if hasattr(u.road.np_random, "get_state") else None))


def frames(env):
    u = env.unwrapped
    return int(u.config["simulation_frequency"] // u.config["policy_frequency"])


def lockstep(name, actions, seed, steps, config=None, per_frame=False, checked_once=False):
    """Stock and accelerated envs, the same actions; strict state after every step (or frame). checked_once:
    each step's frames share their checks (FastRoad.checked_once, as env.step runs them)."""
    stock = envs.make_env(name, actions=actions, seed=seed, accelerate=False, config=config)
    fast = envs.make_env(name, actions=actions, seed=seed, accelerate=True, config=config)
    assert isinstance(fast.unwrapped.road, fastsim.FastRoad) and not isinstance(stock.unwrapped.road, fastsim.FastRoad)
    assert_same(env_strict(stock), env_strict(fast), f"{name} reset")
    rng = np.random.default_rng(seed)
    episodes = 0
    for t in range(steps):
        action = int(rng.integers(stock.action_space.n))
        where = f"{name}/{actions} seed {seed} step {t}"
        if per_frame:
            # AbstractEnv._simulate, frame by frame, comparing after each act() and each step().
            for e in (stock, fast):
                e.unwrapped.action_type.act(action)
            with fast.unwrapped.road.checked_once() if checked_once else contextlib.nullcontext():
                for frame in range(frames(stock)):
                    for e in (stock, fast):
                        e.unwrapped.road.act()
                    assert_same(env_strict(stock), env_strict(fast), f"{where} frame {frame} after act")
                    for e in (stock, fast):
                        e.unwrapped.road.step(1 / e.unwrapped.config["simulation_frequency"])
                        e.unwrapped.steps += 1
                    assert_same(env_strict(stock), env_strict(fast), f"{where} frame {frame} after step")
            continue
        out_stock, out_fast = stock.step(action), fast.step(action)
        assert_same(strict(out_stock), strict(out_fast), where + " (obs, reward, terminated, truncated, info)")
        assert_same(env_strict(stock), env_strict(fast), where + " state")
        if out_stock[2] or out_stock[3]:
            episodes += 1
            reset_seed = seed + 1000 * episodes
            (obs_s, info_s), (obs_f, info_f) = stock.reset(seed=reset_seed), fast.reset(seed=reset_seed)
            for info in (info_s, info_f):  # an unseeded action_space.sample(): not reproducible
                info.pop("action"), info.pop("rewards")
            assert_same(strict((obs_s, info_s)), strict((obs_f, info_f)), where + " reset")
            assert_same(env_strict(stock), env_strict(fast), where + " state after reset")
    return stock, fast, episodes


# --------------------------------------------------------------------------------------------------
# Whole episodes, strict types
# --------------------------------------------------------------------------------------------------

STRICT_CASES = [("highway", range(1), 3), ("highway-fast", range(2), 25),
                ("intersection", range(2), 15), ("roundabout", range(2), 15)]


@pytest.mark.parametrize("actions", envs.ACTION_SETS)
@pytest.mark.parametrize("name, seeds, steps", STRICT_CASES, ids=[c[0] for c in STRICT_CASES])
def test_episodes_identical_with_types(name, seeds, steps, actions):
    """Every attribute of every vehicle, its type included (np.float64 headings, float speeds, the
    action dict's values), and the observations, rewards and infos with their types."""
    for seed in seeds:
        lockstep(name, actions, seed, steps)


@pytest.mark.parametrize("checked_once", [False, True], ids=["checked_each_frame", "checked_once"])
@pytest.mark.parametrize("name", ["roundabout", "intersection", "highway-fast"])
def test_frames_identical_after_act_and_after_step(name, checked_once):
    """Frame by frame: after Road.act() (the copies' action dicts: np.float64 as stock's) and after
    Road.step(); with every frame's own checks, and with a step's frames sharing theirs."""
    lockstep(name, "nine", 5, 4, per_frame=True, checked_once=checked_once)


def test_highway_frames_identical_five_actions():
    """highway with the five stock actions: the ego is an MDPVehicle, driven by the ControlledVehicle copy."""
    lockstep("highway", "five", 2, 1, per_frame=True)


def test_long_roundabout_and_intersection_runs():
    """Long enough for several episodes, resets and the road rules' yields."""
    for name in ("roundabout", "intersection"):
        _, _, episodes = lockstep(name, "nine", 11, 40)
        assert episodes >= 2


def test_dense_highway_fast_with_collision_checks():
    """highway-fast with traffic-traffic collision checks on and twice the density: the pair-by-pair
    collision pre-check with many checking vehicles."""
    lockstep("highway-fast", "five", 3, 20, config={"disable_collision_checks": False, "vehicles_density": 2.0})


# --------------------------------------------------------------------------------------------------
# The copies really run, for the classes they know
# --------------------------------------------------------------------------------------------------


def test_copies_run_for_known_classes():
    """Which classes get which copy: highway-env's IDMVehicle and MDPVehicle, envs.py's
    IntersectionIDMVehicle (it only adds constants), and envs.NineActionVehicle its registered copy of
    its own act() plus the copy of the Vehicle.step it inherits unchanged."""
    env = envs.make_env("highway", actions="five", seed=0, config={"vehicles_count": 10})
    kinds = {type(v): fastsim.known._kind_of(type(v)) for v in env.unwrapped.road.vehicles}
    assert kinds[IDMVehicle].act is fastsim.copies._idm_act and kinds[IDMVehicle].step == 2
    assert kinds[MDPVehicle].act is fastsim.copies._controlled_act and kinds[MDPVehicle].step == 1
    for name in ("intersection", "roundabout"):
        env = envs.make_env(name, seed=0)
        traffic = {type(v) for v in env.unwrapped.road.vehicles} - {envs.NineActionVehicle}
        assert traffic
        for cls in traffic:
            assert fastsim.known._kind_of(cls).act is fastsim.copies._idm_act, cls
    assert fastsim.known._kind_of(envs.NineActionVehicle).act is envs._act_without_action
    assert fastsim.known._kind_of(envs.NineActionVehicle).step == 1
    assert fastsim.known._kind_of(Obstacle).kinematic and fastsim.known._kind_of(Obstacle).step == 0


def test_copies_are_called(monkeypatch):
    """Count calls through the frame's dispatch: the IDM copy acts for every IDM vehicle, every frame, and
    with the compiled frames off (which otherwise move these vehicles) the copy of Vehicle.step moves them."""
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)
    calls = collections.Counter()
    monkeypatch.setattr(fastsim.copies, "_vehicle_step", counting(calls, "step", fastsim.copies._vehicle_step))
    monkeypatch.setattr(fastsim.known, "_KIND_CACHE", {})
    monkeypatch.setattr(fastsim.copies, "_idm_act", counting(calls, "act", fastsim.copies._idm_act))
    env = envs.make_env("roundabout", seed=0)
    road = env.unwrapped.road
    n_idm = sum(type(v) is IDMVehicle and not v.crashed for v in road.vehicles)
    env.step(0)
    assert calls["act"] >= 15 * n_idm > 0
    assert calls["step"] >= 15 * len(road.vehicles)


def test_ego_copy_runs_on_every_frame_but_the_action_frame(monkeypatch):
    """envs.NineActionVehicle's registered copy drives the ego in every Road.act() of a policy step
    (the action itself goes to the ego's own act(), before the first frame); with act() replaced, the
    replacement runs every frame."""
    calls = collections.Counter()
    monkeypatch.setitem(fastsim.known._REGISTERED_ACTS, envs.NineActionVehicle,
                        (counting(calls, "copy", envs._act_without_action),
                         fastsim.known._REGISTERED_ACTS[envs.NineActionVehicle][1]))
    monkeypatch.setattr(fastsim.known, "_KIND_CACHE", {})
    env = envs.make_env("roundabout", seed=0)
    env.step(envs.action_names("roundabout").index("RIGHT_HALF"))
    assert calls == {"copy": frames(env)}
    calls.clear()
    monkeypatch.setattr(envs.NineActionVehicle, "act",  # a changed class: the stock path
                        counting(calls, "own", envs.NineActionVehicle.act))
    env.step(0)
    assert calls == {"own": 1 + frames(env)}


class OwnNineActionSteering(envs.NineActionVehicle):
    """A subclass of the registered class: not registered itself, so the stock code."""

    def steering_control(self, target_lane_index):
        return 0.5 * super().steering_control(target_lane_index)


def test_registered_copy_steps_aside_for_subclasses_and_patches(monkeypatch):
    assert fastsim.known._kind_of(OwnNineActionSteering).act is None
    original = envs.NineActionVehicle.steering_control
    monkeypatch.setattr(envs.NineActionVehicle, "steering_control", lambda self, index: 0.5 * original(self, index))
    assert fastsim.known._kind_of(envs.NineActionVehicle).act is None  # the patched method must run
    lockstep("roundabout", "nine", 3, 4)  # and both envs give the patched result
    monkeypatch.undo()
    assert fastsim.known._kind_of(envs.NineActionVehicle).act is envs._act_without_action


def test_register_act_rejects_what_it_cannot_run():
    fingerprint = envs.VERIFIED_ACT_FINGERPRINT
    with pytest.raises(ValueError, match="must be an MDPVehicle subclass that replaces act"):
        fastsim.register_act(IDMVehicle, envs._act_without_action, ("act",), fingerprint)
    with pytest.raises(ValueError, match=r"cannot replace \['predict'\]"):
        fastsim.register_act(envs.NineActionVehicle, envs._act_without_action, ("act", "predict"), fingerprint)
    with pytest.raises(ValueError, match=r"does not define \['speed_control'\] itself"):
        fastsim.register_act(envs.NineActionVehicle, envs._act_without_action, ("act", "speed_control"), fingerprint)
    # a fingerprint that is not the methods' own: not registered (the class's methods run), with a warning
    replaces = ("act", "follow_road", "steering_control")
    try:
        with pytest.warns(UserWarning, match="NineActionVehicle's act, follow_road, steering_control are not the "
                                             "code its copy was verified against"):
            assert fastsim.register_act(envs.NineActionVehicle, envs._act_without_action, replaces, "0" * 64) is False
        assert envs.NineActionVehicle not in fastsim.known._REGISTERED_ACTS
        env = envs.make_env("roundabout", seed=0)
        env.step(0)
        assert fastsim.known._kind_of(envs.NineActionVehicle).act is None  # its own act() runs
        env.close()
    finally:  # (as envs.py registers it)
        assert fastsim.register_act(envs.NineActionVehicle, envs._act_without_action, replaces, fingerprint,
                                    steering_offset="lateral_offset") is True
    assert fastsim.known._kind_of(envs.NineActionVehicle).act is envs._act_without_action
    assert fastsim.known._CONTROLLED_ACTS[envs._act_without_action] == "lateral_offset"


# --------------------------------------------------------------------------------------------------
# Unknown classes, monkeypatches and odd types get the stock code, with the same results
# --------------------------------------------------------------------------------------------------


class OwnAcceleration(IDMVehicle):
    """Overrides one method the IDM copy replaces: the whole act() must be the stock one."""

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None):
        return 0.5 * super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)


class SpeedProperty(IDMVehicle):
    """A data descriptor over an attribute the copies read: no copy at all."""

    @property
    def speed(self):
        return self.__dict__["_speed"]

    @speed.setter
    def speed(self, value):
        self.__dict__["_speed"] = value


class Truthy(Vehicle):
    """Custom truth value: the copies test `if front_vehicle:` as stock does only for plain classes."""

    def __bool__(self):
        return True


def mixed_scene(classes):
    net = RoadNetwork.straight_road_network(3, length=400.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    for k in range(12):
        cls = classes[k % len(classes)]
        v = cls(road, [10.0 + 14.0 * k, 4.0 * (k % 3) + 0.3 * (k % 2)], speed=9.0 + k % 4)
        road.vehicles.append(v)
    return road


def vc_run_scene(build, n_frames, dt=1 / 15, check_kinds=None):
    stock, fast = build(), build()
    fastsim.accelerate_road(fast)
    for frame in range(n_frames):
        for road in (stock, fast):
            road.act()
        assert_same(road_strict(stock), road_strict(fast), f"frame {frame} after act")
        for road in (stock, fast):
            road.step(dt)
        assert_same(road_strict(stock), road_strict(fast), f"frame {frame} after step")
    return stock, fast


def test_unknown_subclasses_get_stock_code():
    assert fastsim.known._kind_of(OwnAcceleration).act is None
    assert fastsim.known._kind_of(OwnAcceleration).step == 2  # its step is still IDMVehicle's
    assert fastsim.known._kind_of(SpeedProperty).act is None and fastsim.known._kind_of(SpeedProperty).step == 0
    assert not fastsim.known._kind_of(SpeedProperty).kinematic
    assert not fastsim.known._kind_of(Truthy).kinematic
    vc_run_scene(lambda: mixed_scene([IDMVehicle, OwnAcceleration, SpeedProperty, Truthy]), 30)


def test_monkeypatched_stock_method_is_honoured(monkeypatch):
    """A stock method replaced at run time (as tests do to count calls) must be called: the copies
    step aside from the next frame on, and results stay those of stock with the same patch."""
    seen = collections.Counter()
    patched = counting(seen, "acceleration", IDMVehicle.acceleration)
    stock, fast = mixed_scene([IDMVehicle]), mixed_scene([IDMVehicle])
    fastsim.accelerate_road(fast)
    for road in (stock, fast):
        road.act()
        road.step(1 / 15)
    monkeypatch.setattr(IDMVehicle, "acceleration", patched)
    fast.act()
    assert seen["acceleration"] > 0  # the patched method ran inside the accelerated road
    stock.act()
    for road in (stock, fast):
        road.step(1 / 15)
    assert_same(road_strict(stock), road_strict(fast), "after the patch")
    monkeypatch.undo()
    for _ in range(5):  # and back to the copies
        for road in (stock, fast):
            road.act()
            road.step(1 / 15)
    assert_same(road_strict(stock), road_strict(fast), "after undoing the patch")


def test_monkeypatched_lane_and_vehicle_step(monkeypatch):
    calls = collections.Counter()
    counting_local = counting(calls, "local", StraightLane.local_coordinates)
    counting_step = counting(calls, "step", Vehicle.step)

    stock, fast = mixed_scene([IDMVehicle]), mixed_scene([IDMVehicle])
    fastsim.accelerate_road(fast)
    monkeypatch.setattr(StraightLane, "local_coordinates", counting_local)
    monkeypatch.setattr(Vehicle, "step", counting_step)
    for road in (stock, fast):
        road.act()
        road.step(1 / 15)
    assert calls["local"] > 0 and calls["step"] == 2 * len(fast.vehicles)
    assert_same(road_strict(stock), road_strict(fast), "patched lane and step")


def test_class_constants_changed_at_run_time(monkeypatch):
    """highway-env's own intersection sets IDMVehicle's constants to ints (DISTANCE_WANTED = 7): the
    copies read them as stock does, and keep running."""
    monkeypatch.setattr(IDMVehicle, "DISTANCE_WANTED", 7)
    monkeypatch.setattr(IDMVehicle, "COMFORT_ACC_MAX", 6)
    monkeypatch.setattr(IDMVehicle, "COMFORT_ACC_MIN", -3)
    assert fastsim.known._stock_intact() and fastsim.known._kind_of(IDMVehicle).act is not None
    vc_run_scene(lambda: mixed_scene([IDMVehicle]), 20)
    monkeypatch.setattr(IDMVehicle, "COMFORT_ACC_MAX", np.float32(6))  # == 6, but float32 arithmetic
    assert not fastsim.known._stock_intact()
    vc_run_scene(lambda: mixed_scene([IDMVehicle]), 5)


# --------------------------------------------------------------------------------------------------
# A policy step's frames share one check (fastsim/steps.py)
# --------------------------------------------------------------------------------------------------


def _count_checks(monkeypatch) -> collections.Counter:
    made = collections.Counter()
    init = fastsim.known._Checks.__init__

    def counted(self):
        made["checks"] += 1
        init(self)
    monkeypatch.setattr(fastsim.known._Checks, "__init__", counted)
    return made


def test_a_policy_steps_frames_and_the_intersections_warm_up_are_checked_once(monkeypatch):
    """env.step's 15 frames make one _Checks, and so do the 45 warm-up frames of the intersection's reset;
    with the scope never opened (frames_checked_once and simulate a no-op), every frame makes its own."""
    made = _count_checks(monkeypatch)
    env = envs.make_env("intersection", seed=0)
    for scoped in (True, False):
        if not scoped:
            monkeypatch.setattr(fastsim.steps, "_checked_once_scope", lambda env, loop: None)
        made.clear()
        env.reset(seed=0)
        assert made["checks"] == (1 if scoped else 45)
        for t in range(3):
            made.clear()
            env.step(t % 2)
            assert made["checks"] == (1 if scoped else 15), (scoped, t)


def test_frames_are_checked_once_only_inside_highway_envs_own_loops(monkeypatch):
    """The scope opens for AbstractEnv._simulate and IntersectionEnv._make_vehicles as imported, on fastsim's
    own road; not for another method, a stock road, steps that apply the action mid-loop, a viewer, road
    rules patched, or a loop whose source is not the text fastsim read."""
    env = envs.make_env("intersection", seed=0).unwrapped
    scoped = lambda e, loop: not isinstance(fastsim.frames_checked_once(e, loop), contextlib.nullcontext)
    simulate = super(envs.ScenarioMixin, env)._simulate  # highway-env's AbstractEnv._simulate, bound
    assert scoped(env, simulate) and scoped(env, super(envs.ScenarioMixin, env)._make_vehicles)
    assert not scoped(env, env.reset) and not scoped(env, env._simulate)  # (ScenarioMixin's own)
    stock = envs.make_env("intersection", seed=0, accelerate=False).unwrapped
    assert not scoped(stock, super(envs.ScenarioMixin, stock)._simulate)
    assert not scoped(stock, simulate)  # a loop of another env
    env.steps += 1
    assert not scoped(env, simulate)
    env.steps -= 1
    env.viewer = object()
    assert not scoped(env, simulate)
    env.viewer = None
    monkeypatch.setattr(RegulatedRoad, "respect_priorities", staticmethod(lambda v1, v2: v1))
    assert not scoped(env, simulate)
    monkeypatch.undo()
    assert scoped(env, simulate)
    monkeypatch.setitem(fastsim.steps.VERIFIED_LOOP_FINGERPRINTS, (AbstractEnv, "_simulate"), "0" * 64)
    with pytest.warns(UserWarning, match=r"AbstractEnv._simulate is not the code fastsim read"):
        assert fastsim.steps._verified_loops() == {vars(IntersectionEnv)["_make_vehicles"]}


def _count_kernel_frames(monkeypatch) -> collections.Counter:
    """kernels._k_frames, counting its calls, the frames asked of it, the frames done and the calls that stopped early."""
    counted, k_frames = collections.Counter(), fastsim.frames_at_once._k_frames

    def wrapped(table, lanes, facts, n_frames, dt, actions, timer_reset, libm):
        done = k_frames(table, lanes, facts, n_frames, dt, actions, timer_reset, libm)
        counted["calls"] += 1
        counted["asked"] += n_frames
        counted["done"] += done
        counted["stopped"] += done < n_frames
        return done
    monkeypatch.setattr(fastsim.frames_at_once, "_k_frames", wrapped)
    return counted


needs_kernel_libm = pytest.mark.skipif(
    not (fastsim.kernels._KERNELS_EXACT and fastsim.kernels._LIBM_EXACT),
    reason="the compiled frames of several frames at once need the kernels' own arcsin, ... pow (kernels._LIBM_EXACT)")


@needs_kernel_libm
@pytest.mark.parametrize("name, steps", [("intersection", 30), ("roundabout", 30), ("highway-fast", 40)])
def test_a_policy_steps_frames_run_several_at_a_time_exactly_as_stock(name, steps, monkeypatch):
    """Most of env.step's frames run in kernels._k_frames calls of several frames (FastRoad.run_frames); some
    calls stop early (a lane's end, the ego's copy, a close pair) and hand that frame to the usual path; every
    vehicle attribute, its type included, equals stock highway-env's after every step, resets included."""
    counted = _count_kernel_frames(monkeypatch)
    stock, fast, _ = lockstep(name, "nine", 3, steps)
    frames = steps * int(fast.unwrapped.config["simulation_frequency"] // fast.unwrapped.config["policy_frequency"])
    assert counted["done"] > 0.5 * frames, counted
    assert counted["done"] > 1.5 * counted["calls"] and counted["stopped"] > 0, counted
    monkeypatch.setattr(fastsim.frames_at_once, "FRAMES", False)  # the switch: one frame at a time
    counted.clear()
    lockstep(name, "nine", 3, 5)
    assert counted["calls"] == 0


@needs_kernel_libm
def test_the_intersections_warm_up_runs_several_frames_at_a_time_exactly_as_stock(monkeypatch):
    """The 45 warm-up frames of the intersection's reset go through road.run_frames too (fastsim.make_vehicles):
    most of them in the kernel, and every vehicle attribute with its type after the reset is stock's."""
    counted = _count_kernel_frames(monkeypatch)
    for seed in range(3):
        stock = envs.make_env("intersection", seed=seed, accelerate=False)
        fast = envs.make_env("intersection", seed=seed, accelerate=True)
        assert_same(env_strict(stock), env_strict(fast), f"seed {seed} reset")
    assert counted["done"] > 0.5 * 3 * 45 and counted["done"] > 1.5 * counted["calls"], counted


def test_the_intersections_rule_frames_are_left_to_regulated_road_step(monkeypatch):
    """RegulatedRoad.step enforces the road rules at every int(1 / dt / REGULATION_FREQUENCY)-th frame (7 at
    15 Hz): the frames run at once stop before each of them, and count road.steps as its step would."""
    env = envs.make_env("intersection", seed=0)
    road, dt = env.unwrapped.road, 1 / 15
    assert int(1 / dt / road.REGULATION_FREQUENCY) == 7
    for steps, free in ((0, 6), (5, 1), (6, 0), (7, 6), (13, 0), (14, 6)):
        road.steps = steps
        assert road._frames_free_of_other_code(15, dt) == free, steps
    road.steps = 0
    assert road._frames_free_of_other_code(3, dt) == 3
    runs, compiled_frames = [], fastsim.frames_at_once._compiled_frames

    def recorded(road, n_frames, dt):
        steps = road.steps
        done = compiled_frames(road, n_frames, dt)
        runs.append((steps, n_frames, done, road.steps))
        return done
    monkeypatch.setattr(fastsim.frames_at_once, "_compiled_frames", recorded)
    env.reset(seed=0)
    start = env.unwrapped.road.steps
    for t in range(4):
        env.step(t % 3)
    assert env.unwrapped.road.steps == start + 4 * 15  # one count per frame, as stock
    assert any(done > 1 for _, _, done, _ in runs)
    for steps, n_frames, done, after in runs:
        assert all((steps + j + 1) % 7 for j in range(n_frames)), (steps, n_frames)  # no rule frame inside
        assert after == steps  # (run_frames counts them after)
    monkeypatch.setattr(RegulatedRoad, "step", lambda self, dt: RegulatedRoad.__mro__[1].step(self, dt))
    assert road._frames_free_of_other_code(15, dt) == 0  # not the step read for it


def test_a_patched_speed_control_keeps_the_frames_out_of_the_kernel(monkeypatch):
    """The kernel computes a controlled vehicle's acceleration as the stock speed_control does; an ego with a
    speed_control of its own (here on the instance) gets no copy of its act (known.py), so no frame in the
    kernel, and drives as it does on stock highway-env."""
    counted = _count_kernel_frames(monkeypatch)
    pair = [envs.make_env("roundabout", seed=0, accelerate=accelerate) for accelerate in (False, True)]

    def slower(env):
        ego = env.unwrapped.vehicle
        ego.speed_control = lambda target, ego=ego: ControlledVehicle.speed_control(ego, target) - 0.5

    for env in pair:
        slower(env)
    for t in range(8):
        outs = [env.step(t % 5) for env in pair]
        assert_same(env_state(pair[0]), env_state(pair[1]), f"step {t}")
        if outs[0][2] or outs[0][3]:
            for env in pair:
                env.reset(seed=t)
                slower(env)
    assert counted["calls"] == 0


_IDM_ACCELERATION = IDMVehicle.acceleration


def _harder_acceleration(vehicle, ego_vehicle, front_vehicle=None, rear_vehicle=None):
    return _IDM_ACCELERATION(vehicle, ego_vehicle, front_vehicle, rear_vehicle) + 0.25


def _no_steering(vehicle):
    Vehicle.clip_actions(vehicle)
    vehicle.action["steering"] = 0.0


def _twentieth_call(vehicle) -> bool:
    vehicle.calls = getattr(vehicle, "calls", 0) + 1
    return vehicle.calls == 20  # the 5th frame of the second step


def _others(vehicle) -> list:
    return [v for v in vehicle.road.vehicles if v is not vehicle and isinstance(v, IDMVehicle)]


class MeddlingAct(IDMVehicle):
    """Its own act(), which the stock loop runs: at its 20th call every other IDM vehicle gets an
    acceleration() of its own, which stock IDMVehicle.act calls and the copies would not."""

    def act(self, action=None):
        super().act(action)
        if _twentieth_call(self):
            for v in _others(self):
                v.acceleration = functools.partial(_harder_acceleration, v)


class MeddlingStep(IDMVehicle):
    """Its own step(), which Road.step runs: the others get a clip_actions() of their own, which stock
    Vehicle.step calls and the copy of it would not."""

    def step(self, dt):
        super().step(dt)
        if _twentieth_call(self):
            for v in _others(self):
                v.clip_actions = functools.partial(_no_steering, v)


class MeddlingClass(IDMVehicle):
    """Its own act(), last in the road's order: the others' class (one of the road's own) gets an
    acceleration() of its own, for every frame after."""

    def act(self, action=None):
        super().act(action)
        if _twentieth_call(self):
            cls = type(_others(self)[0])
            assert cls is not IDMVehicle and cls.__name__ == "Others"
            cls.acceleration = _harder_acceleration


def _meddle_once(vehicle) -> None:
    """At the road's first call: the other IDM vehicles of the road get an acceleration() of their own."""
    if not getattr(vehicle.road, "meddled", False):
        vehicle.road.meddled = True
        for v in _others(vehicle):
            v.acceleration = functools.partial(_harder_acceleration, v)


def _meddling_front_distance(vehicle, other):
    _meddle_once(vehicle)
    return RoadObject.front_distance_to(vehicle, other)


def _meddling_prediction(vehicle, times):
    _meddle_once(vehicle)
    return ControlledVehicle.predict_trajectory_constant_speed(vehicle, times)


@pytest.mark.parametrize("name, method", [("front_distance_to", _meddling_front_distance),
                                          ("predict_trajectory_constant_speed", _meddling_prediction)])
def test_code_the_road_rules_call_makes_the_frames_after_them_check_again(name, method):
    """The intersection's road rules call each vehicle's predict_trajectory_constant_speed and, in
    respect_priorities, front_distance_to: one of a vehicle class's own runs in the middle of a policy step
    (here it gives the others their own acceleration()); the frames after it are checked again, exactly as
    on stock highway-env."""
    stock = envs.make_env("intersection", seed=1, accelerate=False)
    fast = envs.make_env("intersection", seed=1)
    for e in (stock, fast):
        e.reset(seed=1)
        own = type("Own", (envs.IntersectionIDMVehicle,), {name: method})
        for v in e.unwrapped.road.vehicles:
            if type(v) is envs.IntersectionIDMVehicle:
                v.__class__ = own
    for t in range(6):
        out_stock, out_fast = stock.step(1), fast.step(1)
        assert_same(strict(out_stock), strict(out_fast), f"step {t}")
        assert_same(env_strict(stock), env_strict(fast), f"step {t} state")
    assert fast.unwrapped.road.meddled and stock.unwrapped.road.meddled


@pytest.mark.parametrize("meddler", [MeddlingAct, MeddlingStep, MeddlingClass])
def test_code_fastsim_does_not_drive_makes_the_frames_after_it_check_again(meddler):
    """A vehicle whose own act() or step() gives the others methods of their own, or their class one, in the
    middle of a policy step: the vehicles after it in that frame and every frame after run them (the copies
    step aside), exactly as on stock highway-env."""
    stock = envs.make_env("roundabout", seed=4, accelerate=False)
    fast = envs.make_env("roundabout", seed=4)
    for e in (stock, fast):
        e.reset(seed=4)
        road = e.unwrapped.road
        others = type("Others", (IDMVehicle,), {})  # each road its own class (a plain subclass: the copies run)
        for v in road.vehicles:
            if type(v) is IDMVehicle:
                v.__class__ = others
        meddling = meddler.make_on_lane(road, ("ser", "ses", 0), 20.0, speed=5.0)
        road.vehicles.insert(len(road.vehicles) if meddler is MeddlingClass else 1, meddling)
    for t in range(5):
        out_stock, out_fast = stock.step(1), fast.step(1)
        assert_same(strict(out_stock), strict(out_fast), f"step {t}")
        assert_same(env_strict(stock), env_strict(fast), f"step {t} state")
    road = fast.unwrapped.road
    assert fast.unwrapped.road.vehicles[-1 if meddler is MeddlingClass else 1].calls == 75
    frame = road._frame(fastsim.known._Checks())
    others = _others(road.vehicles[-1 if meddler is MeddlingClass else 1])
    assert len(others) >= 3 and all(frame.act_of(v) is None for v in others)


def odd_types_scene():
    road = mixed_scene([IDMVehicle])
    road.vehicles[0].speed = np.float32(9.5)
    road.vehicles[1].heading = np.float32(0.01)
    road.vehicles[2].DELTA = np.float32(4.2)
    road.vehicles[3].target_speed = np.float32(11.0)
    road.vehicles[4].timer = np.float32(0.3)
    road.vehicles[5].position = road.vehicles[5].position.astype(np.float32)
    road.vehicles[6].ACC_MAX = 3  # an instance overriding a constant the copy reads from the class
    return road


def test_odd_number_types_get_stock_code():
    """float32 speeds, headings, constants, positions: numpy's promotion differs from float arithmetic,
    so those vehicles are left to the stock code (and everything stays identical)."""
    road = odd_types_scene()
    fastsim.accelerate_road(road)
    frame = road._frame(fastsim.known._Checks())
    # The acting copy reads positions only through lane.local_coordinates (memoised under their float64
    # values): a float32 position is fine there, not in the copy of Vehicle.step (item assignment).
    assert [frame.act_of(v) is None for v in road.vehicles[:8]] == [True] * 5 + [False, True, False]
    assert frame.step_of(road.vehicles[5], 1 / 15) == 0 and frame.step_of(road.vehicles[7], 1 / 15) == 2
    vc_run_scene(odd_types_scene, 20)


# --------------------------------------------------------------------------------------------------
# The building blocks, against numpy and highway-env directly
# --------------------------------------------------------------------------------------------------

EDGE_VALUES = [0.0, -0.0, 1.0, -1.0, 0.5, -0.5, np.pi / 4, -np.pi / 4, np.pi / 3, -np.pi / 3, 2.0, -2.0,
               np.inf, -np.inf, np.nan, 1e-300, -1e-300, 5e-324, np.nextafter(1.0, 2.0), np.nextafter(-1.0, -2.0),
               np.nextafter(np.pi / 4, 0.0), np.nextafter(np.pi / 4, 1.0), 20.0, 30.0, 6.0, -6.0]


def test_clip_matches_numpy_bytes():
    bounds = [(-1.0, 1.0), (-np.pi / 4, np.pi / 4), (-np.pi / 3, np.pi / 3), (0.0, 20.0), (-6.0, 6.0),
              (0.0, 0.0), (-0.0, 0.0), (0.0, -0.0), (1.0, -1.0), (-np.inf, np.inf), (5.0, 5.0)]
    rng = np.random.default_rng(0)
    values = EDGE_VALUES + list(rng.normal(0, 3, 2000))
    for lo, hi in bounds:
        for x in values:
            x = float(x)
            expected = np.clip(x, lo, hi)
            got = fastsim.clip(x, lo, hi)
            assert type(got) is float
            assert np.float64(got).tobytes() == expected.tobytes(), (x, lo, hi, got, expected)


def test_python_float_and_numpy_scalar_take_the_same_ufunc_path():
    """The copies pass Python floats where stock passes np.float64 (or 0-d arrays): numpy must compute
    the same. A guard for numpy upgrades (its SIMD loops differ from libm by an ulp at times)."""
    rng = np.random.default_rng(1)
    xs = list(rng.uniform(-1, 1, 3000)) + list(rng.uniform(-50, 50, 1000)) + EDGE_VALUES
    with np.errstate(all="ignore"):
        for f in (np.arcsin, np.arctan, np.tan, np.sin, np.cos, np.sqrt, np.abs):
            for x in xs:
                x = float(x)
                a, b, c = f(x), f(np.float64(x)), f(np.array(x))[()]
                assert a.tobytes() == b.tobytes() == c.tobytes(), (f.__name__, x)
        for x, y in zip(xs, reversed(xs)):
            x, y = float(x), abs(float(y))
            for f, args in ((np.power, (abs(x), y)), (np.power, (x, 2)), (np.arctan2, (x, y))):
                a, b = f(*args), f(*map(np.float64, args))
                assert a.tobytes() == b.tobytes(), (f.__name__, args)


def test_wrap_to_pi_float_equals_numpy_scalar():
    rng = np.random.default_rng(2)
    xs = list(rng.uniform(-30, 30, 3000)) + [x for x in EDGE_VALUES if np.isfinite(x)] + [
        np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 3 * np.pi, np.nextafter(np.pi, 0), np.nextafter(-np.pi, 0)]
    for x in xs:
        assert np.float64(hw_utils.wrap_to_pi(float(x))).tobytes() == hw_utils.wrap_to_pi(np.float64(x)).tobytes()


def scenario_lanes():
    lanes = []
    for name in ("roundabout", "intersection", "highway-fast"):
        lanes += envs.make_env(name, seed=0, accelerate=False).unwrapped.road.network.lanes_list()
    return lanes


def test_lane_copies_match_stock():
    """_local_coordinates (CircularLane's with its norm spelled out), _heading_at, and the memo key."""
    rng = np.random.default_rng(3)
    lanes = scenario_lanes()
    kinds = {StraightLane: fastsim.lanes.STRAIGHT, SineLane: fastsim.lanes.SINE, CircularLane: fastsim.lanes.CIRCULAR}
    for lane in lanes:
        kind = kinds[type(lane)]
        points = [lane.position(s, lat) for s in (0.0, lane.length / 3, lane.length, -2.0)
                  for lat in (0.0, 1.5, -2.5)] + [rng.uniform(-120, 120, 2) for _ in range(20)]
        points += [np.array([0.0, 0.0]), np.array([-0.0, 0.0]), np.array([0.0, -0.0])]
        if kind == fastsim.lanes.CIRCULAR:
            points.append(lane.center.astype(float).copy())
        for p in points:
            p = np.asarray(p, dtype=float)
            expected, got = lane.local_coordinates(p), fastsim.lanes._local_coordinates(lane, kind, p)
            assert strict(got) == strict(expected), (type(lane).__name__, p)
            s = expected[0]
            assert strict(fastsim.lanes._heading_at(lane, kind, s)) == strict(lane.heading_at(s))
    assert fastsim.lanes._memo_key(lanes[0], 0.0, 1.0) != fastsim.lanes._memo_key(lanes[0], -0.0, 1.0)
    assert fastsim.lanes._memo_key(lanes[0], 1.0, 0.0) != fastsim.lanes._memo_key(lanes[0], 1.0, -0.0)


@pytest.mark.parametrize("name", ["intersection", "roundabout", "highway"])
def test_closest_lane_with_frame_matches_stock(name):
    """The copy of distance_with_heading inside FastRoad.step (memo, floats) picks the stock lane,
    also on ±0 coordinates and on a memo filled by earlier queries."""
    env = envs.make_env(name, seed=0, accelerate=True)
    road = env.unwrapped.road
    net = road.network
    frame = road._frame(fastsim.known._Checks(), snapshot=False)
    rng = np.random.default_rng(4)
    points = [rng.uniform(-150, 150, 2) for _ in range(300)]
    for lane in net.lanes_list()[:40]:
        for s in (0.0, lane.length / 2, lane.length + 1.0):
            for lat in (0.0, 2.0, -2.0, 4.0):
                points.append(lane.position(s, lat))
    points += [np.array(p) for p in ([0.0, 0.0], [-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0], [0.0, 4.0], [-0.0, 4.0])]
    for repeat in range(2):  # the second pass reads the memo
        for p in points:
            p = np.asarray(p, dtype=float)
            for heading in (None, float(rng.uniform(-4, 4)), np.float64(-np.pi), 0.0, -0.0, 3):
                expected = RoadNetwork.get_closest_lane_index(net, p, heading)
                assert net._closest_lane_index(p, heading, frame) == expected, (p, heading)


def test_prediction_copy_matches_stock():
    """_predict_constant_speed against ControlledVehicle.predict_trajectory_constant_speed, for every
    vehicle of the intersection and roundabout over a few steps (routes across lane ends included)."""
    times = np.arange(0.25, 3, 0.25)
    compared = 0
    for name in ("intersection", "roundabout"):
        env = envs.make_env(name, seed=1, accelerate=True)
        for _ in range(6):
            env.step(1)
            for v in env.unwrapped.road.vehicles:
                outcomes = []
                for predict in (lambda: fastsim.regulation._predict_constant_speed(v, times, fastsim.lanes._known_lane_types()),
                                lambda: ControlledVehicle.predict_trajectory_constant_speed(v, times)):
                    try:
                        outcomes.append(strict(predict()))
                    except (IndexError, KeyError) as error:  # a route the stock code cannot follow either
                        outcomes.append(type(error).__name__)
                assert outcomes[0] is not None
                assert outcomes[0] == outcomes[1], (name, v)
                compared += 1
    assert compared > 50


def test_compiled_predictions_match_stock(monkeypatch):
    """FastRegulatedRoad._compiled_predictions (_k_predictions) against
    ControlledVehicle.predict_trajectory_constant_speed, bit for bit, for every vehicle of the
    intersection and (its sine lanes and two-lane arcs) the roundabout over a few steps, routes across
    lane ends included; one kernel call a frame. A vehicle it leaves out is one the stock code fails on."""
    times = np.arange(0.25, 3, 0.25)
    calls = collections.Counter()
    monkeypatch.setattr(fastsim.kernels, "_k_predictions", counting(calls, "kernel", fastsim.kernels._k_predictions))
    compared = 0
    for name in ("intersection", "roundabout"):
        env = envs.make_env(name, seed=1)
        road = env.unwrapped.road
        for _ in range(6):
            env.step(1)
            road._fastsim_predictions, road._fastsim_lane_types = {}, fastsim.lanes._known_lane_types()
            try:
                before = calls["kernel"]
                fastsim.FastRegulatedRoad._compiled_predictions(road, 3, 0.25)
                assert calls["kernel"] == before + 1  # every vehicle in one call
                cache = road._fastsim_predictions
                for v in road.vehicles:
                    try:
                        want_positions, want_headings = ControlledVehicle.predict_trajectory_constant_speed(v, times)
                    except (IndexError, KeyError):  # a route the stock code cannot follow
                        assert (v, 3, 0.25) not in cache
                        continue
                    positions, headings, array = cache[(v, 3, 0.25)]
                    assert [p.tobytes() for p in positions] == [np.asarray(p, float).tobytes() for p in want_positions]
                    assert np.array(headings).tobytes() == np.array(want_headings, dtype=float).tobytes()
                    assert array.tobytes() == np.array(want_positions, dtype=float).tobytes()
                    compared += 1
            finally:
                road._fastsim_predictions = road._fastsim_lane_types = None
    assert compared > 50


def test_compiled_apart_matrix_equals_the_numpy_one():
    """_k_apart against _apart's numpy expression (the path with the kernels off), on predictions whose
    distances sit within a few ulps of the reach at one time step or all, on far and on overlapping
    ones, and with a NaN, which leaves every time step near."""
    rng = np.random.default_rng(21)
    reach = np.array([5.0, 4.5, 5.0, 6.0, 5.0, 5.0])
    a = rng.uniform(-60, 60, (6, 11, 2))
    a[1] = a[0] + [3.0, 4.0]  # 5 m from vehicle 0 at every time: vehicle 0's reach exactly
    a[2] = a[0] + [3.0, 4.0 + 4e-15]
    a[3, 4] = a[0, 4] + [0.0, 6.0 + 1e-14]
    a[4] = a[5] + 100.0

    def expected(a, reach):
        gaps = np.sqrt(((a[None, :, :, :] - a[:, None, :, :]) ** 2).sum(axis=-1))
        slack = fastsim.lanes._slack(2 * float(np.abs(a).max(initial=0)) + float(np.abs(reach).max()))
        far = gaps > reach[:, None, None] + slack
        return far.all(axis=-1), ~far

    apart, near = fastsim.kernels._k_apart(a, reach)
    want_apart, want_near = expected(a, reach)
    assert apart.tobytes() == want_apart.tobytes() and near.tobytes() == want_near.tobytes()
    assert apart[4, 5] and apart[5, 4] and not apart[0, 1] and not apart[0, 2] and not apart.diagonal().any()
    assert not near[0, 3, 4] and near[3, 0, 4] and near[0, 2].all()  # (reach 5 against 6)
    a[3, 2, 1] = np.nan
    apart, near = fastsim.kernels._k_apart(a, reach)
    assert not apart.any() and near.all()


def test_conflict_matrix_matches_stock():
    """Inside enforce_road_rules (predictions cached, the pre-check matrix built), every pair's
    is_conflict_possible equals the stock static method's."""
    env = envs.make_env("intersection", seed=1, actions="five", accelerate=True)
    road = env.unwrapped.road
    results = []
    for _ in range(8):
        env.step(2)
        road._fastsim_predictions = {}
        road._fastsim_lane_types = fastsim.lanes._known_lane_types()
        try:
            for v1 in road.vehicles:
                for v2 in road.vehicles:
                    if v1 is not v2:
                        stock = RegulatedRoad.is_conflict_possible(v1, v2)
                        assert road.is_conflict_possible(v1, v2) == stock
                        results.append(bool(stock))
        finally:
            road._fastsim_predictions = road._fastsim_apart = road._fastsim_lane_types = None
    assert any(results) and not all(results)


def collision_pairs_scene(check_all: bool):
    """Parked and moving cars, most of them not checking collisions (highway-fast's setting), some
    touching, and obstacles: the pair-by-pair pre-check and handle_collisions' early exits."""
    net = RoadNetwork.straight_road_network(3, length=500.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    for k in range(9):
        v = IDMVehicle(road, [20.0 + 4.5 * k, 4.0 * (k % 2)], speed=5.0 + k)
        v.check_collisions = check_all or k in (0, 4)
        road.vehicles.append(v)
    road.objects.append(Obstacle(road, [60.0, 0.0]))
    road.objects.append(Obstacle(road, [300.0, 8.0]))
    return road


@pytest.mark.parametrize("check_all", [False, True])
def test_collision_prefilter_pair_by_pair(check_all):
    stock, fast = vc_run_scene(lambda: collision_pairs_scene(check_all), 12)
    assert any(v.crashed for v in stock.vehicles)


def test_accelerated_env_pickles_mid_episode_and_continues_identically():
    """train.py checkpoints pickle simulator states: no fastsim cache travels, the classes are
    importable, and a restored env continues exactly as the stock one."""
    stock = envs.make_env("roundabout", seed=7, accelerate=False)
    fast = envs.make_env("roundabout", seed=7, accelerate=True)
    for e in (stock, fast):
        e.step(1)
        e.step(5)
    data = pickle.dumps(fast.unwrapped)
    assert b"_fastsim_memo" not in data and b"_fastsim_boxes" not in data and b"_fastsim_checks" not in data
    clone = pickle.loads(data)
    assert type(clone.road) is fastsim.FastRoad and type(clone.road.network) is fastsim.FastRoadNetwork
    deep = copy.deepcopy(fast.unwrapped)
    for t in range(6):
        action = t % stock.action_space.n
        outs = [e.step(action) for e in (stock.unwrapped, clone, deep)]
        assert strict(outs[0]) == strict(outs[1]) == strict(outs[2])
        assert road_strict(stock.unwrapped.road) == road_strict(clone.road) == road_strict(deep.road)


def test_memo_is_only_a_cache():
    """Emptying the memo, or filling it by extra queries, changes nothing."""
    a = envs.make_env("roundabout", seed=4, accelerate=True)
    b = envs.make_env("roundabout", seed=4, accelerate=True)
    for t in range(6):
        memo = b.unwrapped.road.network.__dict__.get("_fastsim_memo")
        if memo is not None:
            memo.clear()
        net = a.unwrapped.road.network
        for v in a.unwrapped.road.vehicles:  # extra lookups between steps
            net.get_closest_lane_index(v.position, v.heading)
        outs = a.step(t % 5), b.step(t % 5)
        assert strict(outs[0]) == strict(outs[1])
        assert road_strict(a.unwrapped.road) == road_strict(b.unwrapped.road)


def test_rectangle_decision_matches_stock():
    """_rectangles_intersect (the road rules' rectangle test, decided on floats when clear by more than
    the slack) against hw_utils.rotated_rectangles_intersect: random pairs, touching pairs, equal ones."""
    rng = np.random.default_rng(5)
    cases = []
    for _ in range(3000):
        c1 = rng.uniform(-60, 60, 2)
        c2 = c1 + rng.uniform(-6, 6, 2)
        cases.append(((c1, 7.5, 1.8, float(rng.uniform(-4, 4))), (c2, 7.5, 1.8, float(rng.uniform(-4, 4)))))
    for angle in (0.0, np.pi / 2, np.pi, -np.pi / 3):
        c = np.array([10.0, -3.0])
        for dx in (0.0, 3.75, 7.5, np.nextafter(7.5, 9), 0.9, 1.8, 4.0):
            cases.append(((c, 7.5, 1.8, angle), (c + np.array([dx, 0.0]), 7.5, 1.8, angle)))
            cases.append(((c, 7.5, 1.8, angle), (c + np.array([0.0, dx]), 7.5, 1.8, -angle)))
    decided = 0
    for rect1, rect2 in cases:
        expected = hw_utils.rotated_rectangles_intersect(rect1, rect2)
        got = fastsim.regulation._rectangles_intersect(rect1, rect2)
        assert type(got) is type(expected) and got == expected, (rect1, rect2)
        decided += fastsim.regulation._corner_inside(rect1, rect2) is not None
    assert decided > 0.9 * len(cases)


def test_polygon_filter_only_drops_no_ops():
    """_polygons_apart(a, b) must imply that the stock are_polygons_intersecting finds neither contact
    nor contact within dt (so handle_collisions would do nothing); and it should drop most near misses."""
    rng = np.random.default_rng(6)
    net = RoadNetwork.straight_road_network(3, length=500.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    checks = fastsim.known._Checks()
    dropped = tried = 0
    for k in range(3000):
        a = IDMVehicle(road, rng.uniform(0, 50, 2), heading=float(rng.uniform(-4, 4)), speed=float(rng.uniform(-5, 30)))
        offset = rng.uniform(-8, 8, 2) if k % 3 else np.array([rng.choice([5.0, 2.0, 6.0]), 0.0])
        b = IDMVehicle(road, a.position + offset, heading=float(rng.choice([a.heading, rng.uniform(-4, 4)])),
                       speed=float(rng.uniform(0, 30)))
        dt = 1 / 15
        facts = fastsim.road._polygon_facts([a, b], dt, checks)
        assert facts[0] is not None and facts[1] is not None
        tried += 1
        if fastsim.road._polygons_apart(facts[0], facts[1]):
            dropped += 1
            intersecting, will_intersect, translation = hw_utils.are_polygons_intersecting(
                a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt)
            assert not intersecting and not will_intersect and translation is None
    assert dropped > tried / 4


# --------------------------------------------------------------------------------------------------
# Batched frames: the same bits as stock and as the per-vehicle copies
# --------------------------------------------------------------------------------------------------


@pytest.fixture
def batch_every_frame(monkeypatch):
    """Batch every frame, however few its vehicles (by default only frames of 16 or more are)."""
    monkeypatch.setattr(fastsim.batched, "BATCH_MIN_VEHICLES", 1)
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)  # section 4's path, not the compiled frames


def count_batches(monkeypatch) -> collections.Counter:
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)  # highway-v0's frames would be compiled
    calls = collections.Counter()
    for layer, name in ((fastsim.batched, "_batched_idm_acts"), (fastsim.batched, "_batched_steps"),
                        (fastsim.batched, "_batched_closest_lanes"), (fastsim.copies, "_idm_act")):
        monkeypatch.setattr(layer, name, counting(calls, name, getattr(layer, name)))
    monkeypatch.setattr(fastsim.known, "_KIND_CACHE", {})  # kinds hold _idm_act itself: look them up again
    return calls


def test_batch_preconditions_hold_on_this_machine():
    """Where these fail the batch is off (and the tests below would only test the copies)."""
    assert fastsim.batched._ARRAYS_EXACT and fastsim.batched._DOT_RULE is not None


def test_highway_frames_are_batched(monkeypatch):
    calls = count_batches(monkeypatch)
    env = envs.make_env("highway", seed=0)
    assert len(env.unwrapped.road.vehicles) >= fastsim.batched.BATCH_MIN_VEHICLES
    env.step(1)
    assert calls["_batched_idm_acts"] == calls["_batched_steps"] == calls["_batched_closest_lanes"] == 15
    assert calls["_idm_act"] == 0
    monkeypatch.setattr(fastsim.batched, "_ARRAYS_EXACT", False)  # the guard of _array_ufuncs_exact
    env.step(1)
    assert calls["_batched_idm_acts"] == calls["_batched_steps"] == 15 and calls["_idm_act"] > 0


@pytest.mark.parametrize("name", ["roundabout", "intersection", "highway-fast"])
def test_batched_frames_identical_on_every_scenario(name, batch_every_frame, monkeypatch):
    """Every frame batched: curved and sine lanes (no lane table along the axes), routes, speed limits,
    the road rules; frame by frame, every attribute with its type, against stock."""
    calls = count_batches(monkeypatch)
    _, fast, _ = lockstep(name, "nine", 5, 4, per_frame=True)
    assert calls["_batched_idm_acts"] > 0 and calls["_batched_steps"] > 0
    # highway-fast's lanes run along the x axis: their closest lanes are batched too
    axis_table = fast.unwrapped.road.network._axis_table(fastsim.lanes._ALL_LANE_TYPES)
    assert (axis_table is not None) == (name == "highway-fast")


def test_batched_highway_identical_frame_by_frame(monkeypatch):
    calls = count_batches(monkeypatch)
    lockstep("highway", "nine", 3, 1, per_frame=True)
    assert calls["_batched_idm_acts"] == 15


def wild_scene():
    """40 IDM vehicles in states traffic rarely reaches: far off their lane centres, at steep headings,
    still, crawling (|speed| below not_zero's eps) or reversing, and over the speed limit, so that every
    clip of the steering and of IDM bites and not_zero and max(speed, 0) decide."""
    net = RoadNetwork.straight_road_network(3, length=400.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    rng = np.random.default_rng(12)
    speeds = [0.0, -0.0, 0.005, -0.005, -2.0, 45.0]
    for k in range(40):
        speed = speeds[k] if k < len(speeds) else float(rng.uniform(-3, 40))
        v = IDMVehicle(road, [float(rng.uniform(0, 300)), float(rng.uniform(-6, 14))],
                       heading=float(rng.uniform(-1.2, 1.2)), speed=speed, target_speed=float(rng.uniform(-5, 40)))
        road.vehicles.append(v)
    return road


def test_batched_scenes_identical(batch_every_frame):
    """The constructed scenes, batched: ties and band edges (no probe, so that act() batches too), wild
    states, an unknown lane type (its vehicles go to the copies), the roundabout's joints and centre,
    collisions."""
    run_scene(lambda: straight_scene(probe=False), frames=12)
    run_scene(wild_scene, frames=8)
    run_scene(lambda: unknown_types_scene(probe=False), frames=10)  # a lane type fastsim does not know
    run_scene(roundabout_scene, frames=5)
    run_scene(collision_scene, frames=6)


def switch_lockstep(monkeypatch, layer, switch: str, seed: int, steps: int, reset_base: int,
                    name: str = "highway") -> None:
    """Two accelerated envs of scenario `name`, one with the fastsim layer's <switch> on and one with it off, the
    same actions for `steps` policy steps (an episode that ends resets both with seed reset_base + step):
    every attribute of every vehicle, with its type, after every step."""
    on, off = envs.make_env(name, seed=seed), envs.make_env(name, seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(steps):
        action = int(rng.integers(on.action_space.n))
        outs = []
        for env, flag in ((on, True), (off, False)):
            monkeypatch.setattr(layer, switch, flag)
            outs.append(env.step(action))
            if outs[-1][2] or outs[-1][3]:
                env.reset(seed=reset_base + t)
        assert_same(strict(outs[0][:4]), strict(outs[1][:4]), f"step {t}")
        assert_same(env_strict(on), env_strict(off), f"step {t} state")


def test_batch_equals_the_copies_over_many_highway_steps(monkeypatch):
    """Two accelerated envs, one batched and one on the per-vehicle copies, 30 policy steps (450 frames,
    resets included): every attribute of every vehicle with its type."""
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)
    switch_lockstep(monkeypatch, fastsim.batched, "BATCH", seed=4, steps=30, reset_base=100)


def test_rows_the_batch_cannot_take_go_to_the_copies(monkeypatch):
    """No row exact (the dot product's guard), or a steering that is not finite: the copies decide those
    vehicles, and the frame stays stock's."""
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)
    monkeypatch.setattr(fastsim.batched, "_dot", lambda a0, a1, b0, b1: (a0 * 0.0, np.zeros(a0.shape, dtype=bool)))
    lockstep("highway", "nine", 1, 1, per_frame=True)
    monkeypatch.undo()
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)
    real = fastsim.batched._batch_steering
    monkeypatch.setattr(fastsim.batched, "_batch_steering", lambda *columns: real(*columns) * np.nan)
    lockstep("highway", "nine", 2, 1, per_frame=True)


# --------------------------------------------------------------------------------------------------
# Compiled frames: the same bits as stock and as the batched frames
# --------------------------------------------------------------------------------------------------


def count_kernels(monkeypatch) -> collections.Counter:
    """Calls of the kernels (and how many said "ok": for _k_idm_acts, went through to the last vehicle)
    and of section 4's paths."""
    monkeypatch.setattr(fastsim.compiled, "NUMPY_ACTS_MIN_VEHICLES", 1)  # every frame's acts, in both modes
    calls = collections.Counter()
    for name in ("_k_idm_acts", "_k_motion", "_compiled_collisions", "_compiled_acts"):
        module = fastsim.kernels if name.startswith("_k_") else fastsim.compiled
        real = getattr(module, name)

        def wrapped(*args, _real=real, _name=name):
            result = _real(*args)
            calls[_name] += 1
            if _name == "_k_idm_acts":
                calls[_name + " ok"] += result == args[0].shape[0]
            else:
                calls[_name + " ok"] += bool(result if type(result) is bool else result[0])
            return result
        monkeypatch.setattr(module, name, wrapped)
    for name in ("_batched_idm_acts", "_batched_steps"):
        monkeypatch.setattr(fastsim.batched, name, counting(calls, name, getattr(fastsim.batched, name)))
    return calls


def test_kernel_preconditions_hold_on_this_machine():
    """numba is installed and its sin, cos and % give numpy's bits here (where they do not, the compiled
    frames are off and the tests below compare section 4's path). This holds on an AVX-512 CPU too, whose
    numpy has its own arcsin, arctan, tan, arctan2 and pow: there the kernels leave those to numpy
    (_LIBM_EXACT False). FASTSIM_EXPECT_LIBM=1, set by the test that runs these tests with numpy's
    C-library loops, asserts that the kernels then call the C library themselves."""
    assert fastsim.kernels.numba is not None and fastsim.kernels._KERNELS_EXACT
    if os.environ.get("FASTSIM_EXPECT_LIBM") == "1":
        assert fastsim.kernels._LIBM_EXACT
    assert fastsim.numpy_loops.REACHED == (os.environ.get("FASTSIM_NUMPY_LOOPS") != "0")


def test_the_kernels_five_functions_are_numpys_own_loops_called_from_compiled_code(monkeypatch):
    """numpy_loops reads each ufunc's float64 loop from numpy's C struct and the kernels call it one float at
    a time: on this numpy every loop is reached, and the kernels' arcsin, arctan, tan, pow and arctan2 give
    numpy's bits on every sampled float, where the C library's (which compiled code calls otherwise) may
    not: on an AVX-512 CPU they differ. A misread struct, a signature the ufunc lacks or an object that is
    not a ufunc reads as None, and then nothing is called."""
    loops, kernels = fastsim.numpy_loops, fastsim.kernels
    assert loops.REACHED
    x = kernels._sample_doubles()
    exponent = np.random.default_rng(7).uniform(3.5, 4.5, x.size)
    out = kernels._k_libm_functions(x, exponent)
    xs, others = x.tolist(), x[::-1].tolist()
    numpy_each = [[np.arcsin(min(max(v, -1.0), 1.0)) for v in xs], [np.arctan(v) for v in xs], [np.tan(v) for v in xs],
                  [np.power(abs(v) + 1e-3, e) for v, e in zip(xs, exponent.tolist())],
                  [np.arctan2(v, w) for v, w in zip(xs, others)]]
    for row, want in zip(out, numpy_each):
        assert row.tobytes() == np.array(want, dtype=float).tobytes()
    c_library = [[math.asin(min(max(v, -1.0), 1.0)) for v in xs], [math.atan(v) for v in xs], [math.tan(v) for v in xs],
                 [math.pow(abs(v) + 1e-3, e) for v, e in zip(xs, exponent.tolist())],
                 [math.atan2(v, w) for v, w in zip(xs, others)]]
    print("floats where the C library's differ from numpy's:", [int((np.array(c) != np.array(n)).sum())
                                                                for c, n in zip(c_library, numpy_each)])
    assert loops.loop_address(np.arctan2, "ff->f") not in (None, loops.loop_address(np.arctan2, "dd->d"))
    assert loops.loop_address(np.arctan2, "qq->q") is None and loops.loop_address(np.add.reduce, "dd->d") is None
    monkeypatch.setattr(loops, "_HEADER", loops._HEADER + 8)  # a struct read one field off
    assert all(loops.loop_address(*entry) is None for entry in loops.FUNCTIONS.values())


def test_kernels_call_the_c_librarys_arcsin_arctan_tan_arctan2_and_pow_only_where_it_gives_numpys_bits():
    """Only the `_k_libm_` kernels compute arcsin, arctan, tan, arctan2 or pow (numpy's own loops through
    numpy_loops, or the C library's, whose last bits differ where numpy has its own AVX-512 loops), and every other
    kernel calls a `_k_libm_` one only under `if libm` (_LIBM_EXACT, checked at import), never passing
    libm=True itself."""
    trees = [ast.parse(Path(module.__file__).read_text()) for module in (fastsim.kernels, fastsim.frames_at_once)]
    kernels = [f for tree in trees for f in tree.body if isinstance(f, ast.FunctionDef)
               and any(isinstance(d, ast.Name) and d.id == "_jit" for d in f.decorator_list)]
    libm_kernels = {f.name for f in kernels if f.name.startswith("_k_libm_")}
    assert len(kernels) >= 20 and len(libm_kernels) >= 5
    forbidden = {"arcsin", "arctan", "tan", "arctan2", "power", "asin", "atan", "atan2", "pow", "arccos", "exp", "log"}

    def visit(node, under_libm, kernel):
        if isinstance(node, ast.If):
            guarded = any(isinstance(n, ast.Name) and n.id == "libm" for n in ast.walk(node.test))
            visit(node.test, under_libm, kernel)
            for child in node.body:
                visit(child, under_libm or guarded, kernel)
            for child in node.orelse:
                visit(child, under_libm, kernel)
            return
        assert not (isinstance(node, ast.Attribute) and node.attr in forbidden), (kernel, node.attr)
        assert not (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow)), kernel
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            assert node.func.id not in libm_kernels or under_libm, (kernel, node.func.id)
            assert not any(isinstance(a, ast.Constant) and a.value is True for a in node.args), (kernel, node.func.id)
        for child in ast.iter_child_nodes(node):
            visit(child, under_libm, kernel)

    for kernel in kernels:
        if kernel.name not in libm_kernels:
            visit(kernel, False, kernel.name)
    assert fastsim.kernels._LIBM_EXACT == fastsim.kernels._libm_exact()


@pytest.mark.parametrize("name", ["highway", "roundabout", "intersection"])
def test_compiled_frames_with_numpys_arcsin_arctan_tan_arctan2_and_pow_identical_to_stock(name, monkeypatch):
    """With the kernels leaving those five functions to numpy (_LIBM_EXACT off, as on an AVX-512 CPU: the
    machine's own mode may be the other), every frame compiled, against stock frame by frame."""
    monkeypatch.setattr(fastsim.kernels, "_LIBM_EXACT", False)
    calls = count_kernels(monkeypatch)
    lockstep(name, "nine", 2, 2 if name == "highway" else 4, per_frame=True)
    assert calls["_compiled_acts ok"] == calls["_compiled_acts"] == calls["_k_motion ok"] > 0


def test_frames_of_few_vehicles_act_on_the_copies_where_numpy_computes_the_five_functions(monkeypatch):
    """With numpy computing arcsin, ... pow (_LIBM_EXACT off), the intersection's frames of fewer than
    NUMPY_ACTS_MIN_VEHICLES vehicles run their acts on the copies and the others compiled, their steps
    compiled either way, identical to stock; with the C library's in the kernels any frame's acts compile."""
    monkeypatch.setattr(fastsim.kernels, "_LIBM_EXACT", False)
    calls = count_kernels(monkeypatch)
    monkeypatch.setattr(fastsim.compiled, "NUMPY_ACTS_MIN_VEHICLES", 6)
    sizes = collections.Counter()
    real = fastsim.compiled._acts_compilable

    def recording(vehicles):
        answer = real(vehicles)
        sizes[len(vehicles) >= 6, answer] += 1
        return answer
    monkeypatch.setattr(fastsim.compiled, "_acts_compilable", recording)
    # frame by frame nothing spawns or leaves: 2 initial vehicles give frames of fewer than 6, 10 of more
    # (make_env's first, unseeded reset counts too: its frames take their path by the same rule)
    lockstep("intersection", "nine", 2, 4, config={"initial_vehicle_count": 2}, per_frame=True)
    small = dict(sizes)
    lockstep("intersection", "nine", 2, 4, per_frame=True)
    assert small.get((False, False), 0) >= 60 and sizes[True, True] >= 60, sizes
    assert set(sizes) == {(True, True), (False, False)}, sizes  # each kind of frame on its path
    # the small frames' steps compiled too (a crash's frames step on the copies)
    assert calls["_compiled_acts"] == sizes[True, True] and calls["_k_motion ok"] > sizes[True, True]
    monkeypatch.setattr(fastsim.kernels, "_LIBM_EXACT", True)
    assert real([object()]) == (fastsim.kernels._KERNELS_EXACT and fastsim.kernels.KERNELS)


def test_compiled_frames_with_the_c_librarys_functions_identical_to_stock():
    """The fallback: the kernels calling the C library's arcsin, arctan, tan, arctan2 and pow, as where
    numpy's loops cannot be read (FASTSIM_NUMPY_LOOPS=0). The compiled frames' tests run again in a child
    process in that mode; on an AVX-512 CPU, whose numpy has its own loops for those five, its numpy takes
    its other loops, which call the C library (NPY_DISABLE_CPU_FEATURES; numpy's and stock highway-env's
    last bits change with it there), so that the mode is exact and asserted."""
    features = getattr(getattr(np, "_core", np.core), "_multiarray_umath").__cpu_features__
    environment = {**os.environ, "FASTSIM_NUMPY_LOOPS": "0", "SDL_VIDEODRIVER": "offscreen"}
    if features.get("AVX512_SKX"):
        environment.update(NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR", FASTSIM_EXPECT_LIBM="1")
    selection = ("test_kernel_preconditions_hold_on_this_machine or test_compiled_highway_identical_to_stock"
                 " or test_curved_scenario_steps_are_compiled_and_identical_to_stock or test_lane_kernels_equal"
                 " or test_compiled_predictions_match_stock or test_compiled_scenes_identical"
                 " or test_kernel_guard_turns_the_compiled_frames_off")
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "test_all.py"),
                             "-k", selection], cwd=ROOT, env=environment, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:]
    assert re.search(r"\b(\d+) passed", result.stdout) and int(re.search(r"\b(\d+) passed", result.stdout).group(1)) >= 8


def test_kernel_guard_turns_the_compiled_frames_off(monkeypatch):
    """_kernels_exact() says no when one function of the kernels (sin, cos, %, x * x) differs from numpy's
    by one ulp, when np.dot fuses (a rule the kernels do not emulate), or when numpy over an array is not
    numpy on each float (the functions left to numpy run over arrays); _libm_exact() says no when one of
    the C library's arcsin, arctan, tan, pow, arctan2 does (then numpy computes those)."""
    real_libm = fastsim.kernels._k_libm_functions
    assert fastsim.kernels._libm_exact() == fastsim.kernels._LIBM_EXACT
    # (where the C library's five differ from numpy's anyway, the child process of
    # test_compiled_frames_with_the_c_librarys_functions_identical_to_stock runs this loop)
    for row in range(5 if fastsim.kernels._LIBM_EXACT else 0):
        def libm_one_ulp_off(x, exponent, _row=row):
            out = real_libm(x, exponent)
            out[_row, 7] = np.nextafter(out[_row, 7], np.inf)
            return out
        monkeypatch.setattr(fastsim.kernels, "_k_libm_functions", libm_one_ulp_off)
        assert not fastsim.kernels._libm_exact(), row
    monkeypatch.setattr(fastsim.kernels, "_k_libm_functions", real_libm)
    assert fastsim.kernels._kernels_exact()
    real = fastsim.kernels._k_functions
    for row in range(4):
        def one_ulp_off(x, _row=row):
            out = real(x)
            out[_row, 7] = np.nextafter(out[_row, 7], np.inf)
            return out
        monkeypatch.setattr(fastsim.kernels, "_k_functions", one_ulp_off)
        assert not fastsim.kernels._kernels_exact(), row
    monkeypatch.setattr(fastsim.kernels, "_k_functions", real)
    monkeypatch.setattr(fastsim.batched, "_ARRAYS_EXACT", False)
    assert not fastsim.kernels._kernels_exact()
    monkeypatch.setattr(fastsim.batched, "_ARRAYS_EXACT", True)
    monkeypatch.setattr(fastsim.batched, "_DOT_RULE", "fused")
    assert not fastsim.kernels._kernels_exact()


def test_highway_frames_are_compiled(monkeypatch):
    monkeypatch.setattr(fastsim.frames_at_once, "FRAMES", False)  # the per-frame kernels (several at once: their own tests)
    calls = count_kernels(monkeypatch)
    env = envs.make_env("highway", seed=0)
    env.step(1)
    assert calls["_k_idm_acts"] == calls["_k_idm_acts ok"] == calls["_k_motion"] == calls["_k_motion ok"] == 15
    assert calls["_compiled_collisions ok"] == 15 and calls["_batched_idm_acts"] == calls["_batched_steps"] == 0
    monkeypatch.setattr(fastsim.kernels, "_KERNELS_EXACT", False)  # the guard of _kernels_exact
    env.step(1)
    assert calls["_k_idm_acts"] == 15 and calls["_batched_idm_acts"] == calls["_batched_steps"] == 15


@pytest.mark.parametrize("numpys_part", [False, True], ids=["own functions", "numpys part"])
def test_compiled_highway_identical_to_stock(numpys_part, monkeypatch):
    """highway-v0 on the compiled frames against stock highway-env: frame by frame after act() and
    after step(), then whole steps over a crash and a reset, every attribute with its type; with the
    kernels' own five functions (this machine's mode) and with numpy's part between the kernels."""
    if numpys_part:
        monkeypatch.setattr(fastsim.kernels, "_LIBM_EXACT", False)
    calls = count_kernels(monkeypatch)
    lockstep("highway", "nine", 8, 2, per_frame=True)
    _, _, episodes = lockstep("highway", "nine", 6, 14)
    assert calls["_k_idm_acts ok"] >= 0.9 * calls["_k_idm_acts"] > 0 and calls["_k_motion ok"] > 0
    assert episodes >= 1


def test_compiled_equals_batched_over_many_highway_steps(monkeypatch):
    """Two accelerated envs, one on the compiled frames and one on section 4's, 40 policy steps (600
    frames, resets included): every attribute of every vehicle with its type."""
    monkeypatch.setattr(fastsim.frames_at_once, "FRAMES", False)  # the per-frame kernels (several at once: their own tests)
    calls = count_kernels(monkeypatch)
    switch_lockstep(monkeypatch, fastsim.kernels, "KERNELS", seed=9, steps=40, reset_base=200)
    assert calls["_k_idm_acts ok"] > 500 and calls["_batched_idm_acts"] > 500


def test_lane_kernels_equal_the_lane_methods():
    """_k_lane_coords and _k_lane_heading (with numpy's arctan2 and arctan from _circular_angles and
    _sine_atans) against local_coordinates and heading_at, bit for bit, on every
    lane of the roundabout and the intersection (straight lanes off the axes, sine lanes, arcs of both
    directions) and a few more, at points near and far, signed zeros included. Each point goes through the
    lanes in order with one memo, as in the kernels: the ring's lanes of one centre reuse its arctan2, and a
    centre of -0.0 right after one of 0.0 must not."""
    lanes = []
    for name in ("roundabout", "intersection"):
        lanes += envs.make_env(name, seed=0, accelerate=False).unwrapped.road.network.lanes_list()
    lanes += [StraightLane([0, 0], [30, 40]), StraightLane([3.5, -2.0], [-40.0, 7.25]),
              SineLane([0, 0], [50, 5], amplitude=2.5, pulsation=0.3, phase=1.0),
              CircularLane([1.5, -2.0], 12.0, 3.0, -1.0, clockwise=False), CircularLane([0, 0], 7.0, -3.0, 3.0),
              CircularLane([-0.0, -0.0], 7.0, -3.0, 3.0), CircularLane([0.0, -0.0], 9.0, 3.0, -3.0)]
    kinds = {type(lane) for lane in lanes}
    assert kinds == {StraightLane, SineLane, CircularLane}
    rows = [fastsim.compiled._motion_row(lane, fastsim.lanes._LANE_KINDS[type(lane)], float(lane.length)) for lane in lanes]
    assert None not in rows
    table = np.array(rows)
    rng = np.random.default_rng(13)
    points = [rng.uniform(-120, 120, 2) for _ in range(150)] + [
        np.array(p) for p in ([0.0, 0.0], [-0.0, 0.0], [0.0, -0.0], [1.5, -2.0], [1e-300, 3.0], [2e4, -3e4])]
    for p in points:
        x, y = p.tolist()
        memo = np.full(3, np.nan)
        for k, lane in enumerate(lanes):
            want = lane.local_coordinates(p)
            for libm in {False, fastsim.kernels._LIBM_EXACT}:  # numpy's arctan2 and arctan; the kernel's where exact
                angle = fastsim.kernels._circular_angles(table, np.array([k]), np.array([x]), np.array([y]))[0]
                s, r = fastsim.kernels._k_lane_coords(table, k, x, y, angle, libm, memo)
                assert (np.float64(s).tobytes(), np.float64(r).tobytes()) == tuple(np.float64(w).tobytes() for w in want), (lane, p)
                for longitudinal in (float(want[0]), 0.0, -0.0, 7.3, -55.5):
                    atan = fastsim.kernels._sine_atans(table, np.array([k]), np.array([longitudinal]))[0]
                    got = np.float64(fastsim.kernels._k_lane_heading(table, k, longitudinal, atan, libm)).tobytes()
                    assert got == np.float64(lane.heading_at(longitudinal)).tobytes(), (lane, longitudinal)


def test_the_closest_lanes_kernel_picks_the_stock_lane():
    """kernels._k_closest_lanes, with the kernel's own arctan2 (libm, where exact) and with numpy's, against
    the stock scan of distance_with_heading (the first lane of the smallest), on the networks of the three
    scenarios and on lane lists where the same distance comes twice (a circular lane before and after a
    straight one, a straight one before and after a circular one): the ties go to the lane first in order."""
    networks = [envs.make_env(name, seed=0, accelerate=False).unwrapped.road.network.lanes_list()
                for name in ("intersection", "roundabout", "highway")]
    arc, straight = CircularLane([0.0, 0.0], 10.0, 0.0, 1.5), StraightLane([-5.0, 10.0], [5.0, 10.0])
    twins = [[CircularLane([0.0, 0.0], 10.0, 0.0, 1.5), straight, arc, StraightLane([-30.0, 0.0], [-20.0, 0.0])],
             [StraightLane([-5.0, 10.0], [5.0, 10.0]), arc, straight, CircularLane([0.0, 0.0], 12.0, 1.0, 3.0)]]
    rng = np.random.default_rng(21)
    for lanes in networks + twins:
        table = np.array([fastsim.compiled._motion_row(lane, fastsim.lanes._LANE_KINDS[type(lane)], float(lane.length))
                          for lane in lanes])
        points = [rng.uniform(-150, 150, 2) for _ in range(200)]
        for lane in lanes[:40]:
            for longitudinal in (0.0, lane.length / 2, lane.length + 3.0, -4.0):
                points += [lane.position(longitudinal, lateral) for lateral in (0.0, 1.5, -6.0)]
        points += [np.array(p) for p in ([0.0, 0.0], [-0.0, 0.0], [0.0, 10.0], [7.0, 7.0])]
        headings = rng.uniform(-4, 4, len(points))
        headings[::3] = 0.0
        states = np.zeros((len(points), 4))
        states[:, :2], states[:, 2] = points, headings
        want = [min(range(len(lanes)), key=lambda k: lanes[k].distance_with_heading(p, h))
                for p, h in zip(points, headings)]
        for libm in {False, fastsim.kernels._LIBM_EXACT}:
            closest = np.full(len(points), -1, np.int64)
            if libm:
                assert fastsim.kernels._k_closest_lanes(table, states, states, states, states, closest, True)
            else:
                assert fastsim.kernels._closest_lanes(table, states, closest)
            assert closest.tolist() == want, libm


def test_motion_lanes_refuse_what_the_kernel_cannot_compute():
    """_motion_lanes takes a network of known lanes only: an instance's own lane method, an unknown lane
    class, a lane class whose method was replaced since, or a NaN in the geometry gives None."""
    env = envs.make_env("roundabout", seed=0)
    network = env.unwrapped.road.network
    frame = env.unwrapped.road._frame(fastsim.known._Checks(), snapshot=False)
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is not None
    lane = network.lanes_list()[3]
    lane.local_coordinates = lane.local_coordinates  # an instance attribute shadowing the method
    network._fastsim_lanes = None  # (add_lane drops the tables; this test edits a lane in place)
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is None
    del lane.local_coordinates
    network._fastsim_lanes = None
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is not None
    original = lane.length
    lane.length = math.nan
    network._fastsim_lanes = None
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is None
    lane.length = original
    network._fastsim_lanes = None
    known_class = type(lane)
    lane.__class__ = type("OtherLane", (known_class,), {})  # a lane class fastsim does not know
    network._fastsim_lanes = None
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is None
    lane.__class__ = known_class
    network._fastsim_lanes = None
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is not None
    frame.lane_types = frozenset({StraightLane, SineLane})  # CircularLane's methods replaced
    assert fastsim.compiled._motion_lanes(network, frame.lane_types) is None


def test_act_lanes_follow_the_lanes_attributes():
    """_act_lanes' table for _k_idm_acts: each lane's side lanes on its own road segment and the segment
    itself (the roundabout's two-lane ring), and the width, speed limit, forbidden flag and
    VEHICLE_LENGTH as they are at the frame's checks (once per policy step inside env.step): a value replaced
    since is the one the next checks read, and a value the kernel cannot compute with exactly gives None."""
    env = envs.make_env("roundabout", seed=0)
    network = env.unwrapped.road.network
    frame = env.unwrapped.road._frame(fastsim.known._Checks(), snapshot=False)
    indexes, lanes, rows, row_of = fastsim.compiled._act_lanes(network, frame)
    for k, (_from, _to, _id) in enumerate(indexes):
        count = len(network.graph[_from][_to])
        assert rows[k, fastsim.kernels.L_LEFT] == (row_of[(_from, _to, _id - 1)] if _id > 0 else -1)
        assert rows[k, fastsim.kernels.L_RIGHT] == (row_of[(_from, _to, _id + 1)] if _id < count - 1 else -1)
        same_segment = [j for j, index in enumerate(indexes) if index[:2] == (_from, _to)]
        assert {rows[j, fastsim.kernels.L_SEGMENT] for j in same_segment} == {rows[k, fastsim.kernels.L_SEGMENT]}
        assert rows[k, fastsim.kernels.L_WIDTH] == lanes[k].width and rows[k, fastsim.kernels.L_HAS_LIMIT] == (lanes[k].speed_limit is not None)
    assert len({rows[k, fastsim.kernels.L_SEGMENT] for k in range(len(indexes))}) == len({i[:2] for i in indexes})
    assert any(rows[:, fastsim.kernels.L_LEFT] >= 0)  # (the ring has two lanes)
    lane = lanes[5]
    lane.width, lane.speed_limit, lane.forbidden = 3.25, 7.5, True
    assert fastsim.compiled._act_lanes(network, frame)[2] is rows  # read once per _Checks (fastsim/steps.py)
    next_frame = lambda: env.unwrapped.road._frame(fastsim.known._Checks(), snapshot=False)
    _, _, rows, _ = fastsim.compiled._act_lanes(network, next_frame())
    assert (rows[5, fastsim.kernels.L_WIDTH], rows[5, fastsim.kernels.L_LIMIT], rows[5, fastsim.kernels.L_FORBIDDEN]) == (3.25, 7.5, 1.0)
    lane.speed_limit = np.float32(7.5)  # float32 arithmetic: not the kernel's
    assert fastsim.compiled._act_lanes(network, next_frame()) is None


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_curved_scenario_steps_are_compiled_and_identical_to_stock(name, monkeypatch):
    """On the roundabout and the intersection (5 and 8 vehicles, curved lanes, routes) every Road.act()
    runs the IDM vehicles' acts in _k_idm_acts (stopping for the ego's copy, which comes first or in
    between, and for lane ends, where next_lane follows the route) and every Road.step() moves the
    vehicles in _k_motion and filters collisions compiled; frame by frame against stock, every attribute
    with its type. With the guard off, the copies act and move."""
    calls = count_kernels(monkeypatch)
    one_by_one = collections.Counter()
    monkeypatch.setattr(fastsim.FastRoad, "_step_one_by_one",
                        counting(one_by_one, "copies", fastsim.FastRoad._step_one_by_one))
    lockstep(name, "nine", 3, 3, per_frame=True)
    assert calls["_k_motion"] == calls["_k_motion ok"] >= 40 and calls["_compiled_collisions ok"] >= 40
    assert calls["_compiled_acts ok"] == calls["_compiled_acts"] == calls["_k_motion"]  # every frame's acts
    assert calls["_k_idm_acts"] > calls["_k_idm_acts ok"] > 0  # some stops: lane ends, an ego in between
    assert one_by_one["copies"] <= calls["_k_motion"] / 10  # (impacts: a crash's frames)
    env = envs.make_env(name, seed=0)
    monkeypatch.setattr(fastsim.kernels, "_KERNELS_EXACT", False)
    before = calls["_k_motion"], calls["_k_idm_acts"]
    env.step(1)
    assert (calls["_k_motion"], calls["_k_idm_acts"]) == before and one_by_one["copies"] >= 15


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_copies_identical_on_curved_scenarios(name, monkeypatch):
    """The per-vehicle copies of Vehicle.step, which the compiled steps replaced on these scenarios, still
    give stock's frames (KERNELS off)."""
    monkeypatch.setattr(fastsim.kernels, "KERNELS", False)
    lockstep(name, "nine", 4, 3, per_frame=True)


def test_compiled_steps_equal_the_copies_over_many_intersection_steps(monkeypatch):
    """Two accelerated intersections, one on the compiled steps and one on the copies, 30 policy steps
    (resets included): every attribute of every vehicle with its type."""
    monkeypatch.setattr(fastsim.frames_at_once, "FRAMES", False)  # the per-frame kernels (several at once: their own tests)
    calls = count_kernels(monkeypatch)
    switch_lockstep(monkeypatch, fastsim.kernels, "KERNELS", seed=5, steps=30, reset_base=300, name="intersection")
    assert calls["_k_motion ok"] > 300


def vehicles_only(build):
    """The scene `build` makes, without its road objects."""
    def built():
        road = build()
        road.objects.clear()
        return road
    return built


def closing_scene():
    """Cars that collide within a frame, on a road without objects: a fast car (2 m a frame) that after
    its first move is 1.5 m behind a parked one (apart, inside the pre-check only through its speed
    term, and meeting within dt), and overlapping pairs where only one of the two checks collisions
    (handle_collisions still acts)."""
    net = RoadNetwork.straight_road_network(3, length=1000.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    road.vehicles += [Box45(road, [50.0, 0.0], speed=30.0), Box45(road, [57.5, 0.0])]
    for k, x in enumerate((150.0, 250.0)):
        a, b = Box45(road, [x, 4.0]), Box45(road, [x + 3.0, 4.0])
        (a if k else b).check_collisions = False
        road.vehicles += [a, b]
    return road


def tie_scene():
    """Long lanes (no lane ends; centres y = 0, 4, 8) and two cars side by side on lane 0 at x = 84, a
    fast one (30 m/s, first in road order) and a slow one (5 m/s). Their follower on lane 0 brakes for
    the slow one (the front among tied s is the last in order); the car at x = 104 on lane 1, stuck
    behind a slow car and due to decide now (timer past LANE_CHANGE_DELAY), may move to lane 0 only if
    its new follower, the fast one (the rear among tied s is the first in order), need not brake hard:
    it stays."""
    net = RoadNetwork.straight_road_network(3, length=1000.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    cars = [([84.0, -2.5], 30.0, 0.0), ([84.0, 0.5], 5.0, 0.0), ([39.0, 0.0], 11.0, 0.0),
            ([104.0, 4.0], 20.0, 1.5), ([125.0, 4.0], 5.0, 0.0), ([112.0, 8.0], 3.0, 0.0)]
    for position, speed, timer in cars:
        road.vehicles.append(IDMVehicle(road, position, heading=0.0, speed=speed, timer=timer))
    return road


def route_scene():
    """A car due to decide (timer past LANE_CHANGE_DELAY) on the middle of three long lanes, stuck behind
    a slow car, whose route names lane 0, where a slower car sits just ahead; lane 2 is free. MOBIL's
    route check keeps it in its lane (lane 2 is the wrong direction, lane 0 needs hard braking); MOBIL
    without it would take lane 2."""
    net = RoadNetwork.straight_road_network(3, length=1000.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    road.vehicles.append(IDMVehicle(road, [50.0, 4.0], heading=0.0, speed=20.0, timer=1.5, route=[("0", "1", 0)]))
    road.vehicles.append(IDMVehicle(road, [62.0, 4.0], heading=0.0, speed=5.0))
    road.vehicles.append(IDMVehicle(road, [56.0, 0.0], heading=0.0, speed=3.0))
    return road


@pytest.mark.parametrize("numpys_part", [False, True], ids=["own functions", "numpys part"])
def test_compiled_scenes_identical(numpys_part, monkeypatch):
    """The constructed scenes on the compiled frames (every frame: BATCH_MIN_VEHICLES = 1): ties and
    lane-band edges, wild states (every clip, not_zero and max(speed, 0)), collisions (with obstacles:
    _collisions; without: the compiled filter, closing cars included), tied fronts and rears, MOBIL on a
    route's lane; and lanes that end, where the kernel stops for the copy, which follows next_lane, and
    then goes on. With the kernels' own five functions and with numpy's part between the kernels."""
    if numpys_part:
        monkeypatch.setattr(fastsim.kernels, "_LIBM_EXACT", False)
    monkeypatch.setattr(fastsim.batched, "BATCH_MIN_VEHICLES", 1)
    calls = count_kernels(monkeypatch)
    run_scene(lambda: straight_scene(probe=False), frames=12)
    run_scene(wild_scene, frames=8)
    run_scene(collision_scene, frames=6)  # (its obstacles: _collisions takes the pairs)
    stock, _ = run_scene(vehicles_only(collision_scene), frames=10)
    assert any(v.crashed for v in stock.vehicles) and calls["_compiled_collisions ok"] >= 10
    run_scene(tie_scene, frames=10)
    stock, _ = run_scene(route_scene, frames=4)  # MOBIL on a route's lane: the kernel stops for the copy
    assert stock.vehicles[0].target_lane_index == ("0", "1", 1)
    run_scene(roundabout_scene, frames=5)  # sine and circular lanes, their joints and centre
    run_scene(lambda: unknown_types_scene(probe=False), frames=6)  # a lane type the kernel refuses
    stock, _ = run_scene(closing_scene, frames=3)
    assert all(v.crashed for v in stock.vehicles)
    assert calls["_k_idm_acts ok"] > 0 and calls["_k_idm_acts"] > calls["_k_idm_acts ok"]  # (lane ends: stops)
    assert calls["_k_motion ok"] > 0


def dead_end_scene(routed=False):
    """Two 50 m lanes from node "0" to node "1", from which no road leaves: cars already past the end
    (without a route: None, or an empty list), and cars that reach it within the frames. routed: one
    car past the end whose route names this road (next_lane drops it, leaving the route empty)."""
    net = RoadNetwork.straight_road_network(2, length=50.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    cars = [([60.0, 0.0], 8.0, None), ([85.0, 4.0], 12.0, []), ([30.0, 0.0], 15.0, None), ([40.0, 4.0], 10.0, None),
            ([120.0, 0.5], 5.0, [])]
    if routed:
        cars.append(([70.0, 4.0], 9.0, [("0", "1", 1)]))
    for position, speed, route in cars:
        road.vehicles.append(IDMVehicle(road, position, heading=0.0, speed=speed, route=route))
    return road


def test_dead_ends_stay_in_the_kernel_and_identical_to_stock(monkeypatch):
    """A car past a lane's end calls network.next_lane every frame. Where it has no route and no road
    leaves the end (the roundabout's cars that drove off an exit), next_lane returns the target unchanged
    (graph[_to] raises its KeyError), and _k_idm_acts keeps the target itself: every frame's acts in one
    kernel call, against stock frame by frame. A routed car there (next_lane empties its route, so on
    the first frame only), or next_lane replaced, and the kernel stops for the copy, which calls
    next_lane as stock does."""
    monkeypatch.setattr(fastsim.batched, "BATCH_MIN_VEHICLES", 1)
    calls = count_kernels(monkeypatch)
    run_scene(dead_end_scene, frames=40)
    assert calls["_k_idm_acts"] == calls["_k_idm_acts ok"] == calls["_compiled_acts ok"] == 40

    stock, _ = run_scene(lambda: dead_end_scene(routed=True), frames=10)  # (the routed car comes last)
    assert stock.vehicles[-1].route == []
    assert (calls["_k_idm_acts"] - 40, calls["_k_idm_acts ok"] - 40) == (10, 9)  # the copy on the first frame only

    next_lanes = collections.Counter()
    stock_next_lane = RoadNetwork.next_lane

    def next_lane(network, *args, **kwargs):
        next_lanes[isinstance(network, fastsim.FastRoadNetwork)] += 1
        return stock_next_lane(network, *args, **kwargs)
    monkeypatch.setattr(RoadNetwork, "next_lane", next_lane)
    run_scene(dead_end_scene, frames=10)
    assert next_lanes[True] == next_lanes[False] >= 30


def controlled_scene():
    """IDM cars, highway-env's own ego class (MDPVehicle) and envs.py's (NineActionVehicle, steering 1.5 m
    off its lane's centre), acting with no action on two 60 m lanes that end: one drives past the end
    within the frames, one starts off its target lane's centre and heading."""
    net = RoadNetwork.straight_road_network(2, length=60.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    road.vehicles.append(MDPVehicle(road, [20.0, 1.0], heading=0.0, speed=12.0))
    road.vehicles.append(IDMVehicle(road, [35.0, 0.0], heading=0.0, speed=8.0))
    road.vehicles.append(MDPVehicle(road, [5.0, 5.5], heading=0.05, speed=9.0, target_lane_index=("0", "1", 1)))
    road.vehicles.append(IDMVehicle(road, [0.0, 4.0], heading=0.0, speed=10.0))
    offset = envs.NineActionVehicle(road, [10.0, 4.0], heading=0.0, speed=7.0, target_lane_index=("0", "1", 1))
    offset.lateral_offset = 1.5
    road.vehicles.append(offset)
    return road


def test_controlled_vehicles_act_in_the_kernel_and_identical_to_stock(monkeypatch):
    """The ego's act with no action (envs.py's copy for NineActionVehicle, registered with its
    steering_offset, and highway-env's own MDPVehicle's) runs in _k_idm_acts wherever follow_road keeps
    the target lane, the steering tracking lateral_offset, and its copy runs only where the lane ends:
    frame by frame against stock on the roundabout and the intersection (nine actions: half-lane
    offsets), and in a scene of MDPVehicles driving past a lane's end. Where numpy computes arcsin, ...
    pow between the kernels (_LIBM_EXACT off), the copy runs."""
    kernels = fastsim.kernels
    seen = collections.Counter()
    real = kernels._k_idm_acts

    def idm_acts(table, lanes, s_all, r_all, on_all, powers, egos, out, start, libm):
        stop = real(table, lanes, s_all, r_all, on_all, powers, egos, out, start, libm)
        for i in range(start, stop):
            if table[i, kernels.V_ACT] == 2.0:
                seen["in the kernel"] += 1
                seen["off the centre"] += table[i, kernels.V_OFFSET] != 0.0
        if stop < table.shape[0] and table[stop, kernels.V_ACT] == 2.0:
            target = int(out[stop, kernels.O_TARGET])
            end = lanes[target, kernels.L_LENGTH] - lanes[target, kernels.L_VEHICLE_LENGTH] / 2
            seen["copy at a lane's end" if s_all[target, stop] > end else "copy elsewhere"] += 1
        return stop
    monkeypatch.setattr(kernels, "_k_idm_acts", idm_acts)
    monkeypatch.setattr(fastsim.batched, "BATCH_MIN_VEHICLES", 1)
    for name in ("roundabout", "intersection"):
        lockstep(name, "nine", 2, 8, per_frame=True)
    run_scene(controlled_scene, frames=60)
    if kernels._LIBM_EXACT:
        assert seen["in the kernel"] > 200 and seen["off the centre"] > 0, seen
        assert seen["copy at a lane's end"] > 0 and seen["copy elsewhere"] == 0, seen
    else:
        assert seen["in the kernel"] == 0, seen


def test_fma_emulation_is_one_rounding_of_the_exact_value():
    """_fma(a, b, c) against the exact a * b + c in rationals, rounded once (float(Fraction) rounds
    correctly): random operands, and cancellations, where a lone product's rounding would show."""
    rng = np.random.default_rng(8)
    a = rng.normal(0, 1, 3000) * 10.0 ** rng.integers(-8, 9, 3000)
    b = rng.normal(0, 1, 3000) * 10.0 ** rng.integers(-8, 9, 3000)
    c = np.where(np.arange(3000) % 3 == 0, -(a * b), rng.normal(0, 1, 3000) * 10.0 ** rng.integers(-8, 9, 3000))
    c[1::7] = 0.0
    got = fastsim.batched._fma(a, b, c)
    exact = [float(fractions.Fraction(x) * fractions.Fraction(y) + fractions.Fraction(z)) for x, y, z in zip(a.tolist(), b.tolist(), c.tolist())]
    assert got.tobytes() == np.array(exact).tobytes()


def test_dot_rule_gives_numpys_dot_bits():
    """The rule picked at import gives np.dot's bits on fresh 2-vectors (the velocity projections of
    desired_gap), and differs from the plain sum of products on some, so the choice mattered."""
    rng = np.random.default_rng(9)
    angles = rng.uniform(-4, 4, 5000)
    a, b = rng.normal(0, 20, (5000, 2)), np.stack([np.cos(angles), np.sin(angles)], axis=1)
    a[:100] = 0.0  # equal velocities: an exact zero, whose sign np.dot decides (+0.0)
    a[100:200] = -0.0
    got, exact = fastsim.batched._dot(a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    assert exact.all()
    assert got.tobytes() == np.array([np.dot(x, y) for x, y in zip(a, b)]).tobytes()
    if fastsim.batched._DOT_RULE != "unfused":
        assert got.tobytes() != (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]).tobytes()


def test_axis_aligned_lane_coordinates_equal_stock():
    """highway-v0's lanes run along the x axis: their coordinates on floats give local_coordinates' bits
    (signed zeros included); a diagonal lane is not taken."""
    net = envs.make_env("highway", seed=0, accelerate=False).unwrapped.road.network
    rng = np.random.default_rng(10)
    lanes = net.lanes_list() + [StraightLane([0, 0], [0, -50]), StraightLane([3, 2], [-40, 2])]
    points = [rng.uniform(-100, 600, 2) for _ in range(300)] + [np.array([0.0, 0.0]), np.array([-0.0, 4.0]),
                                                               np.array([3.0, -0.0]), np.array([1e-300, 8.0])]
    for lane in lanes:
        axis = fastsim.lanes._axis_aligned(lane)
        assert axis is not None
        for p in points:
            assert strict(fastsim.lanes._axis_coordinates(axis, *p.tolist())) == strict(lane.local_coordinates(p))
    assert fastsim.lanes._axis_aligned(StraightLane([0, 0], [30, 40])) is None
    assert fastsim.lanes._axis_coordinates(fastsim.lanes._axis_aligned(lanes[0]), math.inf, 0.0) is None


def test_sorted_neighbour_search_equals_the_loop(monkeypatch):
    """Lanes crowded with ties (vehicles at a handful of longitudinal positions, two at the same point,
    some on or just beyond a lane's band or ends): every vehicle's front and rear on every lane, by
    bisection, equal the stock loop's, which a huge _SORTED_LANE forces."""
    net = RoadNetwork.straight_road_network(2, length=100.0)
    road = Road(network=net, np_random=np.random.RandomState(0))
    rng = np.random.default_rng(11)
    band = 4.0 / 2 + fastsim.lanes.NEIGHBOUR_MARGIN  # the on_lane test's |lateral| limit on a 4 m lane
    for _ in range(40):
        x = float(rng.choice([-5.0, 10.0, 20.0, 20.0, 35.0, np.nextafter(35.0, 0.0), 100.0 + 5.0]))
        y = float(rng.choice([0.0, 4.0, 1.0, band, np.nextafter(band, 9.0), 4.0 + band]))
        road.vehicles.append(IDMVehicle(road, [x, y], heading=0.0, speed=5.0))
    road.vehicles.append(IDMVehicle(road, [20.0, 0.0], heading=0.0, speed=5.0))  # the same point as others
    fastsim.accelerate_road(road)
    answers, bisected = [], fastsim.frame._SORTED_LANE
    for limit in (bisected, 10**9):
        monkeypatch.setattr(fastsim.frame, "_SORTED_LANE", limit)
        frame = road._frame(fastsim.known._Checks())
        answers.append([tuple(map(id, frame.neighbours_and_gap(v, lane)[:2])) + (frame.neighbours_and_gap(v, lane)[2],)
                        for v in road.vehicles for lane in net.lanes_dict()])
    assert answers[0] == answers[1]
    stock = [tuple(map(id, Road.neighbour_vehicles(road, v, lane))) for v in road.vehicles for lane in net.lanes_dict()]
    assert [answer[:2] for answer in answers[0]] == stock
    assert len(road._frame(fastsim.known._Checks()).on_lane(net.get_lane(("0", "1", 0)))) >= bisected
    assert {type(gap) for answer in answers for *_, gap in answer} == {float, type(None)}


def _fake_tested_run(grid_dir: Path, spec, velocity: float, crashes: int, steps=101_376,
                     eval_returns=(1.0, 1.0), minutes=1.0) -> None:
    """A finished grid run as its files leave it: test.json of 200 episodes and a two-row eval.csv."""
    run_dir = grid_dir / "runs" / spec.name
    run_dir.mkdir(parents=True)
    per_episode = {"velocity": [velocity] * 200, "return": [velocity / 2] * 200, "length": [10] * 200,
                   "early_termination": [True] * crashes + [False] * (200 - crashes)}
    (run_dir / "test.json").write_text(json.dumps({"global_step": steps, "episodes": 200, "train_seed": spec.seed,
                                                   "per_episode": per_episode}))
    for step, eval_return in zip((50_688, 101_376), eval_returns):
        checkpoint.append_row(run_dir / "eval.csv", checkpoint.EVAL_FIELDS, {
            "global_step": step, "episodes": 50, "velocity_mean": velocity * step / 101_376, "velocity_std": 1.0,
            "return_mean": eval_return, "return_std": 0.0, "early_termination_rate": 0.0, "crash_rate": 0.0,
            "length_mean": 10.0, "wall_time_s": 60.0 * minutes * step / 101_376})


def test_the_paper_budget_table_shows_each_tested_long_run_and_names_those_to_come(tmp_path):
    """Each network's one run to the paper's budget: a tested run's row is its test mean ± the sample std over
    its test episodes (ddof 1: one seed has no spread over seeds), with its setting and steps; a part-way run
    (eval.csv, no test.json) and one not committed are named below, not shown as rows."""
    tested, part_way = tmp_path / "tested", tmp_path / "part_way"
    for run_dir in (tested, part_way):
        run_dir.mkdir()
        checkpoint.append_row(run_dir / "eval.csv", checkpoint.EVAL_FIELDS, {"global_step": 1_900_032, "velocity_mean": 9.0})
    velocities = [8.0, 9.0, 10.0, 13.0]
    (tested / "test.json").write_text(json.dumps({"global_step": 3_001_344, "episodes": 4, "per_episode": {
        "velocity": velocities, "return": [18.0, 18.5, 19.0, 17.5], "early_termination": [False, True, False, False]}}))
    (tested / "args.json").write_text(json.dumps({"env": "roundabout", "model": "deepset", "preset": "paper"}))
    text, numbers = comparison.paper_budget_table({"roundabout": {"deepset": tested, "lffds": part_way}})
    row = numbers["roundabout"]["deepset"]
    assert row["velocity"]["mean"] == pytest.approx(10.0)
    assert row["velocity"]["std"] == pytest.approx(np.sqrt(sum((v - 10.0) ** 2 for v in velocities) / 3))  # ddof 1
    assert row["early_termination"]["mean"] == pytest.approx(25.0) and list(numbers["roundabout"]) == ["deepset"]
    assert "| roundabout | DeepSet | `paper` | 3,001,344 | 4 | 10.00 ± 2.16 | 9.77 ± 3.06 | 18.25 ± 0.65 |" in text, text
    assert text.rstrip().endswith("Still to come: roundabout LFFDS (part-way: 1,900,032 steps in its eval.csv); "
                                  "roundabout Ego-attention (no run committed yet); roundabout DecisionPerceiver (no run committed yet)."), text


def test_the_comparison_states_the_fixed_policies_for_scale_from_floors_json(tmp_path):
    """A network that learned only full throttle must be recognisable beside the tables: the README's
    results block quotes bench/floors.py's keep-lane and always-faster rows, from the file."""
    rows = [{"env": "intersection", "policy": "always faster", "velocity_mean": 8.7204, "early_termination_rate": 0.495},
            {"env": "intersection", "policy": "keep lane", "velocity_mean": 8.7204, "early_termination_rate": 0.495},
            {"env": "intersection", "policy": "random", "velocity_mean": 5.8, "early_termination_rate": 0.5},
            {"env": "roundabout", "policy": "keep lane", "velocity_mean": 7.866, "early_termination_rate": 0.205}]
    (tmp_path / "floors.json").write_text(json.dumps({"rows": rows}))
    assert comparison.floors_sentence(tmp_path / "floors.json") == (
        "For scale, fixed policies (`bench/results/floors.json`, test seeds from 20000): intersection keep lane "
        "and always faster 8.72 m/s at 49.5 %; roundabout (11 s) keep lane 7.87 m/s at 20.5 %.")
    # rows of the paper's 20 s roundabout are not those of the 11 s runs, and are read for them alone
    rows.append({"env": "roundabout", "duration": 20, "policy": "keep lane", "velocity_mean": 8.5,
                 "early_termination_rate": 0.3})
    (tmp_path / "floors.json").write_text(json.dumps({"rows": rows}))
    assert comparison.floors_sentence(tmp_path / "floors.json").endswith("roundabout (11 s) keep lane 7.87 m/s at 20.5 %.")
    assert comparison.floors_sentence(tmp_path / "floors.json", envs.DURATION).endswith(
        "; roundabout keep lane 8.50 m/s at 30.0 %.")
    assert comparison.floors_sentence(tmp_path / "none.json") == ""
    readme = (ROOT / "README.md").read_text()
    durations = comparison.comparison_cells(ROOT / "bench/results/tables", grid.BUDGETS["tables"],
                                            comparison.ROUNDABOUT_GRID)[1]  # the README's: Table III at 20 s
    committed = comparison.floors_sentence(durations=durations)
    assert "always faster 8.72 m/s at 49.5 %" in committed and " ".join(readme.split()).count(committed) == 1


def test_the_comparison_names_the_runs_whose_test_is_a_fixed_policys_episode_for_episode(tmp_path):
    """A network that learned only full throttle plays exactly what bench/floors.py's fixed policy plays
    on the same test seeds: comparison.py finds such runs by the digest of their test episodes."""
    grid_dir = tmp_path / "tables"
    throttle = grid.RunSpec("intersection", "ego_attention", seed=1)
    steps = dict(steps=201_216)  # the intersection's 2e5
    _fake_tested_run(grid_dir, throttle, velocity=8.7, crashes=100, **steps)
    _fake_tested_run(grid_dir, grid.RunSpec("intersection", "deepset", seed=1), velocity=8.7, crashes=99, **steps)
    _fake_tested_run(grid_dir, grid.RunSpec("intersection", "lffds", seed=0), velocity=8.7, crashes=100, **steps)
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "lffds", seed=1, preset="paper"), velocity=0.2, crashes=0)
    digest = lambda spec: floors.episodes_digest(  # noqa: E731
        json.loads((grid_dir / "runs" / spec.name / "test.json").read_text())["per_episode"])
    rows = [{"env": "intersection", "policy": policy, "train_seed": 1, "episodes": 200, "digest": digest(throttle)}
            for policy in ("keep lane", "always faster")]  # the same episodes, at the intersection
    paper = grid.RunSpec("roundabout", "lffds", seed=1, preset="paper")
    rows += [{"env": "roundabout", "policy": "stop and wait", "train_seed": 1, "episodes": 200, "digest": digest(paper)}]
    (tmp_path / "floors_by_seed.json").write_text(json.dumps({"rows": rows}))
    cells = comparison.finished_runs(grid_dir, grid.BUDGETS["tables"])
    found = comparison.fixed_policy_runs(cells, tmp_path / "floors_by_seed.json")
    # DeepSet differs in one episode; LFFDS seed 0 has the same outcomes but seed 1's test seeds are not its own
    assert [(r["env"], r["model"], r["seed"]) for r in found["runs"]] == [
        ("intersection", "ego_attention", 1), ("roundabout", "lffds", 1)]
    assert comparison.fixed_policy_sentence(found) == (
        "Runs whose test is a fixed policy's, episode for episode (`bench/results/floors_by_seed.json`, "
        "checked on intersection (seed 1), roundabout (seed 1)): intersection Ego-attention seed 1 (keep lane, "
        "always faster); "
        "roundabout at the paper's settings LFFDS seed 1 (stop and wait).")
    assert comparison.fixed_policy_runs(cells, tmp_path / "none.json") == {}
    # a row counts at its own episode length: these 11 s roundabout rows say nothing of 20 s runs
    twenty = comparison.fixed_policy_runs(cells, tmp_path / "floors_by_seed.json", {**comparison.TABLES_DURATIONS,
                                                                                    "roundabout": 20})
    assert [r["env"] for r in twenty["runs"]] == ["intersection"] and twenty["checked"] == ["intersection"]
    assert comparison.fixed_policy_sentence({"checked": ["highway"], "runs": []}).endswith("checked on highway): none.")
    assert comparison.fixed_policy_sentence({"checked": ["highway", "roundabout"], "runs": [],
                                             "seeds": {"highway": [0, 1, 2], "roundabout": [0, 3]}}).endswith(
        "checked on highway (seeds 0-2), roundabout (seeds 0, 3)): none.")
    # a digest tells one changed bit
    episodes = {"velocity": [8.7, 8.8], "return": [1.0, 2.0], "length": [10, 12], "early_termination": [True, False]}
    nudged = {**episodes, "velocity": [8.7, float(np.nextafter(8.8, 9.0))]}
    assert floors.episodes_digest(episodes) == floors.episodes_digest(
        {k: np.array(v) for k, v in episodes.items()}) != floors.episodes_digest(nudged)


def test_comparison_tables_give_seed_means_and_stds_beside_the_papers_values(tmp_path):
    grid_dir = tmp_path / "tables"
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "deepset", seed=0), velocity=8.0, crashes=10, minutes=20)  # 5 %
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "deepset", seed=1), velocity=10.0, crashes=0, minutes=40)
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "decision_perceiver", seed=0), velocity=9.5, crashes=2,
                     minutes=30)
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "lffds", seed=0, preset="paper"), velocity=3.0, crashes=0,
                     minutes=10)
    _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "lffds", seed=1), velocity=7.0, crashes=0, steps=50_000,
                     minutes=1000)
    # one run in three cells (main, nine actions, M = 10), timed once
    _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", seed=0), velocity=28.0, crashes=0,
                     minutes=90)
    result = _run_script("bench/comparison.py", "--grid", grid_dir, "--roundabout-grid", "none", "--own-best", "none",
                         timeout=120)
    assert result.returncode == 0, result.stderr
    numbers = json.loads((grid_dir / "comparison.json").read_text())
    main = numbers["main/roundabout"]
    assert list(main) == ["deepset", "decision_perceiver"]  # the unfinished LFFDS run is left out
    # ± is the sample std across seeds (ddof 1): of 8 and 10, sqrt(2)
    assert main["deepset"]["velocity"] == {"mean": 9.0, "std": pytest.approx(math.sqrt(2)), "per_seed": [8.0, 10.0]}
    assert main["deepset"]["early_termination"]["mean"] == pytest.approx(2.5)
    assert main["deepset"]["early_termination"]["std"] == pytest.approx(2.5 * math.sqrt(2))
    assert numbers["paper-settings/roundabout"]["lffds"]["velocity"]["mean"] == 3.0
    # training wall time per scenario: the finished runs' last wall_time_s, the unfinished LFFDS run left out
    assert numbers["training_minutes"]["roundabout"] == pytest.approx(
        {"runs": 4, "min": 10.0, "median": 25.0, "max": 40.0, "total_h": 100 / 60})
    assert numbers["training_minutes"]["highway"]["runs"] == 1
    assert comparison.training_times_sentence(numbers["training_minutes"]).endswith(
        "highway 1 run, 90 min, 1.5 h; roundabout 4 runs, 10-40 min (median 25), 1.7 h; 3.2 h in all.")
    assert comparison.training_times_sentence({}) == ""
    table = (grid_dir / "comparison.md").read_text()
    # DecisionPerceiver is faster and crashes less (1.0 % against 2.5 %): bold; DeepSet second, underlined;
    # the paper's value beside each
    assert "| DeepSet | 2 | <u>9.00</u> ± 1.41 | 9.77 ± 3.06 | <u>4.50</u> ± 0.71 | 17.90 ± 2.62 | " \
           "<u>2.5</u> ± 3.5 | 5.4 ± 2.3 |" in table, table
    assert "| DecisionPerceiver | 1 | **9.50** | 9.95 ± 2.92 |" in table, table  # one seed: no spread shown
    assert "**roundabout at the paper's settings, highway-env's own 11 s episode (the paper's is 20 s)**" in table
    ablations = (grid_dir / "ablations.md").read_text()  # the highway run is also nine actions' and M = 10's one seed
    assert "| nine | 1 | 28.00 | 14.00 | 0.0 |" in ablations and "| 10 | 1 | 28.00 |  | 0.0 |" in ablations, ablations
    assert (grid_dir / "fig3_velocity.png").stat().st_size > 10_000


def test_table_three_reads_the_20_second_grid_in_place_of_the_tables_grids_11_second_roundabout(tmp_path):
    """With the paper's 20 s roundabout grid (5 seeds at the paper's settings), Table III, its claims and
    Fig. 3's roundabout come from it: the tables grid's 11 s roundabout cells are not read, a claim waits
    for 5 seeds, the 3e6-step runs join Fig. 3 as their own panel; a run of another episode length in the
    20 s grid is a clear error."""
    tables, twenty = tmp_path / "tables", tmp_path / "tables_20s"
    _fake_tested_run(tables, grid.RunSpec("roundabout", "deepset", seed=0), velocity=3.0, crashes=0)
    _fake_tested_run(tables, grid.RunSpec("roundabout", "lffds", seed=0, preset="paper"), velocity=3.0, crashes=0)
    for model in grid.MODELS:
        for seed in range(4 if model == "lffds" else 5):
            spec = grid.RunSpec("roundabout", model, seed=seed)
            _fake_tested_run(twenty, spec, velocity=9.0 + seed / 10, crashes=seed)
            (twenty / "runs" / spec.name / "args.json").write_text(json.dumps(
                {"env": "roundabout", "model": model, "duration": 20, "preset": "paper", "seed": seed}))
    budget = grid.BUDGETS["tables"]
    found = comparison.results(tables, budget, twenty, long_runs=True)  # the main command: the committed one
    assert found["durations"]["roundabout"] == 20 and found["seeds"]["roundabout"] == 5
    assert set(found["numbers"]) == {"main/roundabout"}  # no 11 s cell, no paper-settings cell
    rows = found["numbers"]["main/roundabout"]
    assert rows["deepset"]["velocity"]["per_seed"] == pytest.approx([9.0, 9.1, 9.2, 9.3, 9.4])
    assert rows["lffds"]["seeds"] == 4
    assert "**roundabout, the paper's settings**" in found["table"] and "11 s" not in found["table"]
    early = next(c for c in found["claims"] if c["claim"].startswith("DecisionPerceiver terminates early"))
    assert early["verdict"] == "not testable yet" and "LFFDS (4 of 5 seeds)" in early["why"]
    assert "judged on highway-env's own" not in early["claim"]
    # the 3e6-step runs: the main command's curve is DecisionPerceiver's, a panel of its own
    long = comparison.long_roundabout_cells({"decision_perceiver": ROOT / "bench/results/main_command",
                                             "deepset": tmp_path / "not run"})
    assert list(long) == [("3e6", "roundabout", "decision_perceiver")]
    assert comparison.plot_fig3({**found["cells"], **long}, tmp_path / "fig3.png", found["durations"]).is_file()
    # each 3e6 claim waits for the long runs of the networks it names, then judges one run per network
    steady_claim = "Ego-attention and DecisionPerceiver reach a steady state at 1.5e6 steps"
    constant_claim = "At the paper's settings DeepSet and LFFDS keep a nearly constant velocity through training"
    top_claim = "DecisionPerceiver and Ego-attention reach the highest and second-highest velocities at 3e6 steps"
    waits = "waiting for the tested 3e6-step runs of {} (train.py's defaults on the roundabout, one seed, `--model` each)"

    def judge(long_runs):
        return {c["claim"]: c for c in paper_claims.claims(found["numbers"], {**found["cells"], **long_runs}, budget,
                                                          None, found["durations"], found["seeds"])}
    claims_now = judge({("3e6", "roundabout", "decision_perceiver"): [ROOT / "bench/results/main_command"]})
    assert {claim: claims_now[claim]["why"] for claim in (steady_claim, constant_claim, top_claim)} == {
        steady_claim: waits.format("Ego-attention"), constant_claim: waits.format("DeepSet, LFFDS"),
        top_claim: waits.format("DeepSet, LFFDS, Ego-attention")}
    rng = np.random.default_rng(0)
    long = {}
    for model, test_velocity, trend in (("deepset", 9.0, 0.0), ("lffds", 9.0, 1.0), ("ego_attention", 9.8, 0.0),
                                        ("decision_perceiver", 10.0, 0.0)):
        run_dir = tmp_path / "long" / model
        run_dir.mkdir(parents=True)
        for k in range(1, 31):  # 30 evaluations to 3e6 steps; LFFDS rises by 1 m/s per 1e6 steps
            checkpoint.append_row(run_dir / "eval.csv", checkpoint.EVAL_FIELDS, {
                "global_step": 100_000 * k, "velocity_mean": 9.0 + trend * k / 10 + rng.normal(0, 0.05)})
        (run_dir / "test.json").write_text(json.dumps({"per_episode": {
            "velocity": (test_velocity + rng.normal(0, 0.5, 500)).tolist()}}))
        long[("3e6", "roundabout", model)] = [run_dir]
    # Ego-attention's run not yet tested (part-way: no test.json): the claim of DeepSet and LFFDS is judged
    (tmp_path / "long" / "ego_attention" / "test.json").rename(tmp_path / "long" / "ego_attention" / "later.json")
    judged = judge(long)
    assert [judged[claim]["verdict"] for claim in (steady_claim, constant_claim, top_claim)] == [
        "not testable yet", "contradicted", "not testable yet"]
    assert judged[top_claim]["why"] == waits.format("Ego-attention")
    (tmp_path / "long" / "ego_attention" / "later.json").rename(tmp_path / "long" / "ego_attention" / "test.json")
    judged = judge(long)
    assert judged[steady_claim]["verdict"] == "confirmed"
    ego_from_steady = [float(r["velocity_mean"]) for r in checkpoint.read_rows(tmp_path / "long/ego_attention/eval.csv")
                       if float(r["global_step"]) >= 1.5e6]  # the level it is steady at, beside the difference
    assert len(ego_from_steady) == 16 and f"at {np.mean(ego_from_steady):.2f} m/s on average" in judged[steady_claim]["ours"]
    constant = judged[constant_claim]
    assert constant["verdict"] == "contradicted" and "velocity LFFDS, later − earlier evaluations: +1.49 m/s" in constant["ours"]
    top = judged[top_claim]
    assert top["verdict"] == "confirmed" and top["ours"].startswith("velocity DecisionPerceiver − DeepSet: +0.96 m/s")
    # the CLI finds the 20 s grid beside --grid (GRID_20s) by itself
    result = _run_script("bench/comparison.py", "--grid", tables, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "**roundabout, the paper's settings**" in (tables / "comparison.md").read_text()
    # without the 20 s grid the tables grid's own roundabout is read, labelled 11 s
    alone = comparison.results(tables, budget)
    assert alone["durations"]["roundabout"] == 11 and "main/roundabout" in alone["numbers"]
    spec = grid.RunSpec("roundabout", "deepset", seed=0)
    (twenty / "runs" / spec.name / "args.json").write_text(json.dumps({"env": "roundabout", "model": "deepset"}))
    with pytest.raises(ValueError, match="a 11 s roundabout run in the paper's 20 s grid"):
        comparison.results(tables, budget, twenty)


def test_the_roundabouts_own_best_is_a_table_beside_table_iii_and_judges_no_claim(tmp_path):
    """On the roundabout each network's own best (bench/own_best.py, the same candidates) is a check: a table
    of its own after Table III, named a check, while Table III and the roundabout's claims keep the paper's
    settings, the same verdicts with or without it."""
    tables, twenty, out = tmp_path / "tables", tmp_path / "tables_20s", tmp_path / "own_best"
    for model in grid.MODELS:  # Table III: the paper's settings, 5 seeds
        for seed in range(5):
            spec = grid.RunSpec("roundabout", model, seed=seed)
            _fake_tested_run(twenty, spec, velocity=9.0 + seed / 10, crashes=seed, eval_returns=(10.0, 10.0))
            (twenty / "runs" / spec.name / "args.json").write_text(json.dumps(
                {"env": "roundabout", "model": model, "duration": 20, "preset": "paper", "seed": seed}))
        for preset in ("short-horizon", "highway"):  # DeepSet's best: short-horizon, where it is fast
            best = model == "deepset" and preset == "short-horizon"
            _fake_tested_run(own_best.candidate_dir(out, "roundabout", preset, tables, twenty),
                             grid.RunSpec("roundabout", model, seed=0), velocity=12.0 if best else 5.0, crashes=0,
                             eval_returns=(20.0, 20.0) if best else (5.0, 5.0))
    for seed in (1, 2, 3, 4):
        _fake_tested_run(own_best.seed_folder(out, "roundabout", "short-horizon", seed, tables, twenty),
                         grid.RunSpec("roundabout", "deepset", seed=seed), velocity=12.0, crashes=0,
                         eval_returns=(20.0, 20.0))
    budget = grid.BUDGETS["tables"]
    found = comparison.results(tables, budget, twenty, own_best_dir=out)
    assert found["chosen"]["roundabout"] == {"deepset": "short-horizon", "lffds": "paper", "ego_attention": "paper",
                                             "decision_perceiver": "paper"}
    title = ("**roundabout, each network at its own best setting (chosen on evaluation episodes; a check: Table III "
             "and its claims keep the paper's settings)**")
    assert found["table"].index("**roundabout, the paper's settings**") < found["table"].index(title)
    assert "| DeepSet (`short-horizon`) | 5 | **12.00** ± 0.00 |" in found["table"]
    assert found["numbers"]["main/roundabout"]["deepset"]["velocity"]["mean"] == pytest.approx(9.2)
    without = comparison.results(tables, budget, twenty)
    assert title not in without["table"]
    roundabout = [c for c in found["claims"] if c["scenario"] == "roundabout"]
    assert roundabout and roundabout == [c for c in without["claims"] if c["scenario"] == "roundabout"]


def test_the_highway_claims_are_judged_on_each_networks_own_best_rows_beside_the_shared_presets(tmp_path):
    """With bench/own_best.py's runs, Table I gets a row per network at the setting its evaluation returns
    chose (named in the row), beside the shared preset's table, and the highway claims are judged on those
    rows; while a chosen setting lacks seeds the claim waits and says the shared preset's verdict meanwhile."""
    tables, out = tmp_path / "tables", tmp_path / "own_best"
    budget = grid.BUDGETS["tables"]
    for model in grid.MODELS:  # the shared preset (highway): DecisionPerceiver far ahead
        for seed in (0, 1, 2):
            _fake_tested_run(tables, grid.RunSpec("highway", model, seed=seed),
                             velocity=(30.0 if model == "decision_perceiver" else 22.0) + seed / 10,
                             crashes=0 if model == "decision_perceiver" else 20, eval_returns=(10.0, 10.0))
        for preset in ("paper", "short-horizon"):  # DeepSet's best is the paper's settings, where it is fast
            fast = model == "deepset" and preset == "paper"
            _fake_tested_run(own_best.candidate_dir(out, "highway", preset, tables),
                             grid.RunSpec("highway", model, seed=0), velocity=31.0 if fast else 20.0, crashes=0,
                             eval_returns=(20.0, 20.0) if fast else (5.0, 5.0))
    found = comparison.results(tables, budget, own_best_dir=out)
    assert found["chosen"]["highway"] == {"deepset": "paper", "lffds": "highway", "ego_attention": "highway",
                                          "decision_perceiver": "highway"}
    assert found["numbers"]["own-best/highway"]["deepset"]["seeds"] == 1  # seeds 1-2 of its choice not run yet
    assert "| DeepSet (`paper`) | 1 |" in found["table"] and "at its own best setting" in found["table"]
    gains = next(c for c in found["claims"] if c["claim"].startswith("DecisionPerceiver gains 6.2 %"))
    assert gains["verdict"] == "not testable yet"
    assert gains["why"].startswith("waiting for DecisionPerceiver (3 of 5 seeds), DeepSet (1 of 5 seeds), "
                                   "LFFDS (3 of 5 seeds); meanwhile")
    assert "meanwhile at the shared preset: confirmed, velocity DecisionPerceiver − DeepSet: +8.00 m/s" in gains["why"]
    # DeepSet's chosen setting on all five seeds, faster than DecisionPerceiver, whose own best is the tables
    # grid's preset: its seeds 3-4 beside the candidates, the tables grid keeping its seeds 0-2
    for seed in (1, 2, 3, 4):
        _fake_tested_run(own_best.seed_folder(out, "highway", "paper", seed, tables), grid.RunSpec("highway", "deepset",
                         seed=seed), velocity=31.0 + seed / 10, crashes=0, eval_returns=(20.0, 20.0))
    for model, seed in [(m, s) for m in ("lffds", "ego_attention", "decision_perceiver") for s in (3, 4)]:
        assert own_best.seed_folder(out, "highway", "highway", seed, tables) == out / "highway" / "highway"
        _fake_tested_run(out / "highway" / "highway", grid.RunSpec("highway", model, seed=seed),
                         velocity=(30.0 if model == "decision_perceiver" else 22.0) + seed / 10,
                         crashes=0 if model == "decision_perceiver" else 20, eval_returns=(10.0, 10.0))
    found = comparison.results(tables, budget, own_best_dir=out)
    assert found["numbers"]["own-best/highway"]["decision_perceiver"]["train_seeds"] == [0, 1, 2, 3, 4]
    gains = next(c for c in found["claims"] if c["claim"].startswith("DecisionPerceiver gains 6.2 %"))
    assert gains["verdict"] == "contradicted" and "velocity DecisionPerceiver − DeepSet: -1.00 m/s" in gains["ours"]
    assert found["numbers"]["main/highway"]["decision_perceiver"]["seeds"] == 3  # the shared rows: the tables grid
    # without own_best_dir the shared rows judge, as before
    shared = comparison.results(tables, budget)
    assert next(c for c in shared["claims"] if c["claim"].startswith("DecisionPerceiver gains 6.2 %"))["verdict"] == \
        "confirmed"


def test_the_5e5_steps_claim_is_judged_on_the_1e6_step_highway_runs_evaluations(tmp_path):
    """"Ego-attention needs 5e5 steps to match DecisionPerceiver": the first evaluation at which Ego-attention
    reaches the lower end of the 95 % interval of DecisionPerceiver's evaluations, on the 1e6-step runs;
    confirmed where the interval of that step (over the evaluations' noise) lies in 4e5-6e5 steps; waiting
    until both runs are tested."""
    def long_run(name, velocities, tested=True, std=0.0):
        """std: each evaluation's std over its 200 episodes (0: the redrawn curves are the curve itself)."""
        run_dir = tmp_path / name
        run_dir.mkdir()
        for k, velocity in enumerate(velocities, 1):
            checkpoint.append_row(run_dir / "eval.csv", checkpoint.EVAL_FIELDS,
                                  {"global_step": 100_000 * k, "episodes": 200, "velocity_mean": velocity,
                                   "velocity_std": std})
        if tested:
            (run_dir / "test.json").write_text("{}")
        return [run_dir]
    claim = "Ego-attention needs 5e5 steps to match DecisionPerceiver"
    dp = long_run("dp", [28.6, 29.3, 29.2, 29.4, 29.5, 29.5, 29.4, 29.6, 29.7, 29.7])  # interval low 29.16
    for ego, verdict, text in (([22.0, 24.0, 27.0, 28.0, 29.2, 29.5, 29.6, 29.6, 29.7, 29.7], "confirmed", "at 500,000 steps"),
                               ([22.0, 29.3, 29.4, 29.5, 29.5, 29.6, 29.6, 29.6, 29.7, 29.7], "contradicted", "at 200,000 steps"),
                               ([22.0] * 10, "contradicted", "never reaches")):
        cells = {("1e6", "highway", "decision_perceiver"): dp,
                 ("1e6", "highway", "ego_attention"): long_run(f"ego{verdict}{len(text)}", ego)}
        judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == claim)
        assert judged["verdict"] == verdict and text in judged["ours"] and "29.16 m/s" in judged["ours"], judged
    # noisy evaluations: the step at which it gets there moves, its interval reaching outside 4e5-6e5
    cells[("1e6", "highway", "ego_attention")] = long_run("ego_noisy", [22.0, 24.0, 27.0, 28.0, 29.2, 29.5, 29.6,
                                                                       29.6, 29.7, 29.7], std=6.0)
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == claim)
    interval = re.search(r"at 500,000 steps \[([\d,]+), ([\d,]+)\]", judged["ours"])
    first, last = (float(x.replace(",", "")) for x in interval.groups())
    assert first <= 5e5 <= last and (first < 4e5 or last > 6e5) and judged["verdict"] == "inconclusive", judged
    cells[("1e6", "highway", "ego_attention")] = long_run("unfinished", [22.0, 22.1], tested=False)
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == claim)
    assert judged["verdict"] == "not testable yet" and "1e6-step run of Ego-attention" in judged["why"]
    # "DeepSet and LFFDS converge slower than Ego-attention": the first evaluation reaching the lower end of
    # the interval of a run's last 5; later than Ego-attention's for both, confirmed
    slower = "DeepSet and LFFDS converge slower than Ego-attention"
    cells = {("1e6", "highway", "ego_attention"): long_run("ego_fast", [25.0, 28.0, 29.0, 29.1, 29.0, 29.2, 29.1, 29.0, 29.1, 29.2]),
             ("1e6", "highway", "deepset"): long_run("ds", [22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 27.5, 27.6, 27.5, 27.6]),
             ("1e6", "highway", "lffds"): long_run("lf", [22.0, 23.0, 24.0, 26.0, 27.0, 27.4, 27.6, 27.5, 27.6, 27.5])}
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == slower)
    assert judged["verdict"] == "confirmed" and judged["ours"].startswith("Ego-attention converges at 400,000 steps")
    assert "DeepSet converges at 700,000 steps" in judged["ours"], judged["ours"]
    cells[("1e6", "highway", "lffds")] = long_run("lf_fast", [27.0] + [27.5] * 9)
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == slower)
    assert judged["verdict"] == "contradicted" and "LFFDS converges at 200,000 steps" in judged["ours"]
    # with the evaluations' noise: the step's interval, recomputed here draw by draw (the claims redraw each
    # network's curve from a generator seeded with its index in grid.MODELS), holds 0: inconclusive
    ds_velocities = [22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 27.5, 27.6, 27.5, 27.6]
    ego_velocities = [25.0, 28.0, 29.0, 29.1, 29.0, 29.2, 29.1, 29.0, 29.1, 29.2]
    cells[("1e6", "highway", "deepset")] = long_run("ds_noisy", ds_velocities, std=20.0)
    cells[("1e6", "highway", "ego_attention")] = long_run("ego_noisy_too", ego_velocities, std=2.0)
    cells[("1e6", "highway", "lffds")] = long_run("lf_slow", [22.0] * 5 + [27.5] * 5)
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == slower)

    def first_converged(curve):
        low = intervals.mean_interval(curve[-5:])[1]
        return next(100_000 * k for k, v in enumerate(curve, 1) if v >= low)
    def redrawn(model, velocities, std):
        z = np.random.default_rng(grid.MODELS.index(model)).standard_normal((4000, len(velocities)))
        return np.array(velocities) + z * std / np.sqrt(200)
    ego_steps = [first_converged(ego) for ego in redrawn("ego_attention", ego_velocities, 2.0)]
    for name, steps, text in (
            ("DeepSet", [first_converged(ds) for ds in redrawn("deepset", ds_velocities, 20.0)],
             f"700,000 steps ({intervals.mean_interval(ds_velocities[-5:])[1]:.2f} m/s), later by +300,000"),
            ("LFFDS", [600_000] * 4000, "600,000 steps (27.50 m/s), later by +200,000")):
        later = np.subtract(steps, ego_steps)
        first, last = np.quantile(later, 0.025, method="lower"), np.quantile(later, 0.975, method="higher")
        assert f"{name} converges at {text} [{first:+,.0f}, {last:+,.0f}]" in judged["ours"], judged["ours"]
    assert first == 0 and "[-" in judged["ours"]  # both intervals hold 0
    assert judged["verdict"] == "inconclusive" and "4,000 redrawn curves" in judged["why"], judged
    del cells[("1e6", "highway", "deepset")]
    judged = next(c for c in paper_claims.claims({}, cells, grid.BUDGETS["tables"]) if c["claim"] == slower)
    assert judged["verdict"] == "not testable yet" and "1e6-step run of DeepSet" in judged["why"]


def test_t_quantiles_and_intervals_match_reference_values():
    """Student's t quantiles against the printed table; Welch's interval against the pooled t interval it
    equals for equal sizes and variances; the point claim's interval by hand."""
    for df, printed in ((1, 12.7062), (2, 4.3027), (4, 2.7764), (10, 2.2281), (30, 2.0423), (1000, 1.9623)):
        assert intervals.t_quantile(0.975, df) == pytest.approx(printed, abs=2e-4), df
    assert intervals.t_quantile(0.95, 3) == pytest.approx(2.3534, abs=2e-4)
    # equal n and variance: Welch's df = 2n - 2, se = sqrt(2 s^2 / n); here diff -1, se sqrt(2/3), df 4
    difference, low, high = intervals.welch_interval([1.0, 2.0, 3.0], [2.0, 3.0, 4.0])
    half = 2.7764451 * math.sqrt(2 / 3)
    assert (difference, low, high) == pytest.approx((-1.0, -1.0 - half, -1.0 + half), abs=1e-6)
    # unequal variances: Welch-Satterthwaite's df, by hand
    a, b = [27.0, 28.0, 29.0, 30.0], [20.0, 26.0]
    va, vb = np.var(a, ddof=1) / 4, np.var(b, ddof=1) / 2
    df = (va + vb) ** 2 / (va ** 2 / 3 + vb ** 2 / 1)
    half = intervals.t_quantile(0.975, df) * math.sqrt(va + vb)
    assert intervals.welch_interval(a, b) == pytest.approx((5.5, 5.5 - half, 5.5 + half))
    assert intervals.welch_interval([5.0, 5.0], [4.0, 4.0]) == (1.0, 1.0, 1.0)  # no spread: the point
    assert intervals.mean_interval([27.8, 28.0, 28.2]) == pytest.approx(
        (28.0, 28.0 - 4.30265 * 0.2 / math.sqrt(3), 28.0 + 4.30265 * 0.2 / math.sqrt(3)), abs=1e-4)
    assert [intervals.direction_verdict(lo, hi) for lo, hi in ((0.1, 2), (-2, -0.1), (-1, 1), (0.0, 1))] == [
        "confirmed", "contradicted", "inconclusive", "inconclusive"]
    assert intervals.combined_verdict(["confirmed", "confirmed"]) == "confirmed"
    assert intervals.combined_verdict(["confirmed", "inconclusive"]) == "inconclusive"
    assert intervals.combined_verdict(["inconclusive", "contradicted", "confirmed"]) == "contradicted"
    # a step's interval over redrawn curves: the central 95 % as two of the draws (of 40: the 1st and the 40th,
    # positions 0.975 and 38.025 rounded outwards), inf kept for a curve that never got there
    assert intervals.draws_interval(np.arange(1.0, 41.0)) == (1.0, 40.0)
    assert intervals.draws_interval(np.arange(1.0, 81.0)) == (2.0, 79.0)  # positions 1.975 and 77.025
    assert intervals.draws_interval([3.0] * 39 + [np.inf]) == (3.0, np.inf)
    # each evaluation redrawn around its mean with its episodes' standard error, std / sqrt(episodes)
    curves = intervals.redrawn_curves([20.0, 25.0], [4.0, 0.0], [100, 200], np.random.default_rng(0))
    assert curves.shape == (intervals.DRAWS, 2) and np.all(curves[:, 1] == 25.0)
    assert curves[:, 0].mean() == pytest.approx(20.0, abs=0.02) and curves[:, 0].std() == pytest.approx(0.4, rel=0.05)


def test_the_claims_are_judged_only_on_full_cells_and_by_their_stated_rules(tmp_path):
    grid_dir = tmp_path / "tables"
    for seed in (0, 1, 2):
        # roundabout: DecisionPerceiver never terminates early, LFFDS is faster: every part confirmed
        for model, velocity, crashes in (("deepset", 10.0, 10), ("lffds", 10.1, 10), ("ego_attention", 9.0, 4),
                                         ("decision_perceiver", 9.9, 0)):
            _fake_tested_run(grid_dir, grid.RunSpec("roundabout", model, seed=seed), velocity=velocity, crashes=crashes)
        # highway: 27.8, 28.0, 28.2 m/s; 28.5 lies above the interval 28.0 ± 0.50: contradicted
        _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", seed=seed),
                         velocity=27.8 + 0.2 * seed, crashes=0)
        _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "deepset", seed=seed, preset="paper"), velocity=1.0, crashes=0)
        _fake_tested_run(grid_dir, grid.RunSpec("roundabout", "lffds", seed=seed, preset="paper"), velocity=4.0, crashes=0)
    _fake_tested_run(grid_dir, grid.RunSpec("highway", "ego_attention", seed=0), velocity=29.0, crashes=0)
    result = _run_script("bench/comparison.py", "--grid", grid_dir, "--roundabout-grid", "none", "--own-best", "none",
                         timeout=120)
    assert result.returncode == 0, result.stderr
    claims = json.loads((grid_dir / "comparison.json").read_text())["claims"]
    verdicts = [(c["scenario"], c["verdict"]) for c in claims]
    assert verdicts == [("highway", "contradicted")] + [("highway", "not testable yet")] * 4 + [
        ("intersection", "not testable yet")] * 2 + [("roundabout", "confirmed")] + [
        ("roundabout", "not testable yet")] * 3 + [  # the 3e6 claims: no long run here
        ("highway", "not testable yet")] * 4 + [("all three", "not testable yet")] * 2, verdicts
    assert claims[0]["ours"].startswith("28.00 m/s [27.50, 28.50]") and "outside" in claims[0]["why"]
    assert claims[1]["why"].startswith("waiting for the tested 1e6-step run of DecisionPerceiver, Ego-attention")
    assert claims[2]["why"].startswith("waiting for the tested 1e6-step run of Ego-attention, DeepSet, LFFDS")
    assert claims[3]["why"].startswith("waiting for DeepSet (0 of 3 seeds), LFFDS (0 of 3 seeds), Ego-attention "
                                       "(1 of 3 seeds)")  # the full cell is not waited for
    assert claims[7]["ours"] == ("early termination DecisionPerceiver − DeepSet: -5.0 % [-5.0, -5.0]; "
                                 "early termination DecisionPerceiver − LFFDS: -5.0 % [-5.0, -5.0]; "
                                 "velocity LFFDS − DecisionPerceiver: +0.20 m/s [+0.20, +0.20]")
    assert "highway-env's own 11 s roundabout" in claims[7]["claim"]  # the tables' roundabout is the 11 s one
    assert claims[-1]["why"].startswith("waiting for DeepSet (highway) (0 of 3 seeds)")
    table = (grid_dir / "claims.md").read_text()
    assert "| roundabout | DecisionPerceiver terminates early less often" in table and "| **confirmed**: " in table


def _claim_row(velocity, spread=0.0, early=0.0, ret=1.0, seeds=3):
    """A cell's numbers as comparison.cell_numbers gives them (early termination in %): seed means spread
    evenly by ±spread around the velocity (3 seeds: v - spread, v, v + spread)."""
    offsets = np.linspace(-spread, spread, seeds) if seeds > 1 else np.zeros(1)
    velocities = (velocity + offsets).tolist()
    return {"seeds": seeds, "velocity": {"mean": velocity, "std": float(np.std(velocities, ddof=1)) if seeds > 1 else 0.0,
                                         "per_seed": velocities},
            "return": {"mean": ret, "std": 0.0, "per_seed": [ret] * seeds},
            "early_termination": {"mean": early, "std": 0.0, "per_seed": [early] * seeds}}


def _claim(numbers: dict, claim_start: str, cells=None, budget=None, fixed=None) -> dict:
    judged = paper_claims.claims(numbers, cells or {}, budget or grid.BUDGETS["tables"], fixed)
    return next(c for c in judged if c["claim"].startswith(claim_start))


def _claim_verdict(numbers: dict, claim_start: str, cells=None, budget=None) -> str:
    return _claim(numbers, claim_start, cells, budget)["verdict"]


def test_each_claims_rule_decides_at_its_boundary(tmp_path):
    """Every claim's rule, on hand-made cells either side of its line: an interval that holds 0 or the
    paper's point, one part of a claim that fails alone, a cell one seed short, the claims the runs
    cannot test whatever they hold."""
    R, dp, ego, ds, lf = _claim_row, "decision_perceiver", "ego_attention", "deepset", "lffds"
    first = "DecisionPerceiver drives at 28.5 m/s"  # 28.5 inside the t interval of the seed mean
    # 3 seeds 28 ± s: the interval is 28 ± 4.303 s / sqrt(3) = 28 ± 2.484 s, so 0.5 needs s > 0.2013
    assert _claim_verdict({"main/highway": {dp: R(28.0, 0.21)}}, first) == "confirmed"
    assert _claim_verdict({"main/highway": {dp: R(28.0, 0.20)}}, first) == "contradicted"
    later = "Ego-attention needs 5e5 steps"  # the 1e5 cells cannot answer it: it waits for the 1e6-step runs
    assert _claim_verdict({"main/highway": {dp: R(28.0), ego: R(27.5)}}, later) == "not testable yet"
    top = "DecisionPerceiver and Ego-attention rank first and second"
    ranked = {ds: R(27.0, early=3.0, ret=28.0), lf: R(26.0, early=4.0, ret=27.0),
              ego: R(27.9, early=2.0, ret=29.0), dp: R(28.0, early=1.0, ret=30.0)}
    assert _claim_verdict({"main/highway": ranked}, top) == "confirmed"
    # one part with spread enough to hold 0: inconclusive; one part the other way: contradicted
    assert _claim_verdict({"main/highway": {**ranked, ds: R(27.0, 1.0, early=3.0, ret=28.0)}}, top) == "inconclusive"
    assert _claim_verdict({"main/highway": {**ranked, ds: R(27.95, early=3.0, ret=28.0)}}, top) == "contradicted"
    gains = "DecisionPerceiver gains 6.2 %"  # faster than both set-based networks and safer than both
    assert _claim_verdict({"main/highway": {**ranked, lf: R(26.0, early=1.5)}}, gains) == "confirmed"
    assert _claim_verdict({"main/highway": {**ranked, lf: R(26.0, early=0.5)}}, gains) == "contradicted"
    assert "contradicts itself" in _claim({"main/highway": ranked}, gains)["paper"]
    crossing = "DecisionPerceiver fastest, LFFDS second"
    rows = {lf: R(7.0, early=25.0), ds: R(6.9, early=25.0), ego: R(6.0, early=20.0), dp: R(8.0, early=30.0)}
    assert _claim_verdict({"main/intersection": rows}, crossing) == "confirmed"
    assert _claim_verdict({"main/intersection": {**rows, ds: R(7.001, early=25.0)}}, crossing) == "contradicted"
    assert _claim_verdict({"main/intersection": {**rows, lf: R(8.0, early=25.0)}}, crossing) == "inconclusive"
    ego_claim = "Ego-attention achieves a higher reward"
    assert _claim_verdict({"main/intersection": {**rows, ego: R(6.0, early=20.0, ret=2.0)}}, ego_claim) == "confirmed"
    assert _claim_verdict({"main/intersection": rows}, ego_claim) == "inconclusive"  # equal returns: 0 in each
    safest = "DecisionPerceiver terminates early less often"  # than both set-based networks; LFFDS faster
    rows = {ds: R(10.0, early=5.0), lf: R(10.1, early=5.0), ego: R(9.0, early=4.0), dp: R(9.9, early=0.0)}
    assert _claim_verdict({"main/roundabout": rows}, safest) == "confirmed"
    assert _claim_verdict({"main/roundabout": {**rows, lf: R(9.8, early=5.0)}}, safest) == "contradicted"
    assert _claim_verdict({"main/roundabout": {**rows, ds: R(10.0, early=5.0, seeds=2)}}, safest) == "not testable yet"
    # the conclusion's claims, over the three scenarios' cells
    three = {f"main/{s}": rows for s in ("highway", "intersection", "roundabout")}
    assert _claim_verdict(three, "5-8 times lower collision rate") == "confirmed"  # 0 % against Ego's 4 %
    assert _claim_verdict(three, "DecisionPerceiver consistently outperforms") == "contradicted"  # LFFDS faster
    a_fixed = {"checked": ["roundabout"], "runs": [
        {"group": "main", "env": "roundabout", "model": "lffds", "seed": s, "policies": ["always faster"]} for s in (0, 2)]}
    assert _claim({"main/roundabout": rows}, safest, fixed=a_fixed)["why"].endswith(
        "among the runs, LFFDS seeds 0, 2 (always faster) play a fixed policy, episode for episode")

    # the ablations: a higher test return, by Welch's t; spikes every 2e5 steps are not testable in 1e5
    for nine, five, verdict in ((14.0, 13.99, "confirmed"), (14.0, 14.0, "inconclusive"), (13.0, 14.0, "contradicted")):
        numbers = {"actions": {"nine": R(28.0, ret=nine), "five": R(26.0, ret=five)}}
        assert _claim_verdict(numbers, "Nine actions give a higher") == verdict
    assert _claim_verdict(numbers, "Nine actions train more steadily") == "not testable at this budget"
    # scalability: the density claim cannot be tested; "without catastrophe" keeps half the smallest M's speed
    budget = dataclasses.replace(grid.BUDGETS["tables"], max_vehicles_grid=(5, 10, 20))
    numbers = {"scalability": {"5": R(30.0, seeds=2), "10": R(25.0, seeds=2), "20": R(15.1, seeds=2)}}
    assert _claim_verdict(numbers, "Each +5 observed vehicles", budget=budget) == "not testable at this budget"
    assert _claim_verdict(numbers, "More observed vehicles degrade", budget=budget) == "confirmed"
    numbers["scalability"]["20"] = R(14.9, seeds=2)
    assert _claim_verdict(numbers, "More observed vehicles degrade", budget=budget) == "contradicted"


def test_own_best_chooses_each_networks_setting_on_its_evaluation_returns_and_plans_the_rest(tmp_path):
    """bench/own_best.py: each network's score per candidate is the mean of its last two evaluations' return
    (eval.csv, never test.json), the highest wins and a tie goes to the earlier candidate; a candidate
    missing or still training leaves the network unchosen, and the plan names the grid.py runs still due."""
    tables, out = tmp_path / "tables", tmp_path / "own_best"
    returns = {  # model -> {preset: the two evaluations' returns}; "highway" is the tables grid's own preset
        "decision_perceiver": {"paper": (10.0, 12.0), "short-horizon": (20.0, 30.0), "highway": (30.0, 26.0)},
        "deepset": {"paper": (5.0, 5.0), "short-horizon": (6.0, 4.0), "highway": (4.0, 4.0)},
        "ego_attention": {"paper": (1.0, 1.0), "short-horizon": (1.0, 9.0), "highway": (2.0, 2.0)},
        "lffds": {"paper": (1.0, 1.0), "highway": (2.0, 2.0)}}
    for model, presets in returns.items():
        for preset, evaluations in presets.items():
            folder = own_best.candidate_dir(out, "highway", preset, tables)
            _fake_tested_run(folder, grid.RunSpec("highway", model, seed=0), velocity=20.0, crashes=0,
                             eval_returns=evaluations)
    # a candidate still training is not scored: its last evaluation is short of the budget's 1e5 steps
    still = own_best.candidate_run(out / "highway" / "short-horizon", "highway", "lffds")
    still.mkdir(parents=True)
    checkpoint.append_row(still / "eval.csv", checkpoint.EVAL_FIELDS, {"global_step": 50_688, "return_mean": 99.0})
    chosen = own_best.select(out, tables)["highway"]
    assert chosen["decision_perceiver"]["scores"] == {"paper": 11.0, "short-horizon": 25.0, "highway": 28.0}
    assert chosen["decision_perceiver"]["chosen"] == "highway"
    assert chosen["deepset"]["chosen"] == "paper"  # 5.0 against 5.0: the earlier candidate
    assert chosen["ego_attention"]["chosen"] == "short-horizon"
    assert chosen["lffds"]["scores"]["short-horizon"] is None and chosen["lffds"]["chosen"] is None
    commands = own_best.plan(out, tables)
    assert (f"python grid.py --budget tables --scenarios highway --models lffds --preset short-horizon --seeds 0 "
            f"--no-ablations --out {out / 'highway' / 'short-horizon'}") in commands
    assert (f"python grid.py --budget tables --scenarios highway --models deepset --preset paper --seeds 1 2 "
            f"--no-ablations --out {out / 'highway' / 'paper'}") in commands
    assert (f"python grid.py --budget tables --scenarios highway --models decision_perceiver --preset highway "
            f"--seeds 1 2 --no-ablations --out {tables}") in commands
    assert not any("--models lffds --preset paper" in c for c in commands)  # done already
    # then seeds 3-4, after every network's seeds 1-2; the tables grid keeps its own seeds 0-2, so its
    # preset's further seeds go beside the candidates
    later = (f"python grid.py --budget tables --scenarios highway --models decision_perceiver --preset highway "
             f"--seeds 3 4 --no-ablations --out {out / 'highway' / 'highway'}")
    assert later in commands
    assert commands.index(later) > max(i for i, c in enumerate(commands) if "--seeds 1 2" in c)
    assert own_best.seed_folder(out, "highway", "paper", 3, tables) == out / "highway" / "paper"
    # the roundabout's check: its paper settings are Table III's 20 s runs, never the tables grid's 11 s ones
    assert own_best.candidate_dir(out, "roundabout", "paper", tables, tmp_path / "20s") == tmp_path / "20s"
    assert own_best.candidate_dir(out, "roundabout", "short-horizon", tables) == out / "roundabout" / "short-horizon"
    # every command is one grid.py accepts, and it names runs where select() looks for them
    for command in commands:
        argv = shlex.split(command)[2:]
        args = grid.parse_args(argv)
        specs = grid.build_grid(grid.budget_from_args(args), seeds=args.seeds, scenarios=args.scenarios,
                                models=args.models, ablations=args.ablations)
        assert all(spec.name == grid.RunSpec(spec.env, spec.model, seed=spec.seed).name for spec in specs), command
        assert all(spec.groups == ("main",) for spec in specs), command  # --preset: no paper-settings copies


def test_a_verdict_in_the_readme_is_its_interval_recomputed_from_the_committed_test_files():
    """The highway gains claim's velocity part against DeepSet, judged on each network's own best setting:
    each seed's test mean straight from the committed test.json files of the setting bench/own_best.py
    chose, Welch's interval of the difference, and the word the README gives it."""
    out, tables = REPO / "bench/results/own_best", REPO / "bench/results/tables"
    chosen = own_best.select(out, tables)["highway"]

    def seed_mean(model, seed):
        folder = own_best.seed_folder(out, "highway", chosen[model]["chosen"], seed, tables)
        test = json.loads((own_best.candidate_run(folder, "highway", model, seed) / "test.json").read_text())
        return float(np.mean(test["per_episode"]["velocity"]))

    seed_means = {model: [seed_mean(model, seed) for seed in own_best.SEEDS] for model in ("decision_perceiver", "deepset")}
    difference, low, high = intervals.welch_interval(seed_means["decision_perceiver"], seed_means["deepset"])
    part = f"velocity DecisionPerceiver − DeepSet: {difference:+.2f} m/s [{low:+.2f}, {high:+.2f}]"
    claims = (REPO / "bench/results/tables/claims.md").read_text()  # the README's claims table, linked
    row = next(line for line in claims.splitlines() if line.startswith("| highway | DecisionPerceiver gains 6.2 %"))
    assert part in row, row
    word = intervals.direction_verdict(low, high)
    assert word == ("confirmed" if low > 0 else "contradicted" if high < 0 else "inconclusive")
    # the claim's verdict is its parts' combined: confirmed only where this part is
    verdict = re.search(r"\| \*\*([a-z ]+)\*\*", row).group(1)
    assert word == "confirmed" or verdict != "confirmed"


def test_the_ablations_tables_plots_and_claims_from_the_grids_action_set_and_scalability_runs(tmp_path):
    grid_dir = tmp_path / "tables"
    for seed in (0, 1, 2):  # nine actions at the default M = 10: the main comparison's runs, shared
        _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", seed=seed), velocity=28.0,
                         crashes=0, eval_returns=(30.0, 32.0))
        _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", actions="five", seed=seed),
                         velocity=26.0, crashes=0, eval_returns=(31.0, 29.0))  # a fall of 2.0
    for seed in (0, 1):  # the budget's 2 scalability seeds
        for m, velocity in ((5, 30.0), (15, 21.0), (20, 16.8)):
            _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", max_vehicles=m, seed=seed),
                             velocity=velocity, crashes=2 * seed)
    result = _run_script("bench/comparison.py", "--grid", grid_dir, "--roundabout-grid", "none", "--own-best", "none",
                         timeout=120)
    assert result.returncode == 0, result.stderr
    numbers = json.loads((grid_dir / "comparison.json").read_text())
    assert numbers["actions"]["nine"]["seeds"] == 3 and numbers["scalability"]["10"]["seeds"] == 2  # shared runs, 2 seeds
    assert numbers["scalability"]["20"]["early_termination"] == {"mean": 0.5, "std": pytest.approx(math.sqrt(0.5)),
                                                                 "per_seed": [0.0, 1.0]}
    table = (grid_dir / "ablations.md").read_text()
    assert "| nine | 3 | 28.00 ± 0.00 | 14.00 ± 0.00 | 0.0 ± 0.0 |" in table, table
    assert "| five | 3 | 26.00 ± 0.00 | 13.00 ± 0.00 | 0.0 ± 0.0 |" in table, table
    assert "| 15 | 2 | 21.00 ± 0.00 | -25.0 % | 0.5 ± 0.7 |" in table, table
    higher, steadier, per_five, no_collapse = json.loads((grid_dir / "comparison.json").read_text())["claims"][-6:-2]
    assert (higher["verdict"], higher["ours"]) == ("confirmed", "return nine actions − five actions: +1.00 [+1.00, +1.00]")
    assert steadier["verdict"] == per_five["verdict"] == "not testable at this budget"
    # M = 20 keeps 16.8 / 30 = 56 % of M = 5's speed, above half of it
    assert (no_collapse["verdict"], no_collapse["ours"]) == (
        "confirmed", "M = 20 keeps 56 % of M = 5's speed; its speed minus 0.5 of M = 5's: +1.80 m/s [+1.80, +1.80]")
    for figure in ("fig5_actions.png", "scalability.png"):
        assert (grid_dir / figure).stat().st_size > 10_000, figure
    one_panel = (grid_dir / "fig5_actions.png").stat().st_size

    # train.csv (the paper's Fig. 5 plots the training return): five falls 5.0 below its best, nine 0.5;
    # nine seed 0 has none from its first update (as a run trained before train.py wrote it), and an
    # update that ended no episode is left out
    def training_log(spec, returns, first_update=1):
        for update, value in enumerate(returns, start=first_update):
            checkpoint.append_row(grid_dir / "runs" / spec.name / "train.csv", checkpoint.TRAIN_FIELDS,
                                  {"global_step": 25_344 * update, "update": update, "return_mean": value,
                                   "length_mean": value and 30.0, "early_termination_rate": value and 0.1})
    training_log(grid.RunSpec("highway", "decision_perceiver", seed=0), [1.0, 2.0], first_update=3)
    for seed in (1, 2):
        training_log(grid.RunSpec("highway", "decision_perceiver", seed=seed), [10.0, 12.0, 11.5 + seed, "", 14.0])
    for seed in (0, 1, 2):
        training_log(grid.RunSpec("highway", "decision_perceiver", actions="five", seed=seed),
                     [10.0, 14.0, 9.0, 9.0, 15.0])
    curve = comparison.mean_training_curve([grid_dir / "runs" / grid.RunSpec("highway", "decision_perceiver",
                                                                             seed=s).name for s in (0, 1, 2)])
    steps, mean, std, seeds = curve
    assert steps.tolist() == [25_344, 50_688, 76_032, 126_720] and seeds == 2
    assert mean.tolist() == [10.0, 12.0, 13.0, 14.0] and std.tolist() == pytest.approx([0.0, 0.0, math.sqrt(0.5), 0.0])
    result = _run_script("bench/comparison.py", "--grid", grid_dir, "--roundabout-grid", "none", "--own-best", "none",
                         timeout=120)
    assert result.returncode == 0, result.stderr
    assert (grid_dir / "fig5_actions.png").stat().st_size > one_panel  # the training-return panel beside it


def test_cpu_kernels_tells_weights_one_ulp_apart_and_its_simulator_digest_repeats():
    """bench/cpu_kernels.py's verdicts: weights equal only bit for bit (a last-bit change is a
    difference, with its size), and the simulator digest a function of the scenario alone."""
    weights = {"w": torch.tensor([1.0, 2.0]), "b": torch.tensor([0.5])}
    nudged = {**weights, "w": torch.nextafter(weights["w"], torch.tensor(3.0))}  # each one ulp up
    same = cpu_kernels.compare(weights, {k: v.clone() for k, v in weights.items()})
    assert same == {"bit_equal": True, "max_abs_difference": 0.0}
    assert cpu_kernels.compare(weights, nudged) == {"bit_equal": False, "max_abs_difference": 2.0 ** -22}
    assert cpu_kernels.simulator_digest("roundabout") == cpu_kernels.simulator_digest("roundabout")


def test_study_checks_compare_first_evaluations_only_where_every_resolved_setting_is_equal(tmp_path, monkeypatch):
    study, budget, grid_dir = check_study_runs.STUDY, grid.BUDGETS["tables"], tmp_path / "tables"
    specs = {spec.name: spec for spec in grid.build_grid(budget)}
    # every committed pair is of equal settings; the highway preset by flags (the grid) and by --env-config
    # (the study) is one setting
    for name, source in check_study_runs.PAIRS.items():
        assert check_study_runs.differences(check_study_runs.grid_settings(specs[name], budget),
                                            check_study_runs.study_settings(study / source)) == [], name
    same, changed, missing = ("roundabout__decision_perceiver__nine__mdefault__s0", "roundabout__decision_perceiver__"
                              "nine__mdefault__s0__paper", "intersection__decision_perceiver__nine__mdefault__s1")
    pairs = {same: "roundabout-screen/gamma0.8__s0", changed: "roundabout-screen/paper__s0",
             missing: "intersection-screen/gamma0.8__s1",
             "intersection__decision_perceiver__nine__mdefault__s2": "intersection-screen/gamma0.8__s1",
             "highway__decision_perceiver__nine__mdefault__s1": "highway-confirm/gamma0.925_lanes10__s1"}
    for name in (same, changed):
        (grid_dir / "runs" / name).mkdir(parents=True)
    (grid_dir / "runs" / same / "eval.csv").write_bytes((study / pairs[same] / "eval.csv").read_bytes())
    (grid_dir / "runs" / same / "machine.json").write_text(json.dumps(  # two sessions, two CPUs
        [{"from_step": 0, "cpu": "CPU A"}, {"from_step": 64, "cpu": "CPU B"}, {"from_step": 96, "cpu": "CPU A"}]))
    header, first, *rest = (study / pairs[changed] / "eval.csv").read_text().splitlines(keepends=True)
    cells = first.split(",")
    cells[2] = repr(float(cells[2]) + 1e-12)  # velocity_mean, one digit at the end
    (grid_dir / "runs" / changed / "eval.csv").write_text(header + ",".join(cells) + "".join(rest))
    checks = check_study_runs.check(grid_dir, study, pairs, scratch=None)
    outcomes = {c["run"]: (c["outcome"], c.get("differences")) for c in checks}
    assert outcomes == {
        same: ("same first evaluation", []),
        changed: ("differs", [f"velocity_mean: {cells[2]} against {first.split(',')[2]}"]),
        missing: ("no first evaluation yet (--retrain trains one)", None),
        "intersection__decision_perceiver__nine__mdefault__s2": ("settings differ", ["seed: 2 against 1"]),
        "highway__decision_perceiver__nine__mdefault__s1": (
            "settings differ", ["anneal_lr: True against False", "gamma: 0.9 against 0.925"])}
    assert json.loads((grid_dir / "study_checks.json").read_text()) == checks
    assert next(c for c in checks if c["run"] == same)["cpus"] == {
        "ours": ["CPU A", "CPU B"], "study": "not recorded (trained before train.py wrote machine.json)"}
    assert check_study_runs.main(["--grid", str(grid_dir)]) == 0  # the committed pairs: none of unequal settings
    # --retrain: the grid's own command for the run the grid lacks; its evaluation stands until the grid's run
    commands = []

    def retrained(command, work):
        commands.append(command)
        return check_study_runs.first_evaluation(study / pairs[missing] / "eval.csv")
    monkeypatch.setattr(check_study_runs, "retrain_to_first_evaluation", retrained)
    retrain = check_study_runs.check(grid_dir, study, {missing: pairs[missing]}, scratch=tmp_path / "scratch")
    assert commands == [grid.train_command(specs[missing], budget, tmp_path / "scratch" / missing / "run", [])]
    assert retrain[0]["outcome"] == "same first evaluation"
    assert retrain[0]["evaluation from"].startswith("retrained to its first evaluation: python train.py --env intersection")
    assert check_study_runs.check(grid_dir, study, {missing: pairs[missing]}, scratch=None) == retrain
    (grid_dir / "runs" / missing).mkdir()
    (grid_dir / "runs" / missing / "eval.csv").write_text(header + first)  # the grid's own run, at last
    own = check_study_runs.check(grid_dir, study, {missing: pairs[missing]}, scratch=None)[0]
    assert (own["evaluation from"], own["outcome"]) == ("the grid's run", "differs") and len(commands) == 1


def test_train_py_against_sb3_uses_the_grids_paper_settings_roundabout_runs_and_the_committed_table_says_so():
    """The study's own paper-settings roundabout runs are not reproduced (study_checks.json), so the SB3
    comparison reads the grid's; highway-fast keeps the study's."""
    runs = {env: {learner: dirs for learner, _, dirs in learning_study.sb3_comparison_runs(env)}
            for env in learning_study.SB3_COMPARISON}
    tables = ROOT / "bench" / "results" / "tables" / "runs"
    assert runs["roundabout"]["train.py"] == {
        s: tables / f"roundabout__decision_perceiver__nine__mdefault__s{s}__paper" for s in (0, 1, 2)}
    assert runs["highway-fast"]["train.py"] == {
        s: learning_study.RESULTS / "highway-fast-screen" / f"paper__s{s}" for s in (0, 1)}
    assert runs["roundabout"]["SB3"][2] == learning_study.RESULTS / "roundabout-sb3" / "sb3__s2"
    velocity = [json.loads((d / "test.json").read_text())["velocity_mean"] for d in runs["roundabout"]["train.py"].values()]
    table = (learning_study.RESULTS / "sb3_vs_train.md").read_text()
    assert (f"| roundabout | train.py, the comparison grid's runs | 0, 1, 2 | **{np.mean(velocity):.2f}** "
            f"({', '.join(f'{v:.2f}' for v in velocity)}) |") in table


def test_a_retrain_stops_at_its_first_evaluation(tmp_path):
    """The retrain waits for a complete first row, then stops the command with SIGTERM; a command that
    exits before it says so with its status."""
    run_dir = tmp_path / "run"
    fake_train = f"""
import pathlib, signal, sys, time
signal.signal(signal.SIGTERM, lambda *a: (pathlib.Path({str(tmp_path)!r}, "stopped").write_text("yes"), sys.exit(143)))
run = pathlib.Path({str(run_dir)!r}); run.mkdir()
with open(run / "eval.csv", "w") as f:
    f.write("global_step,velocity_mean,wall_time_s\\n26112,5.5"); f.flush(); time.sleep(0.5)
    f.write("9,12.0\\n"); f.flush()
time.sleep(60)
"""
    row = check_study_runs.retrain_to_first_evaluation([sys.executable, "-c", fake_train], run_dir, poll_s=0.05)
    assert row == {"global_step": "26112", "velocity_mean": "5.59", "wall_time_s": "12.0"}
    assert (tmp_path / "stopped").read_text() == "yes"
    with pytest.raises(RuntimeError, match="exited with 3 before its first evaluation"):
        check_study_runs.retrain_to_first_evaluation([sys.executable, "-c", "raise SystemExit(3)"],
                                                     tmp_path / "never", poll_s=0.05)
    assert check_study_runs.row_differences({"a": "1.0", "wall_time_s": "5"}, {"a": "1.00", "wall_time_s": "7"}) == [
        "a: 1.0 against 1.00"]


def test_the_readme_shows_what_the_committed_runs_give(tmp_path):
    """README.md's results block is bench/comparison.py's rendering of the committed tables runs: a run
    committed without `comparison.py --readme`, or a number edited by hand, fails here."""
    budget = grid.BUDGETS["tables"]
    grid_dir = ROOT / "bench" / "results" / "tables"
    found = comparison.results(grid_dir, budget, comparison.ROUNDABOUT_GRID, own_best.OUT, long_runs=True)
    assert found["cells"], "no finished run of the tables budget is committed"
    figures = comparison.readme_figures(grid_dir)
    assert "fig3_velocity.png" in figures and all((ROOT / path).is_file() for path in figures.values())
    block = comparison.readme_block(found, budget, figures)
    readme = (ROOT / "README.md").read_text()
    assert block in readme, "README.md's results block is stale: run python bench/comparison.py --readme"
    # the runs to the paper's budget: each tested one's test velocity, read from its test.json, fastest first
    speeds = " ".join(block.split()).split("tested; test velocities: ")[1]
    for env, runs in comparison.PAPER_BUDGET_RUNS.items():
        tested = {m: json.loads((d / "test.json").read_text())["velocity_mean"] for m, d in runs.items()
                  if (d / "test.json").is_file()}
        named = [f"{evaluate.MODEL_DISPLAY_NAMES[m]} {v:.2f}" for m, v in sorted(tested.items(), key=lambda mv: -mv[1])]
        label = "highway-v0" if env == "highway" else env
        assert f"{label} {', '.join(named)} m/s" in speeds, (env, speeds)
    # the committed comparison.md is the same table (grid.py --report-only and comparison.py were rerun)
    assert (grid_dir / "comparison.md").read_text() == comparison.comparison_md(found)
    assert "DecisionPerceiver | `paper` | 3,001,344 | 500 |" in found["paper_budget"]  # the main command's test
    assert (grid_dir / "claims.md").read_text() == found["claims_md"] + "\n"  # the files the README links
    assert (grid_dir / "ablations.md").read_text() == found["ablations"] + "\n"
    assert comparison.replace_readme_block(readme, block) == readme
    assert comparison.replace_readme_block(readme, "X").count(comparison.README_BEGIN) == 0
    with pytest.raises(ValueError, match="README.md needs the line"):
        comparison.replace_readme_block(readme.replace(comparison.README_END, ""), block)
    # a grid outside the repository cannot be shown: one line, status 2, the README untouched
    (tmp_path / "runs").mkdir()
    result = _run_script("bench/comparison.py", "--grid", tmp_path, "--readme", timeout=120)
    assert result.returncode == 2 and "is outside the repository" in result.stderr.strip().splitlines()[-1]
    assert (ROOT / "README.md").read_text() == readme


def test_the_readme_status_bullets_quote_the_complete_cells():
    """The Status bullets of "Reproducing the paper" are prose, written by hand once a scenario's cells are
    all tested. Each decimal number in a scenario's bullet must be one of that scenario's cell means in the
    committed comparison.json (velocity and return to 2 decimals, early termination to 1): the shared
    preset's cells, or with "(complete, each network at its own best)" the own-best cells. A bullet calls a
    scenario complete only when every one of those cells has all its seeds."""
    readme = (ROOT / "README.md").read_text()
    status = readme.split("**Status.**", 1)[1].split(comparison.README_BEGIN, 1)[0]
    found = json.loads((ROOT / "bench" / "results" / "tables" / "comparison.json").read_text())
    seeds = {"highway": len(grid.BUDGETS["tables"].seeds), "intersection": len(grid.BUDGETS["tables"].seeds),
             "roundabout": len(comparison.ROUNDABOUT_SEEDS)}  # Table III: the 20 s grid's 5 seeds
    bullets = [(m.group(1).lower(), m.group(2), m.group(3)) for m in re.finditer(
        r"^- (\w+)(?:, [^(]*)? \(complete(, each network at its own best)?\): (.*?)(?=^- |\Z)", status, re.M | re.S)]
    assert {"highway", "intersection"} <= {scenario for scenario, _, _ in bullets}
    for scenario, own_best_cells, text in bullets:
        cells = found[f"own-best/{scenario}" if own_best_cells else f"main/{scenario}"]
        expected = len(own_best.SEEDS) if own_best_cells else seeds[scenario]
        assert all(cell["seeds"] == expected for cell in cells.values()), f"{scenario} is not complete"
        allowed = {f"{cell[metric]['mean']:.{digits}f}" for cell in cells.values()
                   for metric, digits in (("velocity", 2), ("return", 2), ("early_termination", 1))}
        numbers = re.findall(r"(?<![\w.])\d+\.\d+(?![\w.])", text)
        assert numbers, scenario
        assert set(numbers) <= allowed, f"{scenario}: {sorted(set(numbers) - allowed)} are no cell's mean"


def test_the_readme_status_counts_the_files_each_committed_grid_run_has():
    """The Status paragraph says how many of the tables grid's runs have train.csv and machine.json, per
    scenario the runs without them; Table III's and own_best's finished runs have all five files."""
    tracked = subprocess.run(["git", "ls-files", "bench/results"], cwd=ROOT, capture_output=True, text=True)
    files = set(tracked.stdout.split())
    if not files:
        pytest.skip("not a git checkout")
    runs = sorted({path.split("/")[4] for path in files if path.startswith("bench/results/tables/runs/")})
    has = {name: sum(f"bench/results/tables/runs/{run}/{name}" in files for run in runs)
           for name in ("args.json", "eval.csv", "test.json", "train.csv", "machine.json")}
    readme = " ".join((ROOT / "README.md").read_text().split())
    per_env = {env: [r for r in runs if r.startswith(env + "__")] for env in ("roundabout", "intersection", "highway")}
    assert (f"The grid's {len(runs)} runs: {len(per_env['roundabout'])} on the roundabout, "
            f"{len(per_env['intersection'])} on the intersection, {len(per_env['highway'])} on highway-v0") in readme
    assert has["args.json"] == has["eval.csv"] == has["test.json"] == len(runs)
    assert f"{has['train.csv']} have `train.csv` and {has['machine.json']} `machine.json`" in readme
    lacking = {env: sum(f"bench/results/tables/runs/{r}/train.csv" not in files for r in rs) for env, rs in per_env.items()}
    assert (f"all {lacking['roundabout']} roundabout runs, {lacking['intersection']} on the intersection, "
            f"{lacking['highway']} on the highway") in readme
    for folder in ("bench/results/tables_20s", "bench/results/own_best"):
        finished = {path.rsplit("/", 1)[0] for path in files if path.startswith(folder) and path.endswith("/test.json")}
        for run in finished:
            assert all(f"{run}/{name}" in files for name in has), run
    assert "Table III's runs (`bench/results/tables_20s`) and `bench/results/own_best`'s have all five" in readme


def test_the_readme_glance_tables_are_the_committed_files():
    """README.md's "Results at a glance" is bench/glance.py's rendering of the committed test.json and
    floors.json files: a number typed or edited by hand fails here."""
    readme = (ROOT / "README.md").read_text()
    block = glance.readme_block()
    assert block in readme, "README.md's glance block is stale: run python bench/glance.py --readme"
    assert glance.README_BEGIN in block and block.count("\n| floor: ") == 4
    # the roundabout table beside the floors of its own episode length (20 s): standing still earns 0.833 a step
    twenty = block.split("**Roundabout**")[1].split("**Highway**")[0]
    assert "| floor: stop and wait / keep lane / always faster / random | — | 0.08 / " in twenty
    assert " | 16.67 / " in twenty.split("| floor:")[1] and "11 s" not in twenty
    # highway-env's own 11 s is docs/learning.md's: the 11 s main command there is its 500-episode test
    main = json.loads((glance.RESULTS / "main_command_11s" / "test.json").read_text())
    learning = " ".join((ROOT / "docs/learning.md").read_text().split())
    assert main["episodes"] == 500 and (f"tested at {main['velocity_mean']:.2f} m/s with "
                                        f"{100 * main['early_termination_rate']:.1f} % early termination over 500 "
                                        f"episodes") in learning


def test_the_glance_shows_the_study_until_the_grid_has_every_seed(tmp_path):
    """The highway row averages the study's three runs, marked †, until the grid's DecisionPerceiver cell
    has all three seeds; then the grid's. A row of fewer seeds than the budget's says so."""
    grid_dir = tmp_path / "tables"
    for seed, velocity in ((0, 26.0), (1, 27.0)):
        _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", seed=seed), velocity=velocity,
                         crashes=2 * seed)
    _fake_tested_run(grid_dir, grid.RunSpec("intersection", "decision_perceiver", seed=0), velocity=7.0, crashes=20,
                     steps=201_216)
    study = [json.loads((glance.RESULTS / name / "test.json").read_text())
             for name in glance.SCENARIOS["highway"]["rows"][0].runs]
    velocity = np.mean([t["velocity_mean"] for t in study])
    early = 100 * np.mean([t["early_termination_rate"] for t in study])
    block = glance.readme_block(grid_dir)
    assert f"| **`--preset highway`** † | 1e5 | **{velocity:.2f}** | **{early:.1f}** |" in block, block
    assert "†: the study's runs until the grid's 3 seeds are tested" in " ".join(block.split())  # wrapped text
    # a grid cell with one seed and no study runs to stand in: shown, with its seed count
    assert "| **`--preset short-horizon`** | 2e5 | **7.00** (1 seed) | **10.0** |  | 3.50 |" in block, block
    assert "roundabout-v0" in block and "| **`--preset short-horizon`** | 1e5 |" not in block  # no roundabout run
    _fake_tested_run(grid_dir, grid.RunSpec("highway", "decision_perceiver", seed=2), velocity=28.0, crashes=8)  # 0, 1, 4 %
    block = glance.readme_block(grid_dir)
    assert "| **`--preset highway`** | 1e5 | **27.00** | **1.7** | 13.50 |" in block, block
    assert "†" not in block


def test_the_glance_long_run_paragraph_states_its_evaluations_test_and_verdict(tmp_path):
    """The long run's paragraph (bench/glance.py): how far it is, its evaluations' ranges, and, once tested,
    its test against the short runs' early termination and the verdict by the stated rule, all three ways."""
    run_dir = tmp_path / "highway_1e6"
    _main_command_run(run_dir, [(101_376, 28.5, 0.115), (500_736, 29.5, 0.05), (700_416, 29.4, 0.19)],
                      env="highway", preset="highway", total_timesteps=1_000_000, eval_every=100_000)
    short_runs = []
    for seed, crashes in ((0, 14), (1, 18), (2, 22)):  # 7, 9, 11 %: mean 9.0, sample std 2.0
        spec = grid.RunSpec("highway", "decision_perceiver", seed=seed)
        _fake_tested_run(tmp_path / "tables", spec, velocity=27.0, crashes=crashes)
        short_runs.append(tmp_path / "tables" / "runs" / spec.name)
    numbers = glance.long_run_numbers(run_dir, short_runs)
    assert numbers["short"]["mean"] == pytest.approx(9.0) and numbers["short"]["std"] == pytest.approx(2.0)
    text = glance.long_run_text(numbers, run_dir.name, 0.0)
    assert text == ("**Highway at the paper's budget.** `python train.py --env highway --preset highway` (1,000,000 "
                    "steps, seed 0), run here once (`bench/results/highway_1e6/`): so far 700,416 of 1,000,000 steps "
                    "in 1.9 h on AMD EPYC. Its 3 evaluations (200 greedy episodes every 100,000 steps) drove "
                    "28.50-29.50 m/s and ended early in 5.0-19.0 % of episodes (11.5 % at 101,376 steps, 19.0 % at "
                    "700,416)."), text
    assert glance.falls_toward_zero(numbers) is None  # no test yet

    _main_command_evaluation(run_dir, 1_001_472, 29.6, 0.06)  # the last update's step, as the wall time's
    for early, verdict, answer in ((0.071, False, "no"), (0.069, True, "yes, but not to it"),  # the line: 7.0 %
                                   (0.0, True, "yes")):
        (run_dir / "test.json").write_text(json.dumps({"episodes": 500, "velocity_mean": 29.61,
                                                       "early_termination_rate": early}))
        numbers = glance.long_run_numbers(run_dir, short_runs)
        assert glance.falls_toward_zero(numbers) is verdict
        text = glance.long_run_text(numbers, run_dir.name, 0.0)
        assert "run here once (`bench/results/highway_1e6/`): 1,001,472 steps in 2.8 h on AMD EPYC." in text, text
        assert (f"Test (`python evaluate.py bench/results/highway_1e6 --episodes 500`): 29.61 m/s, "
                f"{100 * early:.1f} % early termination, against the preset's 9.0 ± 2.0 % after 1e5 steps (3 seeds) and the paper's 0 %. "
                f"Does early termination fall toward 0 % with the paper's budget (the test below that mean minus "
                f"its std)? **{answer}**.") in text, text
        assert text.endswith(f"**{answer}**.")  # no policy.pt: nothing to play
    (run_dir / "policy.pt").write_bytes(b"")
    text = glance.long_run_text(glance.long_run_numbers(run_dir, short_runs), run_dir.name, 0.0)
    assert text.endswith("**yes**. `python evaluate.py bench/results/highway_1e6 --episodes 20 --video 1` plays its "
                         "network."), text
    path = glance.plot_long_run(numbers, tmp_path / "curve.png", (29.25, 0.0))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_the_glance_long_runs_command_is_the_committed_runs(tmp_path):
    """The command the long run's paragraph names resolves, through train.py's own parser, presets and
    defaults, to the settings in the committed run's args.json."""
    argv = glance.LONG_RUN_COMMAND.split()
    assert argv[:2] == ["python", "train.py"]
    given = vars(train.build_parser().parse_args(argv[2:] + ["--run-dir", str(tmp_path / "run")]))
    args, _ = train.prepare(train.Args(**given))
    committed = checkpoint.args_as_trained(json.loads((glance.LONG_RUN / "args.json").read_text()))
    resolved = dataclasses.asdict(args)
    differ = {k: (committed.get(k), v) for k, v in resolved.items()
              if k not in main_command.NOT_SETTINGS and committed.get(k) != v}
    assert differ == {}, differ
    # tested, it is the finished run: its committed policy.pt is the network trained to total_timesteps
    assert not (glance.LONG_RUN / "test.json").is_file() or main_command.trained_policy(glance.LONG_RUN)


def _main_command_evaluation(run_dir: Path, step: int, velocity: float, early: float) -> None:
    """One eval.csv row of 200 episodes, at 100 steps/s."""
    checkpoint.append_row(run_dir / "eval.csv", checkpoint.EVAL_FIELDS, {
        "global_step": step, "episodes": 200, "velocity_mean": velocity, "velocity_std": 1.0, "return_mean": 9.0,
        "return_std": 0.5, "early_termination_rate": early, "crash_rate": early, "length_mean": 11.0,
        "wall_time_s": step / 100})


def _main_command_run(run_dir: Path, evaluations, **changed) -> None:
    """A run directory as `python train.py --env roundabout` leaves it part-way: args.json with every
    default, eval.csv rows (step, velocity, early termination), a train.csv row per update, machine.json."""
    run_dir.mkdir(parents=True)
    args = {**dataclasses.asdict(train.prepare(train.Args(env="roundabout", run_dir=str(run_dir)))[0]), **changed}
    (run_dir / "args.json").write_text(json.dumps(args))
    for step, velocity, early in evaluations:
        _main_command_evaluation(run_dir, step, velocity, early)
        checkpoint.append_row(run_dir / "train.csv", checkpoint.TRAIN_FIELDS,
                              {"global_step": step, "update": step // 1536, "wall_time_s": step / 100})
    (run_dir / "machine.json").write_text(json.dumps([{"from_step": 0, "cpu": "AMD EPYC"}]))


def test_the_main_commands_report_says_how_far_its_run_is_and_refuses_another_run(tmp_path):
    run_dir, out = tmp_path / "runs" / "roundabout__decision_perceiver__0__1", tmp_path / "main_command"
    _main_command_run(run_dir, [(101_376, 2.5, 0.01), (201_216, 6.0, 0.02), (301_056, 5.5, 0.0)])
    assert main_command.differences(json.loads((run_dir / "args.json").read_text())) == []
    result = _run_script("bench/main_command.py", run_dir, "--out", out, timeout=120)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["args.json", "curve.png", "eval.csv", "machine.json",
                                                      "summary.json", "train.csv"]
    text = " ".join(result.stdout.split())
    assert ("Running here: 301,056 of 3,000,000 steps, 0.8 h of training on AMD EPYC (`bench/results/main_command/`): "
            "100 steps/s so far, about 8.3 h for all 3,000,000. "
            "Evaluations (200 greedy episodes each): 2.50 m/s at 101,376 steps, best 6.00 m/s (2.0 % early "
            "termination) at 201,216, latest 5.50 m/s (0.0 %) at 301,056. The paper reports 9.95 m/s and 0 % "
            "after 3e6 steps.") in text, text
    assert (out / "curve.png").stat().st_size > 10_000

    # finished and tested: the test, and, below the keep-lane floor, that the paper's settings stay below it
    for step in (2_001_504, 3_001_344):  # the last update's step
        _main_command_evaluation(run_dir, step, 6.0, 0.0)
    test = {"episodes": 500, "velocity_mean": 6.1, "early_termination_rate": 0.004, "return_mean": 9.8,
            "test_seeds": [20000, 20499]}
    (run_dir / "test.json").write_text(json.dumps(test))
    main_command.copy_run(run_dir, out)
    summary, block = main_command.report(out)
    assert summary["steps"] == 3_001_344 and summary["test"]["early_termination"] == pytest.approx(0.4)
    text = " ".join(block.split())
    assert text.startswith(f"{main_command.README_BEGIN} Run here to its end, 3,001,344 steps, 8.3 h"), text
    # beside it, the same settings after 1e5 steps on the same task: the duration study's 20 s seeds
    short = main_command.short_result()
    assert short["seeds"] == 3 and short["steps"] == 101_376 and short["episodes"] == 200
    shorter = (f"the same settings after 101,376 steps ({short['velocity']:.2f} m/s, {short['early_termination']:.1f} %, "
               f"3 seeds, 200 test episodes each)")
    assert ("Test (500 greedy episodes, seeds 20000-20499): 6.10 m/s, 0.4 % early termination, against the paper's "
            "9.95 m/s and 0 %. That is slower than keeping the lane (7.87 m/s).") in text, text
    assert "faster than keeping the lane (7.87 m/s), the first" not in text  # no evaluation was
    # the evaluations from the paper's steady state on (1.5e6 steps): the two at 2,001,504 and 3,001,344
    assert ("From 1.5e6 steps on, where the paper's attention networks are steady, its 2 evaluations ranged over "
            "6.00-6.00 m/s (mean 6.00).") in text, text
    # faster than keeping the lane, slower than the preset: it drives, and the preset is still the one to run
    _main_command_evaluation(run_dir, 3_001_345, 8.0, 0.0)
    for velocity, verdict in ((8.5, f"It drives, faster than keeping the lane, but slower than {shorter}."),
                              (short["velocity"], f"That is faster than keeping the lane and at least as fast as "
                                                  f"{shorter}.")):
        (run_dir / "test.json").write_text(json.dumps({**test, "velocity_mean": velocity}))
        main_command.copy_run(run_dir, out)
        text = " ".join(main_command.report(out)[1].split())
        assert verdict in text and "slower than keeping the lane" not in text, text
        assert "1 of the 6 were faster than keeping the lane (7.87 m/s), the first at 3,001,345 steps." in text, text
        # the steady-state range now spans two values: 6.0, 6.0 and the 8.0 at 3,001,345
        assert "its 3 evaluations ranged over 6.00-8.00 m/s (mean 6.67)." in text, text
    (run_dir / "test.json").unlink()  # a file the run no longer has leaves the copy too
    main_command.copy_run(run_dir, out)
    assert not (out / "test.json").exists()

    # another run is refused in one line naming what differs; nothing is copied
    other = tmp_path / "runs" / "other"
    _main_command_run(other, [(101_376, 9.0, 0.0)], seed=1, preset="short-horizon", gamma=0.8)
    result = _run_script("bench/main_command.py", other, "--out", tmp_path / "elsewhere", timeout=120)
    message = result.stderr.strip().splitlines()[-1]
    assert result.returncode == 2 and "is not `python train.py --env roundabout`'s run" in message, message
    assert "preset 'short-horizon' (the main command: 'paper')" in message and "seed 1 (the main command: 0)" in message
    assert not (tmp_path / "elsewhere").exists()


def test_the_main_commands_short_budget_twin_is_the_same_settings_on_the_same_task(tmp_path):
    """Beside the main command's test: the 1e5-step runs of the same settings on the same 20 s roundabout,
    their seed means; None without them."""
    for seed, (velocity, early) in enumerate(((9.0, 0.01), (10.0, 0.0), (8.0, 0.02))):
        run = tmp_path / f"s{seed}"
        run.mkdir()
        (run / "test.json").write_text(json.dumps({"velocity_mean": velocity, "early_termination_rate": early,
                                                   "global_step": 101_376, "episodes": 200}))
    assert main_command.short_result(tmp_path) == pytest.approx({"velocity": 9.0, "early_termination": 1.0,
                                                                 "seeds": 3, "steps": 101_376, "episodes": 200})
    assert main_command.short_result(tmp_path / "absent") is None
    committed = main_command.short_result()
    assert committed["seeds"] == 3 and all(json.loads(p.read_text())["env"] == "roundabout"
                                           for p in main_command.SHORT_RUNS.glob("*/args.json"))


def test_the_main_commands_committed_files_continue_an_unfinished_run_exactly(tmp_path, monkeypatch):
    """While the run has steps to go, copy_run commits its checkpoint too, and train.py --resume on a copy
    of those files alone (the README's command) ends as the uninterrupted run; once training is done the
    checkpoint leaves the folder. A tiny run stands in for the 3e6-step one (copy_run checks no settings)."""
    settings = dict(total_timesteps=160, eval_every=64, eval_episodes=1, seed=4)
    _record_updates(monkeypatch, signal_after=3)  # stopped, with a checkpoint, at 96 of 160 steps
    with pytest.raises(train.Interrupted):
        train.train(_args(tmp_path / "stopped", **settings))
    run_dir, out = tmp_path / "stopped" / "run", tmp_path / "committed"
    main_command.copy_run(run_dir, out)
    assert (out / "checkpoint.pt").read_bytes() == (run_dir / "checkpoint.pt").read_bytes()
    assert main_command.summarize(out)["checkpoint_step"] == 96
    assert (run_dir / "policy.pt").is_file() and not (out / "policy.pt").exists()  # not yet the trained network
    assert "continues where it stopped" in " ".join(main_command.report(out)[1].split())
    assert main_command.RESUME_COMMAND.endswith("python train.py --resume runs/main")

    elsewhere = tmp_path / "another machine" / "main"  # only the committed files travel
    shutil.copytree(out, elsewhere)
    _record_updates(monkeypatch)
    resumed = Path(train.train(train.Args(resume=str(elsewhere), progress=False)))
    assert resumed == elsewhere and main_command.unfinished_checkpoint_step(resumed) is None
    straight = Path(train.train(_args(tmp_path / "straight", **settings)))
    assert _same_weights(_weights(straight), _weights(resumed))
    drop_time = lambda rows: [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]  # noqa: E731
    for name in ("eval.csv", "train.csv"):
        assert drop_time(checkpoint.read_rows(resumed / name)) == drop_time(checkpoint.read_rows(straight / name))

    main_command.copy_run(resumed, out)  # finished: its checkpoint has nothing left to continue
    assert not (out / "checkpoint.pt").exists() and "checkpoint_step" not in main_command.summarize(out)
    block = " ".join(main_command.report(out)[1].split())
    assert "continues where it stopped" not in block
    # and its trained network comes with it, so the committed folder plays the policy
    assert (out / "policy.pt").read_bytes() == (resumed / "policy.pt").read_bytes()
    assert f"`{main_command.PLAY_COMMAND}` plays it" in block
    assert _same_weights(evaluate.load_run(out).model.state_dict(), _weights(straight))


def test_the_readme_shows_the_main_commands_committed_run():
    """README.md's block on the main command is bench/main_command.py's rendering of the committed files
    (bench/results/main_command/), or says it has not been run."""
    _, block = main_command.report(main_command.OUT)
    readme = (ROOT / "README.md").read_text()
    assert block in readme, "README.md's main-command block is stale: run python bench/main_command.py --readme"
    assert readme.index(block) > readme.index("## The main job") and readme.index(block) < readme.index("## A reading path")
    with pytest.raises(ValueError, match="README.md needs the line"):
        main_command.replace_readme_block(readme.replace(main_command.README_END, ""), block)


# ==================================================================================================
# bench/mutation_sweep.py: the faults the tests must catch
# ==================================================================================================


def test_every_fault_of_the_sweep_still_finds_its_code():
    """A fault whose code has moved would sweep nothing: each must match exactly one place, change it, and
    select tests by a -k expression that names some."""
    names = re.findall(r"^def (test_\w+)", (ROOT / "test_all.py").read_text(), re.M)
    for fault in mutation_sweep.FAULTS:
        text = (ROOT / fault.file).read_text()
        assert text.count(fault.find) == 1 and fault.find != fault.replace, (fault.file, fault.find)
        words = [w for w in re.split(r"\s+(?:or|and|not)\s+|\s+", fault.tests) if w]
        assert any(w in name for w in words for name in names), fault.tests


def test_the_readme_states_the_committed_sweep():
    sweep = json.loads((ROOT / "bench/results/mutations.json").read_text())
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert sweep["faults"] == len(mutation_sweep.FAULTS) and set(sweep["verdicts"]) <= {"caught", "equivalent"}
    assert (f"puts {sweep['faults']} deliberate faults" in readme and f"{sweep['verdicts']['caught']} are caught, and "
            f"{sweep['verdicts'].get('equivalent', 0)} change no result" in readme)


def test_the_sweep_tells_a_caught_fault_from_a_missed_and_an_equivalent_one(tmp_path):
    (tmp_path / "mod.py").write_text("def f(x):\n    return 2 * x\n\n\ndef g(x):\n    return x - 1\n")
    (tmp_path / "test_all.py").write_text("from mod import f\n\n\ndef test_f():\n    assert f(3) == 6\n")
    cases = [(mutation_sweep.Fault("mod.py", "return 2 * x", "return 3 * x", tests="test_f"), "caught"),
             (mutation_sweep.Fault("mod.py", "return x - 1", "return x + 1", tests="test_f"), "missed"),
             (mutation_sweep.Fault("mod.py", "return 2 * x", "return x * 2", tests="test_f", equivalent="commutes"),
              "equivalent"),
             (mutation_sweep.Fault("mod.py", "return 4 * x", "return 5 * x", tests="test_f"), "not found")]
    for fault, verdict in cases:
        assert mutation_sweep.run_fault(fault, tmp_path, timeout=120)["verdict"] == verdict, fault
    assert "return 2 * x" in (tmp_path / "mod.py").read_text()  # each file restored


# ==================================================================================================
# README.md: its commands and its reading path stay true
# ==================================================================================================


def _readme_commands():
    """Every `python X.py ...` command in the README's code blocks and inline code, as argv lists."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    inline = re.findall(r"`(python [^`]+)`", text)
    commands = []
    for line in [part for block in blocks for line in block.splitlines() for part in line.split("&&")] + inline:
        line = line.split("#")[0].strip()
        if line.startswith("python ") and ".py" in line.split()[1]:
            commands.append(shlex.split(line)[1:])
    return commands


def test_every_readme_command_is_accepted_by_its_script(capsys):
    commands = _readme_commands()
    scripts = {argv[0] for argv in commands}
    assert {"train.py", "evaluate.py", "grid.py"} <= scripts, scripts
    helped = set()
    for argv in commands:
        script, rest = argv[0], argv[1:]
        assert (ROOT / script).is_file(), script
        if script == "train.py":
            given = vars(train.build_parser().parse_args(rest))
            train.check_preset_flags(given)
            if "resume" not in given:
                train.check_args(train.prepare(train.Args(**{**given, "run_dir": None}))[0])
        elif script == "evaluate.py":
            parsed = evaluate.parse_args(rest)
            for run in parsed.runs:  # a committed folder must exist; runs/... are the reader's own
                assert str(run).startswith("runs/") or (ROOT / run).is_dir(), run
        elif script == "grid.py":
            grid.parse_args(rest)
        elif script not in helped:  # bench/ scripts: they exist (above) and take --help (once each)
            assert _run_script(script, "--help", timeout=60).returncode == 0, script
            helped.add(script)
    capsys.readouterr()


def _definition_span(path: Path, qualified: str) -> tuple[int, int]:
    """First and last line of a module-level (or class-level, 'Class.method') definition or assignment."""
    nodes = ast.parse(path.read_text()).body
    node = None
    for part in qualified.split("."):
        node = next(n for n in nodes if getattr(n, "name", None) == part
                    or (isinstance(n, ast.Assign) and any(getattr(t, "id", None) == part for t in n.targets)))
        nodes = getattr(node, "body", [])
    start = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
    return start, node.end_lineno


def test_the_reading_path_links_to_the_lines_of_what_it_names():
    text = (ROOT / "README.md").read_text()
    path = text[text.index("## A reading path"):text.index("## Results at a glance")]
    links = re.findall(r"\[`([\w.]+)`\]\((\w+\.py)#L(\d+)-L(\d+)\)", path)
    assert len(links) >= 15, links
    for name, file, first, last in links:
        qualified = name
        if "." not in name and name in ("plain", "forward", "folded"):
            qualified = f"LatentCrossAttention.{name}"
        assert _definition_span(ROOT / file, qualified) == (int(first), int(last)), (file, name)


def test_fastsim_is_a_package_of_layers_each_importing_only_those_above_it():
    """fastsim's docstring lists its files in import order; each file imports only files listed above it
    (imports flow one way), every file of the package is listed, and no file but the tests passes about
    1,000 lines."""
    order = re.findall(r"^    (\w+)\.py ", fastsim.__doc__, re.M)
    files = sorted(p.stem for p in (ROOT / "fastsim").glob("*.py") if p.stem != "__init__")
    assert sorted(order) == files and len(order) == 13, order
    for rank, name in enumerate(order):
        tree = ast.parse((ROOT / "fastsim" / f"{name}.py").read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                imported |= {node.module} if node.module else {alias.name for alias in node.names}
        assert imported <= set(order[:rank]), (name, imported - set(order[:rank]))
    sources = [p for p in ROOT.rglob("*.py") if ".ci-venv" not in p.parts and "venv" not in p.parts]
    long = {str(p.relative_to(ROOT)): n for p in sources if p.name != "test_all.py"
            and (n := len(p.read_text().splitlines())) > 1000}
    assert not long, long


# ==================================================================================================
# policies/: the trained networks in the repository
# ==================================================================================================

POLICIES = ROOT / "policies"
# the run of the same command and seed (bench/results/...), whose test the retrained policy must give again:
# the runs are bit-reproducible. The roundabout's is the paper's 20 s task at the paper's settings, the
# duration study's seed 0 (bench/results/roundabout_duration), of which policies/roundabout is a copy.
TWINS = {"roundabout": "roundabout_duration/d20/runs/roundabout__decision_perceiver__nine__mdefault__s0",
         "highway-fast": "study/highway-fast-screen/gamma0.9_lanes10_anneal__s0",
         "intersection": "study/intersection-screen/gamma0.8__s0",
         "highway": "study/highway-confirm/gamma0.9_lanes10_anneal__s0"}
PRESETS_OF_POLICIES = {"roundabout": "paper", "intersection": "short-horizon", "highway": "highway",
                       "highway-fast": "highway"}


def _committed_policies():
    return sorted(p.name for p in POLICIES.iterdir() if (p / "policy.pt").is_file()) if POLICIES.is_dir() else []


def test_the_committed_policies_are_the_presets_runs_and_give_the_studys_test_again():
    names, readme = _committed_policies(), (ROOT / "README.md").read_text()
    assert "roundabout" in names, names
    for name in names:
        folder = POLICIES / name
        model, saved = checkpoint.load_policy(folder / "policy.pt")  # the network builds from its own args
        args, test = json.loads((folder / "args.json").read_text()), json.loads((folder / "test.json").read_text())
        assert saved["args"] == checkpoint.args_as_trained(args) and args["env"] == name
        assert args["model"] == "decision_perceiver"
        assert args["preset"] == PRESETS_OF_POLICIES[name] and args["seed"] == 0
        assert test["global_step"] == saved["global_step"] >= args["total_timesteps"] and test["episodes"] == 200
        assert (folder / "policy.pt").stat().st_size < 1.5e6
        assert f"policies/{name}/checkpoint.pt" not in _tracked_files()  # the weights alone, no checkpoint
        study = json.loads((ROOT / "bench/results" / TWINS[name] / "test.json").read_text())
        assert test["per_episode"] == study["per_episode"], name  # bit-reproducible: the same 200 episodes
        # the README's table of policies shows this test, not a number typed once and left
        row = next(line for line in readme.splitlines() if line.startswith(f"| `policies/{name}` |"))
        shown = f"| {test['global_step']:,} | {test['velocity_mean']:.2f} m/s, {100 * test['early_termination_rate']:.1f} %"
        assert shown in row, (name, row)
        if name == "intersection":
            assert f"({100 * test['arrival_rate']:.1f} % arrived)" in row, row


def _tracked_files() -> str:
    result = subprocess.run(["git", "ls-files", "policies"], cwd=ROOT, capture_output=True, text=True)
    return result.stdout if result.returncode == 0 else ""


@pytest.mark.parametrize("name", _committed_policies())
def test_a_committed_policy_beats_the_stop_and_wait_floor_on_its_first_test_episodes(name, tmp_path, capsys):
    folder = POLICIES / name
    duration = checkpoint.args_as_trained(json.loads((folder / "args.json").read_text()))["duration"]
    floor = floors.read_results(durations={name: duration})[(name, "stop and wait")]["velocity_mean"]
    committed = (folder / "test.json").read_bytes()
    assert evaluate.main([str(folder), "--episodes", "3", "--n-envs", "1", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "these 3 test episodes are the same as the first 3 of its test.json (200 episodes), which is kept" in err
    assert (folder / "test.json").read_bytes() == committed  # the 200-episode test stays
    velocity = json.loads((tmp_path / "results.json").read_text())[0]["velocity_mean"]
    assert velocity > floor, (name, velocity, floor)

