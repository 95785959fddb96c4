"""The paper's three driving scenarios in highway-env, its observation split and its nine meta-actions.

    env = make_env("roundabout")                      # a gymnasium.Env
    obs, info = env.reset(seed=0)
    obs["ego"]     # (6,)   [x, y, vx, vy, cos θ, sin θ] / EGO_SCALE, world frame
    obs["others"]  # (M, 6) [Δx, Δy, Δvx, Δvy, cos Δθ, sin Δθ] / OTHERS_SCALE, relative to the ego
                   # (config "position_scale" changes the position divisors: env.observation_type.*_scale)
    obs["mask"]    # (M,)   1.0 where a vehicle is present, 0.0 for padding rows (which are all zero)

    vec = make_vec_env("roundabout", n_envs=24, seed=0)   # worker processes, SAME_STEP autoreset
    with closing(vec): ...                                # closed at the end, workers killed after an error

Contents, top-down:
  1. scenarios, action sets, observation scales (the public constants)
  2. the nine-action vehicle: a lateral reference that can sit half a lane off centre, a finer speed grid
  3. the action type that drives it (paper §II-C, A_new)
  4. the ego/others observation (paper §II-D)
  5. the scenario envs: highway-env's own envs plus the pieces above, registered with gymnasium
  6. make_env / make_vec_env, and the vector env's worker processes: a dead one reported by name, closing

highway-env 1.12.1 facts that shape this file: only the first simulation frame of a policy step
receives the action, so the lateral offset lives on the vehicle; `action_factory` is a closed chain of
names, so the scenario classes build their action type themselves in `define_spaces`.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import multiprocessing
import signal
import os
import time
import traceback

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array, iterate
from highway_env import utils
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

import fastsim

# --------------------------------------------------------------------------------------------------
# 1. Public constants
# --------------------------------------------------------------------------------------------------

SCENARIOS = ("highway", "highway-fast", "intersection", "roundabout")
ACTION_SETS = ("nine", "five")
# "fast": highway-env with fastsim's accelerated road, the same trajectories; "stock": highway-env untouched.
SIMULATORS = ("fast", "stock")

# Observed vehicles per scenario when max_vehicles is not given. The paper's ablation uses 5-20 on
# highway; highway-env's own intersection observation holds 15 rows.
DEFAULT_MAX_VEHICLES = {"highway": 10, "highway-fast": 10, "intersection": 15, "roundabout": 10}

# Divisors that bring each feature to order one: obs * scale gives SI units exactly (up to float32).
#                      x/Δx [m]  y/Δy [m]  vx [m/s]  vy [m/s]  cos  sin
EGO_SCALE = np.array([100.0, 100.0, 20.0, 20.0, 1.0, 1.0])
OTHERS_SCALE = np.array([100.0, 100.0, 20.0, 20.0, 1.0, 1.0])
# The ego's world position is clipped to ±500 m (±5 after scaling). Roundabout and intersection lie
# well inside it; on the straight highway only x saturates, and x carries no information there.
EGO_POSITION_BOUND = 500.0  # [m]
# The paper gives no scales. A scenario's config key "position_scale" = [x, y] (metres per unit) replaces
# the first two divisors of both arrays: on the highway, 100 m puts the 4 m lanes only 0.04 apart in y
# and Δy, and [100, 10] resolves them (0.4 apart, near highway-env's own Kinematics scaling).
DEFAULT_POSITION_SCALE = (100.0, 100.0)  # [m]

# Nine meta-actions (paper §II-C), in this index order.
NINE_ACTIONS = (
    "KEEP",
    "LEFT_HALF", "LEFT_FULL", "RIGHT_HALF", "RIGHT_FULL",
    "FASTER_SMALL", "FASTER_LARGE", "SLOWER_SMALL", "SLOWER_LARGE",
)
# The nine actions' longitudinal five (KEEP and the four speed moves): intersection roads have one lane, so
# lateral actions would do nothing there.
LONGITUDINAL_ACTIONS = ("KEEP", "FASTER_SMALL", "FASTER_LARGE", "SLOWER_SMALL", "SLOWER_LARGE")

# Lateral moves in lanes (negative = left = towards lane index 0) and speed moves in fine-grid steps.
LATERAL_SHIFT = {"LEFT_HALF": -0.5, "LEFT_FULL": -1.0, "RIGHT_HALF": 0.5, "RIGHT_FULL": 1.0}
SPEED_SHIFT = {"FASTER_SMALL": 1, "FASTER_LARGE": 2, "SLOWER_SMALL": -1, "SLOWER_LARGE": -2}
LATERAL_ACTIONS = frozenset(LATERAL_SHIFT) | {"LANE_LEFT", "LANE_RIGHT"}

# Episode length in policy steps (highway-env's "duration", in seconds at 1 Hz). The paper gives none; its
# returns pin the roundabout's down (docs/design.md, "The roundabout's duration"): Table III's returns of
# 17.90-18.28 cannot come from roundabout-v0's 11 steps, since the normalised reward is at most 1 per step,
# and near 10 m/s a step earns 0.90-0.95 (standing 0.833, 8 m/s 0.917, 16 m/s 1.0), so about 20 steps.
# Chosen by runs (bench/roundabout_duration.py): DecisionPerceiver, the paper's settings, seeds 0-2, 1e5 steps,
# the last two evaluations' 300 episodes (seeds + 10000 on, never the test seeds) against Table III's row
# (9.95 ± 2.92 m/s, return 18.05 ± 1.96, 0 %), ranked on those five figures, the smallest rank sum wins:
#     11 s   6.39 ± 2.18 m/s   return  9.87 ± 0.27   0.0 %   rank sum 17
#     17 s   8.27 ± 3.14       return 15.46 ± 0.95   1.7 %            13
#     20 s   8.95 ± 3.66       return 18.19 ± 1.02   0.3 %             9   <- chosen
#     23 s   6.78 ± 3.43       return 20.28 ± 1.30   0.7 %            11
# The other scenarios keep highway-env's own, whose returns match the paper's in scale (docs/design.md).
# highway-env's own (40, 30, 13 and 11 s), which every run trained before the roundabout's change used (args.json
# without a "duration"): `--env-config '{"duration": 11}'` or `--duration 11` gives roundabout-v0 as it ships.
HIGHWAY_ENV_DURATION = {name: base.default_config()["duration"] for name, base in (
    ("highway", HighwayEnv), ("highway-fast", HighwayEnvFast), ("intersection", IntersectionEnv),
    ("roundabout", RoundaboutEnv))}
DURATION = {**HIGHWAY_ENV_DURATION, "roundabout": 20}

# Target speeds of highway-env's five-action set per scenario; the nine-action grid is twice as fine.
DEFAULT_TARGET_SPEEDS = {
    "highway": (20.0, 25.0, 30.0),
    "highway-fast": (20.0, 25.0, 30.0),
    "intersection": (0.0, 4.5, 9.0),
    "roundabout": (0.0, 8.0, 16.0),
}


def fine_speed_grid(coarse) -> np.ndarray:
    """Insert the midpoint between neighbouring target speeds: (20, 25, 30) -> (20, 22.5, 25, 27.5, 30)."""
    coarse = np.asarray(coarse, dtype=float)
    return np.linspace(coarse[0], coarse[-1], 2 * (len(coarse) - 1) + 1)


def _check_choice(what: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {what} {value!r}; choose one of: {', '.join(map(str, allowed))}")


def action_names(name: str, actions: str = "nine") -> list[str]:
    """Index -> meta-action name for a scenario and action set."""
    _check_choice("scenario", name, SCENARIOS)
    _check_choice("action set", actions, ACTION_SETS)
    if actions == "nine":
        return list(LONGITUDINAL_ACTIONS if name == "intersection" else NINE_ACTIONS)
    stock = DiscreteMetaAction.ACTIONS_LONGI if name == "intersection" else DiscreteMetaAction.ACTIONS_ALL
    return [stock[i] for i in range(len(stock))]


def n_actions(name: str, actions: str = "nine") -> int:
    return len(action_names(name, actions))


# --------------------------------------------------------------------------------------------------
# 2. The nine-action vehicle
# --------------------------------------------------------------------------------------------------


class NineActionVehicle(MDPVehicle):
    """An MDPVehicle whose lateral reference may sit half a lane off its target lane's centre.

    The reference is the pair (target_lane_index, lateral_offset): the lateral controller tracks the
    point `lateral_offset` metres from the target lane's centre line (positive towards higher lane
    indices, i.e. to the right; this holds for straight and for the roundabout's circular lanes). The
    offset is stored on the vehicle, so it persists over the frames of a policy step (only the first
    frame receives the action) and over lane-index changes at the end of a lane segment.
    Speed actions move `speed_index` on a fine grid of target speeds, from the *current* speed, as
    highway-env's FASTER/SLOWER do.
    """

    def __init__(self, road, position, heading=0, speed=0, target_lane_index=None,
                 target_speed=None, target_speeds=None, route=None):
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, target_speeds, route)
        self.lateral_offset = 0.0  # [m] from the target lane's centre

    # -- lateral reference, in units of lanes: target lane id + offset / width ---------------------
    def _lane_count(self, lane_index) -> int:
        _from, _to, _ = lane_index
        return len(self.road.network.graph[_from][_to])

    def _lane_width(self, lane_index) -> float:
        lane = self.road.network.get_lane(lane_index)
        return lane.width_at(lane.local_coordinates(self.position)[0])

    def lateral_reference(self) -> float:
        """Where the vehicle is steering to, in lanes: 1.5 means half-way between lanes 1 and 2."""
        return self.target_lane_index[2] + self.lateral_offset / self._lane_width(self.target_lane_index)

    def _set_lateral_reference(self, reference: float) -> None:
        """Store a reference (in lanes), clipped to the road's outermost lane centres.

        The target lane stays the current one when the reference is within half a lane of it, so a
        HALF move keeps the lane and only offsets from it; otherwise the nearest lane becomes the target.
        A lane that is not reachable from here (highway-env's own test) leaves the reference unchanged.
        """
        _from, _to, current = self.target_lane_index
        reference = float(np.clip(reference, 0, self._lane_count(self.target_lane_index) - 1))
        lane_id = current if abs(reference - current) <= 0.5 else int(np.round(reference))
        lane_index = (_from, _to, lane_id)
        if lane_id != current and not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
            return
        self.target_lane_index = lane_index
        self.lateral_offset = (reference - lane_id) * self._lane_width(lane_index)

    # -- highway-env hooks ------------------------------------------------------------------------
    def act(self, action=None) -> None:
        self.follow_road()  # as highway-env does: a lane change applies to the current lane segment
        if action in LATERAL_SHIFT:
            self._set_lateral_reference(self.lateral_reference() + LATERAL_SHIFT[action])
        elif action in SPEED_SHIFT:
            index = self.speed_to_index(self.speed) + SPEED_SHIFT[action]
            self.speed_index = int(np.clip(index, 0, self.target_speeds.size - 1))
            self.target_speed = self.index_to_speed(self.speed_index)
        elif action not in (None, "KEEP", "IDLE"):
            super().act(action)  # the stock five names, should anyone send them
            return
        ControlledVehicle.act(self)  # follow the road, then run both low-level controllers

    def follow_road(self) -> None:
        previous = self.target_lane_index
        super().follow_road()
        if self.target_lane_index != previous and self.lateral_offset:
            # A new lane segment: keep the offset where the road still has room for it, drop it
            # where the road narrows (a single lane, or the offset would point off the road).
            if not 0 <= self.lateral_reference() <= self._lane_count(self.target_lane_index) - 1:
                self.lateral_offset = 0.0

    def steering_control(self, target_lane_index) -> float:
        # Same cascade as ControlledVehicle.steering_control, tracking centre + lateral_offset.
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * (lane_coords[1] - self.lateral_offset)
        heading_command = np.arcsin(np.clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(
            np.clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1)
        )
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return float(np.clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


# The fast path. On all but the first frame of a policy step the ego's act() gets no action; inside
# fastsim's road this copy runs instead, built from fastsim's exact float copies of the stock
# controllers (numpy's np.clip on a scalar costs more than the arithmetic around it). Same statements in the same
# order as act(None) above, so the lockstep tests in test_all.py see the same bytes.
def _act_without_action(vehicle: NineActionVehicle, frame) -> None:
    """NineActionVehicle.act(None) on fastsim's copies: follow_road twice (act()'s own, then
    ControlledVehicle.act's), then steering towards centre + lateral_offset and the stock speed control."""
    for _ in range(2):
        previous = vehicle.target_lane_index
        known = fastsim.follow_road(vehicle, frame)  # (index, lane, coordinates) when the lane was kept
        if vehicle.target_lane_index != previous and vehicle.lateral_offset:  # NineActionVehicle.follow_road
            if not 0 <= vehicle.lateral_reference() <= vehicle._lane_count(vehicle.target_lane_index) - 1:
                vehicle.lateral_offset = 0.0
    steering = fastsim.steering_control(vehicle, frame, frame.kin(vehicle), vehicle.target_lane_index, known,
                                        vehicle.lateral_offset)
    action = {"steering": steering, "acceleration": vehicle.speed_control(vehicle.target_speed)}
    limit = vehicle.MAX_STEERING_ANGLE
    action["steering"] = np.float64(fastsim.clip(steering, -limit, limit))  # ControlledVehicle.act's np.clip
    vehicle.action = action  # Vehicle.act(action)


# The copy runs only while NineActionVehicle's three methods are the code it was checked against, bit for
# bit, by test_all.py's lockstep tests: their fingerprint below. Edit one of them and the class's own
# methods run on every frame instead (a warning says so), so the edit takes effect exactly as on stock
# highway-env; to have the copy again, make it match, run the lockstep tests and update the fingerprint
# (test_all.py's test_the_ego_copy_is_verified_against_the_methods_as_they_read prints the new one).
VERIFIED_ACT_FINGERPRINT = "aa7690c47373f51265a3f63c40ba4a6e7b45bf6627c9d95035ada41dc619dd04"
# steering_offset: wherever follow_road keeps the target lane, the copy is ControlledVehicle.act() steering
# lateral_offset off the lane's centre, so fastsim's compiled frames compute it in their act kernel.
fastsim.register_act(NineActionVehicle, _act_without_action, ("act", "follow_road", "steering_control"),
                     VERIFIED_ACT_FINGERPRINT, steering_offset="lateral_offset")


# --------------------------------------------------------------------------------------------------
# 3. The nine-action type
# --------------------------------------------------------------------------------------------------


class NineMetaAction(DiscreteMetaAction):
    """Discrete(9) meta-actions (or the five longitudinal ones) acting on a NineActionVehicle."""

    def __init__(self, env, target_speeds, longitudinal_only: bool = False, **kwargs) -> None:
        super().__init__(env, target_speeds=fine_speed_grid(target_speeds))
        names = LONGITUDINAL_ACTIONS if longitudinal_only else NINE_ACTIONS
        self.actions = dict(enumerate(names))
        self.actions_indexes = {v: k for k, v in self.actions.items()}

    @property
    def vehicle_class(self):
        return functools.partial(NineActionVehicle, target_speeds=self.target_speeds)

    def get_available_actions(self) -> list[int]:
        vehicle = self.controlled_vehicle
        available = []
        for index, name in self.actions.items():
            if name in LATERAL_SHIFT:
                reference = vehicle.lateral_reference() + LATERAL_SHIFT[name]
                if not 0 <= reference <= vehicle._lane_count(vehicle.target_lane_index) - 1:
                    continue
            elif name in SPEED_SHIFT:
                index_after = vehicle.speed_to_index(vehicle.speed) + SPEED_SHIFT[name]
                if not 0 <= index_after < vehicle.target_speeds.size:
                    continue
            available.append(index)
        return available


# --------------------------------------------------------------------------------------------------
# 4. The ego/others observation (paper §II-D)
# --------------------------------------------------------------------------------------------------


def _kinematics(vehicle) -> np.ndarray:
    """[x, y, vx, vy, cos θ, sin θ] in SI units, world frame."""
    cos_h, sin_h = np.cos(vehicle.heading), np.sin(vehicle.heading)
    return np.array([vehicle.position[0], vehicle.position[1],
                     vehicle.speed * cos_h, vehicle.speed * sin_h, cos_h, sin_h])


def relative_kinematics(ego_state: np.ndarray, other_states: np.ndarray) -> np.ndarray:
    """(K, 6) states of other vehicles -> [Δx, Δy, Δvx, Δvy, cos Δθ, sin Δθ] relative to the ego.

    Positions and velocities are differenced in world axes; the heading is relative, Δθ = θ_i − θ_ego:
    cos Δθ = cᵢc_e + sᵢs_e and sin Δθ = sᵢc_e − cᵢs_e (highway-env would give the absolute heading).
    """
    relative = other_states.copy()
    relative[:, :4] -= ego_state[:4]
    c_e, s_e = ego_state[4], ego_state[5]
    c_i, s_i = other_states[:, 4], other_states[:, 5]
    relative[:, 4] = c_i * c_e + s_i * s_e
    relative[:, 5] = s_i * c_e - c_i * s_e
    return relative


class EgoOthersObservation(ObservationType):
    """Dict observation: the ego state (static input) and up to M surrounding vehicles (dynamic input).

    The M nearest vehicles (Euclidean distance, within highway-env's perception distance of 200 m, in
    front and behind) fill the first rows of "others", nearest first; padding rows are zero with mask 0.
    """

    def __init__(self, env, max_vehicles: int, position_scale=DEFAULT_POSITION_SCALE, **kwargs) -> None:
        super().__init__(env)
        self.max_vehicles = max_vehicles
        try:
            scale = np.array(position_scale, dtype=float)
        except (TypeError, ValueError):
            scale = None
        if scale is None or scale.shape != (2,) or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(f"position_scale must be two positive numbers [x, y] in metres, got {position_scale!r}")
        # This env's divisors: EGO_SCALE and OTHERS_SCALE with the position scale as their first two entries.
        self.ego_scale = np.concatenate([scale, EGO_SCALE[2:]])
        self.others_scale = np.concatenate([scale, OTHERS_SCALE[2:]])

    def space(self) -> spaces.Dict:
        # Bounds follow from the simulator: positions within the clip bound or the perception distance,
        # speeds within ±Vehicle.MAX_SPEED (so relative speeds within twice that).
        m, v_max = self.max_vehicles, Vehicle.MAX_SPEED
        ego_bound = np.array([EGO_POSITION_BOUND, EGO_POSITION_BOUND, v_max, v_max, 1, 1]) / self.ego_scale
        ego_bound = ego_bound.astype(np.float32)
        d = self.env.PERCEPTION_DISTANCE
        others_bound = (np.array([d, d, 2 * v_max, 2 * v_max, 1, 1]) / self.others_scale).astype(np.float32)
        return spaces.Dict({
            "ego": spaces.Box(-ego_bound, ego_bound, dtype=np.float32),
            "others": spaces.Box(np.tile(-others_bound, (m, 1)), np.tile(others_bound, (m, 1)), dtype=np.float32),
            "mask": spaces.Box(0.0, 1.0, shape=(m,), dtype=np.float32),
        })

    def observe(self) -> dict:
        m = self.max_vehicles
        others = np.zeros((m, 6), dtype=np.float32)
        mask = np.zeros(m, dtype=np.float32)
        ego_vehicle = self.observer_vehicle
        ego_state = _kinematics(ego_vehicle)

        candidates = [v for v in self.env.road.vehicles + self.env.road.objects if v is not ego_vehicle]
        if candidates and m > 0:
            positions = np.array([v.position for v in candidates])                    # (K, 2)
            distances = np.linalg.norm(positions - ego_vehicle.position, axis=1)      # (K,)
            order = np.argsort(distances, kind="stable")
            nearest = [candidates[i] for i in order[:m] if distances[i] < self.env.PERCEPTION_DISTANCE]
            if nearest:
                states = np.array([_kinematics(v) for v in nearest])                  # (k, 6)
                others[: len(nearest)] = relative_kinematics(ego_state, states) / self.others_scale
                mask[: len(nearest)] = 1.0

        ego_state[:2] = np.clip(ego_state[:2], -EGO_POSITION_BOUND, EGO_POSITION_BOUND)
        return {"ego": (ego_state / self.ego_scale).astype(np.float32), "others": others, "mask": mask}


# --------------------------------------------------------------------------------------------------
# 5. Scenario envs
# --------------------------------------------------------------------------------------------------


class ScenarioMixin:
    """Adds to a highway-env env: the chosen action set, the Dict observation, the accelerated road,
    and the extra `info` fields. Scenario settings live in highway-env's config under new keys:
    "action_set" ("nine"/"five"), "max_vehicles", "position_scale" ([x, y] metres per unit of the
    position features) and "accelerate" (bool); "duration" is set to DURATION's (the paper's roundabout)."""

    scenario: str

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "action_set": "nine",
            "max_vehicles": DEFAULT_MAX_VEHICLES[cls.scenario],
            "position_scale": list(DEFAULT_POSITION_SCALE),
            "accelerate": True,
            "duration": DURATION[cls.scenario],
        })
        return config

    def define_spaces(self) -> None:
        # highway-env's action_factory only knows its own names, so build both types here.
        self.observation_type = EgoOthersObservation(self, self.config["max_vehicles"],
                                                     self.config["position_scale"])
        longitudinal_only = self.scenario == "intersection"
        if self.config["action_set"] == "nine":
            self.action_type = NineMetaAction(self, DEFAULT_TARGET_SPEEDS[self.scenario], longitudinal_only)
        else:
            self.action_type = DiscreteMetaAction(
                self, target_speeds=DEFAULT_TARGET_SPEEDS[self.scenario], lateral=not longitudinal_only
            )
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _accelerate_road(self) -> None:
        if self.config["accelerate"]:  # False: stock highway-env, untouched
            fastsim.accelerate_road(self.road)

    def _simulate(self, action=None) -> None:
        # highway-env's own loop over a policy step's frames; on an accelerated road its frames share one
        # check of the vehicle classes and of each vehicle, and run several at a time in one compiled call
        # where they can (fastsim/steps.py says why that is exact)
        fastsim.simulate(self, super()._simulate, action)

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        arrived = self.scenario == "intersection" and bool(self.has_arrived(self.vehicle))
        # Early termination (paper's metric): the episode ends now, before the time limit, and not by
        # arriving at the goal -- a crash, or leaving the road where that is terminal.
        info["early_termination"] = bool(self._is_terminated()) and not arrived
        info["crashed"] = bool(self.vehicle.crashed)
        info["speed"] = float(self.vehicle.speed)
        if self.scenario == "intersection":
            info["arrived"] = arrived
        return info


class HighwayScenario(ScenarioMixin, HighwayEnv):
    """The paper's Highway: highway-v0 settings (4 lanes, 50 vehicles, 40 s, 15 Hz simulation)."""

    scenario = "highway"

    def _create_road(self) -> None:
        super()._create_road()
        self._accelerate_road()

    def _rewards(self, action) -> dict:
        rewards = super()._rewards(action)
        # Right-lane term on the lateral reference, so a half-lane offset earns half a lane's worth.
        if isinstance(self.vehicle, NineActionVehicle):
            lanes = len(self.road.network.all_side_lanes(self.vehicle.lane_index))
            rewards["right_lane_reward"] = float(np.clip(self.vehicle.lateral_reference() / max(lanes - 1, 1), 0, 1))
        return rewards


class HighwayFastScenario(HighwayScenario, HighwayEnvFast):
    """highway-fast-v0 settings: 5 Hz, 20 vehicles, 3 lanes, 30 s, and no traffic-traffic collision
    checks. A different, easier task than Highway, for quick experiments."""

    scenario = "highway-fast"


class IntersectionIDMVehicle(IDMVehicle):
    """The intersection's traffic. highway-env's intersection sets DISTANCE_WANTED and COMFORT_ACC_* on
    the class of its other vehicles, IDMVehicle itself by default, which changes every later scenario's
    traffic in the same process (and in worker processes forked from it). On this subclass the change
    stays with the intersection; its own traffic is the same."""


class IntersectionScenario(ScenarioMixin, IntersectionEnv):
    """highway-env's intersection-v0: an unprotected left turn at a four-way crossing, 13 s."""

    scenario = "intersection"

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config["other_vehicles_type"] = f"{__name__}.IntersectionIDMVehicle"
        return config

    def _make_road(self) -> None:
        super()._make_road()
        self._accelerate_road()

    def _make_vehicles(self, n_vehicles: int = 10) -> None:
        # highway-env's own; on an accelerated road its 45 warm-up frames are checked once and run several at
        # a time in one compiled call, as a policy step's are (ScenarioMixin._simulate, fastsim/steps.py)
        fastsim.make_vehicles(self, super()._make_vehicles, n_vehicles)


class RoundaboutScenario(ScenarioMixin, RoundaboutEnv):
    """highway-env's roundabout-v0 (enter, interact with the traffic in the ring, exit at the goal) for 20 s,
    the paper's episode, where highway-env's is 11 s (DURATION above)."""

    scenario = "roundabout"

    def _make_road(self) -> None:
        super()._make_road()
        self._accelerate_road()

    def _rewards(self, action) -> dict:
        rewards = super()._rewards(action)
        # highway-env hard-codes the five-action indices (0, 2) for the lane-change term and normalises
        # the speed index by the default three-speed grid; use the action's name and the vehicle's grid.
        name = self.action_type.actions[int(action)]
        rewards["lane_change_reward"] = name in LATERAL_ACTIONS
        grid = getattr(self.vehicle, "target_speeds", MDPVehicle.DEFAULT_TARGET_SPEEDS)
        rewards["high_speed_reward"] = MDPVehicle.get_speed_index(self.vehicle) / (len(grid) - 1)
        return rewards


SCENARIO_CLASSES = {
    "highway": HighwayScenario,
    "highway-fast": HighwayFastScenario,
    "intersection": IntersectionScenario,
    "roundabout": RoundaboutScenario,
}


def env_id(name: str) -> str:
    """The gymnasium id under which a scenario is registered."""
    return f"DecisionPerceiver/{name}-v0"


for _name, _cls in SCENARIO_CLASSES.items():
    if env_id(_name) not in gym.registry:
        gym.register(id=env_id(_name), entry_point=f"{__name__}:{_cls.__name__}")


# --------------------------------------------------------------------------------------------------
# 6. Factories
# --------------------------------------------------------------------------------------------------


def make_env(name: str, actions: str = "nine", max_vehicles: int | None = None, seed: int | None = None,
             render_mode: str | None = None, config: dict | None = None, accelerate: bool | None = None,
             position_scale=None) -> gym.Env:
    """Build one scenario env.

    name: one of SCENARIOS. actions: "nine" (paper's A_new) or "five" (highway-env's standard set).
    max_vehicles: rows of obs["others"] (default per scenario). seed: seeds the first reset and the
    action space. config: merged over the scenario's highway-env config, e.g. {"vehicles_count": 0}.
    accelerate: use fastsim's accelerated road (identical trajectories); False gives stock highway-env.
    None (the default): config["accelerate"] where config sets it (train.py's --env-config), else True.
    position_scale: [x, y] metres per unit of the observed positions (None: config's, else [100, 100]).
    """
    _check_choice("scenario", name, SCENARIOS)
    _check_choice("action set", actions, ACTION_SETS)
    if max_vehicles is None:
        max_vehicles = DEFAULT_MAX_VEHICLES[name]
    if isinstance(max_vehicles, bool) or not isinstance(max_vehicles, (int, np.integer)) or max_vehicles < 1:
        raise ValueError(f"max_vehicles must be an integer >= 1, got {max_vehicles!r}")
    full_config = dict(config or {})
    if accelerate is None:
        accelerate = full_config.get("accelerate", True)
    elif "accelerate" in full_config and bool(full_config["accelerate"]) != bool(accelerate):
        raise ValueError(f"accelerate={accelerate!r} contradicts config['accelerate']={full_config['accelerate']!r}")
    if position_scale is not None:
        if "position_scale" in full_config and list(full_config["position_scale"]) != list(position_scale):
            raise ValueError(f"position_scale={position_scale!r} contradicts "
                             f"config['position_scale']={full_config['position_scale']!r}")
        full_config["position_scale"] = list(position_scale)
    full_config.update({"action_set": actions, "max_vehicles": int(max_vehicles), "accelerate": bool(accelerate)})
    env = gym.make(env_id(name), config=full_config, render_mode=render_mode)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def _worker_env(name: str, seed: int | None, kwargs: dict) -> gym.Env:
    """Builds a worker process's env (and, once, an env in the main process: WorkerProcessVectorEnv reads
    the spaces from it, so the process settings below apply to worker processes only)."""
    if multiprocessing.parent_process() is not None:
        # Ctrl-C reaches every process of the terminal's process group and Slurm's SIGTERM every process
        # of the job. The main process handles both (train.py first writes a checkpoint, which needs the
        # workers alive and answering), then closes its workers; so a worker ignores them.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        torch.set_num_threads(1)  # 2 cores: torch threads in every worker would oversubscribe them
    return make_env(name, seed=seed, **kwargs)


def default_workers(n_envs: int) -> int:
    """Worker processes for n_envs envs: two per CPU core this process may use, at most one per env.
    (24 processes of one env each, on 2 cores, spend time waking and passing messages: 4 of 6 envs each
    train 1.09x faster on the intersection, 1.15x on the roundabout; bench/README.md.)"""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n_envs, 2 * cores))


def make_vec_env(name: str, n_envs: int, seed: int | None = None, asynchronous: bool = True,
                 workers: int | None = None, **make_env_kwargs) -> gym.vector.VectorEnv:
    """n_envs copies of a scenario, env i seeded with seed + i, autoreset in SAME_STEP mode.

    asynchronous: the envs in worker processes (WorkerProcessVectorEnv; `workers` of them, each stepping
    its share in turn, default_workers(n_envs) when None), else all in this process (SyncVectorEnv).
    Either way every env gives the same observations, rewards and infos.
    SAME_STEP: when an episode ends, the returned observation is already the next episode's first one
    and info["final_obs"] (masked by info["_final_obs"]) holds the last one, for bootstrapping at truncation.
    """
    _check_choice("scenario", name, SCENARIOS)
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                or not 1 <= workers <= n_envs):
        raise ValueError(f"workers must be an integer from 1 to n_envs ({n_envs}), got {workers!r}")
    make_env_kwargs.pop("seed", None)
    seeds = [None if seed is None else seed + i for i in range(n_envs)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if asynchronous:
        env_fns = [functools.partial(_worker_env, name, env_seed, make_env_kwargs) for env_seed in seeds]
        return WorkerProcessVectorEnv(env_fns, workers or default_workers(n_envs))
    env_fns = [functools.partial(make_env, name, seed=env_seed, **make_env_kwargs) for env_seed in seeds]
    return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=mode)


class WorkerDiedError(RuntimeError):
    """An environment worker process died (killed, out of memory); the message names it and its exit code."""


# A dead worker, seen from this process: we hold the only other end of its pipe, so its death shows as
# a closed pipe (end of file on receive, a broken pipe on send), never as a hang.
_DEAD_PIPE_ERRORS = (EOFError, BrokenPipeError, ConnectionResetError)


def _worker(pipe, parent_pipe, env_fns: list) -> None:
    """A worker process: builds its share of the envs, then answers the main process's commands, stepping
    its envs one after another. SAME_STEP autoreset as gymnasium's AsyncVectorEnv worker does it: an env
    whose episode ends is reset at once, its last observation and info go in final_obs and final_info."""
    parent_pipe.close()
    worker_envs = [env_fn() for env_fn in env_fns]
    last_obs = [None] * len(worker_envs)  # what a reset that leaves an env out (reset_mask) returns for it
    while True:
        command, data = pipe.recv()
        try:
            if command == "reset":
                seeds, options, reset_mask = data
                reply = []
                for i, env in enumerate(worker_envs):
                    info = {}
                    if reset_mask[i]:
                        last_obs[i], info = env.reset(seed=seeds[i], options=options)
                    reply.append((last_obs[i], info))
            elif command == "step":
                reply = []
                for i, (env, action) in enumerate(zip(worker_envs, data)):
                    obs, reward, terminated, truncated, info = env.step(action)
                    if terminated or truncated:
                        reset_obs, reset_info = env.reset()
                        obs, info = reset_obs, {"final_info": info, "final_obs": obs, **reset_info}
                    last_obs[i] = obs
                    reply.append((obs, reward, terminated, truncated, info))
            elif command == "call":
                name, args, kwargs = data
                attributes = [env.get_wrapper_attr(name) for env in worker_envs]
                reply = [a(*args, **kwargs) if callable(a) else a for a in attributes]
            elif command == "set_attr":
                name, values = data
                for env, value in zip(worker_envs, values):
                    env.set_wrapper_attr(name, value)
                reply = None
            elif command == "close":
                for env in worker_envs:
                    env.close()
                pipe.send((True, None))
                return
            else:
                raise ValueError(f"unknown worker command {command!r}")
        except Exception as error:  # sent to the main process, which raises it
            error.add_note("(in an environment worker process)\n" + traceback.format_exc())
            try:
                pipe.send((False, error))
            except Exception:  # an error that cannot be pickled
                pipe.send((False, RuntimeError(traceback.format_exc())))
            continue
        pipe.send((True, reply))


class WorkerProcessVectorEnv(gym.vector.VectorEnv):
    """num_envs envs in `workers` processes, each stepping its contiguous share of them in turn, with
    what gymnasium's AsyncVectorEnv gives in SAME_STEP mode: the same observations, rewards and infos
    (each env's info added in env order, `_add_info`), final_obs and final_info, reset's reset_mask.
    Plus what a long run needs: a worker that dies is a WorkerDiedError naming it (not a pipe error),
    and close() kills the workers where asking them would wait forever."""

    def __init__(self, env_fns: list, workers: int):
        self.num_envs = len(env_fns)
        probe = env_fns[0]()  # the spaces and the metadata, read once in this process
        self.metadata = {**probe.metadata, "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        self.render_mode = probe.render_mode
        self.single_observation_space, self.single_action_space = probe.observation_space, probe.action_space
        probe.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        # shares[w]: the env indices worker w steps, contiguous, sizes differing by at most one
        self.shares = [share.tolist() for share in np.array_split(np.arange(self.num_envs), workers)]
        self.parent_pipes, self.processes = [], []
        for w, share in enumerate(self.shares):
            parent_pipe, child_pipe = multiprocessing.Pipe()
            process = multiprocessing.Process(
                target=_worker, name=f"Worker<{type(self).__name__}>-{w}", daemon=True,
                args=(child_pipe, parent_pipe, [env_fns[i] for i in share]))
            process.start()
            child_pipe.close()
            self.parent_pipes.append(parent_pipe)
            self.processes.append(process)

    def _split(self, per_env: list) -> list[list]:
        """One item per env -> each worker's share of the items."""
        return [[per_env[i] for i in share] for share in self.shares]

    def _command(self, command: str, per_worker: list) -> list:
        """Send each worker the command with its item of per_worker; returns the replies' items, one per
        env in env order (none for set_attr). Every worker's reply is read before an error is raised."""
        with self._reporting_dead_workers():
            for pipe, data in zip(self.parent_pipes, per_worker):
                pipe.send((command, data))
            replies = [pipe.recv() for pipe in self.parent_pipes]
        for ok, reply in replies:
            if not ok:
                raise reply
        return [item for _, reply in replies if reply is not None for item in reply]

    def _batched(self, observations: list, infos: list) -> tuple:
        """Per-env observations and infos -> the batched observation and info dict, as gymnasium's."""
        batched_infos = {}
        for i, info in enumerate(infos):
            batched_infos = self._add_info(batched_infos, info, i)
        empty = create_empty_array(self.single_observation_space, self.num_envs)
        return concatenate(self.single_observation_space, observations, empty), batched_infos

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, (int, np.integer)):
            seed = [None if seed is None else seed + i for i in range(self.num_envs)]
        if len(seed) != self.num_envs:
            raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, got {len(seed)}")
        options = dict(options or {})
        reset_mask = [bool(m) for m in options.pop("reset_mask", np.ones(self.num_envs, dtype=bool))]
        if len(reset_mask) != self.num_envs:
            raise ValueError(f"options['reset_mask'] must have {self.num_envs} entries, got {len(reset_mask)}")
        per_worker = [(seeds, options, mask) for seeds, mask in zip(self._split(seed), self._split(reset_mask))]
        results = self._command("reset", per_worker)
        return self._batched([obs for obs, _ in results], [info for _, info in results])

    def step(self, actions):
        results = self._command("step", self._split(list(iterate(self.action_space, actions))))
        observations, infos = self._batched([r[0] for r in results], [r[4] for r in results])
        rewards = np.array([r[1] for r in results], dtype=np.float64)
        terminations = np.array([r[2] for r in results], dtype=np.bool_)
        truncations = np.array([r[3] for r in results], dtype=np.bool_)
        return observations, rewards, terminations, truncations, infos

    def call(self, name: str, *args, **kwargs) -> tuple:
        return tuple(self._command("call", [(name, args, kwargs)] * len(self.shares)))

    def set_attr(self, name: str, values) -> None:
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"set_attr needs one value per env ({self.num_envs}), got {len(values)}")
        self._command("set_attr", [(name, share) for share in self._split(list(values))])

    @contextlib.contextmanager
    def _reporting_dead_workers(self):
        try:
            yield
        except _DEAD_PIPE_ERRORS:
            raise WorkerDiedError(self.dead_workers_message()) from None

    def dead_workers_message(self) -> str:
        deadline = time.monotonic() + 1.0  # its pipe may close a moment before its exit code is known
        while not any(p.exitcode is not None for p in self.processes) and time.monotonic() < deadline:
            time.sleep(0.01)
        dead = [f"worker {i} (exit code {p.exitcode})" for i, p in enumerate(self.processes) if p.exitcode is not None]
        return f"an environment worker process died: {', '.join(dead) or 'a worker'}"

    def close_extras(self, terminate: bool = False, **kwargs) -> None:
        """Ask each worker to close its envs; after an error (terminate), or with a dead worker, kill
        them instead: SIGKILL, since they ignore SIGTERM (see _worker_env)."""
        if not terminate and all(p.exitcode is None for p in self.processes):
            try:
                self._command("close", [None] * len(self.shares))
            except Exception:  # a worker died, or failed to close its envs
                terminate = True
        for process in self.processes:
            if terminate and process.is_alive():
                process.kill()
            process.join()
        for pipe in self.parent_pipes:
            pipe.close()


@atexit.register  # registered after multiprocessing's own exit hook, so it runs before it
def _kill_unclosed_workers() -> None:
    """At exit, kill the workers of a vector env that was never closed (an error while it started, a
    script that did not close it): multiprocessing would end them with SIGTERM, which they ignore, then
    wait for them forever."""
    for process in multiprocessing.active_children():
        if process.name.startswith(f"Worker<{WorkerProcessVectorEnv.__name__}>"):
            process.kill()


@contextlib.contextmanager
def closing(vec_env: gym.vector.VectorEnv):
    """`with closing(vec_env):` closes it when the block ends. After an exception the workers are killed
    rather than asked: one may be dead, or half-way through a step whose answers were never read."""
    try:
        yield vec_env
    except BaseException:
        vec_env.close(terminate=True)
        raise
    vec_env.close()
