"""A policy step's frames checked once: the loops of frames that highway-env's envs run themselves.

Every frame checks that highway-env's classes still hold the functions of import time, and each vehicle's
own dictionary (known.py). Between two frames of `AbstractEnv._simulate` (the frames of one policy step)
and of the intersection's warm-up in `IntersectionEnv._make_vehicles` nothing runs but `road.act()` and
`road.step()`: the ego's `act(action)` comes before the first frame (steps aligned), rendering needs a
viewer, and the vehicles spawned before or after the warm-up are checked at their first frame. So inside
such a loop the frames may share one `_Checks` (`FastRoad.checked_once`), made at the first frame. Code
that fastsim does not drive (a stock act() or step(), a collision method, prediction or front_distance_to
of a vehicle's own) makes the next frame check everything again (`_Checks.forget`). An edit to a class therefore still
takes effect from the next policy step, or the next frame after such code.

`simulate(env, loop, action)` and `make_vehicles(env, loop, n_vehicles)` run a policy step, and the
intersection's reset with its warm-up, inside that scope with their frames handed to the road at once
(`FastRoad.run_frames`, several in one compiled call where they qualify); envs.py calls them.

`frames_checked_once(env, loop)` gives the context for one call of `loop`, a bound method of the env that
runs frames: the scope only where `loop` is one of the two functions above as imported, their source the
text this reasoning was made on (`VERIFIED_LOOP_FINGERPRINTS`), the road and network exactly fastsim's
classes and the road rules' methods those of import time; else a context that changes nothing.
"""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.regulation import RegulatedRoad

from .known import methods_fingerprint
from .network import FastRoadNetwork
from .regulation import FastRegulatedRoad
from .road import FastRoad

# The loops read for the reasoning above (highway-env 1.12.1), by methods_fingerprint.
VERIFIED_LOOP_FINGERPRINTS = {
    (AbstractEnv, "_simulate"): "7f560dbb345ab013efae02dbedaa54247ea5091cb0957255788ac2647e48418a",
    (IntersectionEnv, "_make_vehicles"): "23a86029d62e736bf0e2391c17f4acfe906d603b81ff8aef4e91524bcb4b344b",
}


def _verified_loops() -> frozenset:
    verified = set()
    for (cls, name), fingerprint in VERIFIED_LOOP_FINGERPRINTS.items():
        if methods_fingerprint(cls, (name,)) == fingerprint:
            verified.add(vars(cls)[name])
        else:
            warnings.warn(f"fastsim: {cls.__name__}.{name} is not the code fastsim read, so its frames are "
                          f"checked one by one", stacklevel=2)
    return frozenset(verified)


_LOOPS = _verified_loops()
_SIMULATE = vars(AbstractEnv)["_simulate"]
_MAKE_VEHICLES = vars(IntersectionEnv)["_make_vehicles"]
# What runs inside a frame of the intersection's road besides FastRoad: RegulatedRoad's own methods.
_RULES = ("step", "enforce_road_rules", "respect_priorities")
_RULES_AT_IMPORT = tuple(vars(RegulatedRoad)[name] for name in _RULES)


def _checked_once_scope(env, loop):
    """FastRoad.checked_once for the env's road while `loop` runs, where that is provably safe (the
    module's docstring); else None."""
    road = getattr(env, "road", None)
    function = getattr(loop, "__func__", None)
    if (function not in _LOOPS or getattr(loop, "__self__", None) is not env
            or type(road) not in (FastRoad, FastRegulatedRoad) or type(road.network) is not FastRoadNetwork):
        return None
    if type(road) is FastRegulatedRoad and tuple(vars(RegulatedRoad).get(name) for name in _RULES) != _RULES_AT_IMPORT:
        return None
    if function is _SIMULATE:
        config = env.config
        frames = int(config["simulation_frequency"] // config["policy_frequency"])
        # The action is applied at the first frame only when the env's frame count is a multiple of
        # `frames`; a viewer renders (and may call back) between frames.
        if env.viewer is not None or config["manual_control"] or frames < 1 or env.steps % frames != 0:
            return None
    return road.checked_once()


def frames_checked_once(env, loop):
    """FastRoad.checked_once for the env's road while `loop` (a bound method of env) runs, where that is
    provably safe (the module's docstring); else a context that does nothing."""
    return _checked_once_scope(env, loop) or contextlib.nullcontext()


def simulate(env, loop, action=None) -> None:
    """`loop(action)`, where loop is the env's bound AbstractEnv._simulate: one policy step's frames.

    Where its frames may share one check (_checked_once_scope), this runs what that loop does, statement for
    statement, with the frames handed to the road at once: the action applied before the first frame (the
    only frame the loop applies it at, steps being aligned), then `road.run_frames(frames, dt)`, which runs
    the frames' act() and step() in their order, several in one compiled call where it can
    (FastRoad.run_frames), and the frame count. _automatic_rendering is left out: without a viewer it does
    nothing. Elsewhere `loop(action)` itself runs, inside frames_checked_once."""
    scope = _checked_once_scope(env, loop)
    if scope is None or loop.__func__ is not _SIMULATE:
        with scope or contextlib.nullcontext():
            loop(action)
        return
    config = env.config
    frames = int(config["simulation_frequency"] // config["policy_frequency"])
    with scope:
        if action is not None:
            env.action_type.act(action)
        env.road.run_frames(frames, 1 / config["simulation_frequency"])
        env.steps += frames
    env.enable_auto_render = False


def make_vehicles(env, loop, n_vehicles: int = 10) -> None:
    """`loop(n_vehicles)`, where loop is the env's bound IntersectionEnv._make_vehicles: the intersection's
    traffic, its 3 x 15 warm-up frames, the challenger and the ego.

    Where its frames may share one check (_checked_once_scope, which also holds its source to the text read,
    VERIFIED_LOOP_FINGERPRINTS), this runs its statements as highway-env 1.12.1 has them, with each second of
    the warm-up's frames handed to the road at once (`road.run_frames`, several in one compiled call where
    they qualify) in place of its list of `(road.act(), road.step(dt))`. Elsewhere `loop(n_vehicles)` itself
    runs, inside frames_checked_once."""
    scope = _checked_once_scope(env, loop)
    if scope is None or loop.__func__ is not _MAKE_VEHICLES:
        with scope or contextlib.nullcontext():
            loop(n_vehicles)
        return
    config = env.config
    with scope:
        # Configure vehicles
        vehicle_type = utils.class_from_path(config["other_vehicles_type"])
        vehicle_type.DISTANCE_WANTED = 7  # Low jam distance
        vehicle_type.COMFORT_ACC_MAX = 6
        vehicle_type.COMFORT_ACC_MIN = -3

        # Random vehicles
        simulation_steps = 3
        for t in range(n_vehicles - 1):
            env._spawn_vehicle(np.linspace(0, 80, n_vehicles)[t])
        for _ in range(simulation_steps):
            env.road.run_frames(config["simulation_frequency"], 1 / config["simulation_frequency"])

        # Challenger vehicle
        env._spawn_vehicle(60, spawn_probability=1.0, go_straight=True, position_deviation=0.1, speed_deviation=0.0)

        # Controlled vehicles
        env.controlled_vehicles = []
        for ego_id in range(0, config["controlled_vehicles"]):
            ego_lane = env.road.network.get_lane((f"o{ego_id % 4}", f"ir{ego_id % 4}", 0))
            destination = config["destination"] or "o" + str(env.np_random.integers(1, 4))
            ego_vehicle = env.action_type.vehicle_class(
                env.road, ego_lane.position(60.0 + 5.0 * env.np_random.normal(1.0), 0.0),
                speed=ego_lane.speed_limit, heading=ego_lane.heading_at(60.0))
            try:
                ego_vehicle.plan_route_to(destination)
                ego_vehicle.speed_index = ego_vehicle.speed_to_index(ego_lane.speed_limit)
                ego_vehicle.target_speed = ego_vehicle.index_to_speed(ego_vehicle.speed_index)
            except AttributeError:
                pass

            env.road.vehicles.append(ego_vehicle)
            env.controlled_vehicles.append(ego_vehicle)
            for v in env.road.vehicles.copy():  # Prevent early collisions
                if v not in env.controlled_vehicles and np.linalg.norm(v.position - ego_vehicle.position) < 20:
                    env.road.vehicles.remove(v)
