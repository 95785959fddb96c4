"""Several frames in one compiled call: a policy step's frames on the kernels' tables, stored back once.

The compiled frames (compiled.py) gather their tables from the vehicle objects and store the results back at
every frame, and that Python is most of a small frame's time. Between two frames of a policy step nothing
but road.act() and road.step() runs (steps.py), so the vehicles' state may stay in the tables from one frame
to the next:
* _k_frames: up to n whole frames, each the compiled acts (_k_lane_positions, _k_idm_acts), a controlled
  vehicle's speed_control, Vehicle.clip_actions, the motion and closest lanes (_k_motion), the IDM timers
  and the collision filter (_k_collision_pairs), committed only once the frame is whole; it stops before a
  frame that needs Python (an act left to its copy, a number not finite, a pair whose handle_collisions
  may act), which then runs the usual way;
* _compiled_frames: where n frames qualify, the tables gathered once (compiled._act_table, and what each
  vehicle's step and collisions read), the kernel called, and what its frames leave on each vehicle stored
  back in the stock types.
FastRoad.run_frames (road.py) calls _compiled_frames; `frames_at_once.FRAMES = False` runs every frame the
usual way (the tests compare both). Only where the kernels compute arcsin, ... pow themselves
(kernels._LIBM_EXACT): with numpy's part between the kernels a frame needs Python between its acts and its
motion.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.objects import RoadObject

from . import compiled, kernels
from .kernels import (
    O_ACCELERATION, O_COLUMNS, O_RESET, O_STEERING, O_TARGET, V_ACT, V_HEADING, V_LANE, V_SPEED, V_TARGET,
    V_TARGET_SPEED, V_TIMER, V_X, V_Y, _jit, _k_collision_pairs, _k_idm_acts, _k_lane_positions, _k_motion)
from .known import _STOCK_IS_COLLIDING, _STOCK_POLYGONS_INTERSECTING
from .lanes import _NUMBER

# Columns of _k_frames' table of what a vehicle's step and collisions read (one row per vehicle): how it
# steps (1 Vehicle.step, 2 IDMVehicle.step, which adds dt to its timer), whether it is crashed, its class's
# MAX_SPEED, MIN_SPEED and KP_A (speed_control's gain, read for a controlled vehicle), LENGTH / 2,
# diagonal / 2, WIDTH / 2, check_collisions and collidable.
(F_HOW, F_CRASHED, F_MAX_SPEED, F_MIN_SPEED, F_KP_A, F_HALF_LENGTH, F_HALF_DIAGONAL, F_HALF_WIDTH, F_CHECK,
 F_COLLIDABLE, F_COLUMNS) = range(11)


@_jit
def _k_frames(table, lanes, facts, n_frames, dt, actions, timer_reset, libm):
    """Up to n_frames whole frames, Road.act() then Road.step(dt), on the tables alone (libm only): each
    frame the compiled acts of every vehicle (_k_lane_positions, _k_idm_acts), a controlled vehicle's
    acceleration speed_control's (KP_A * (target_speed - speed)), Vehicle.clip_actions, the motion and
    closest lanes (_k_motion), the IDM timers, and the collision filter (_k_collision_pairs) on the new
    positions. A frame is committed to table (V_X, V_Y, V_HEADING, V_SPEED, V_LANE, V_TARGET, V_TIMER),
    actions (its clipped (steering, acceleration) per vehicle) and timer_reset (1 where an IDM vehicle's
    timer was set to 0) only once it is whole; the kernel stops before a frame that needs Python: an act
    the kernel leaves to a copy, a number that is not finite, a pair whose handle_collisions may act.
    facts: rows of the F_ columns. Returns the number of frames done (none without libm: the acts between
    the frames would need numpy's arcsin, ... pow)."""
    if not libm:
        return 0
    n, n_lanes = table.shape[0], lanes.shape[0]
    s_all, r_all = np.empty((n_lanes, n)), np.empty((n_lanes, n))
    on_all = np.zeros((n_lanes, n), np.bool_)
    out, motion, states = np.zeros((n, O_COLUMNS)), np.empty((n, 7)), np.empty((n, 4))
    closest, pairs = np.empty(n, np.int64), np.empty((max(n * (n - 1) // 2, 1), 2), np.int64)
    collision_facts = np.empty((n, 9))
    unread, unread_indexes, unread_beta = np.zeros((1, 1)), np.zeros((1, 1), np.int64), np.zeros(1)
    for done in range(n_frames):
        # Road.act(): every vehicle's act, in the road's order (_compiled_acts without copies)
        if not _k_lane_positions(table, lanes, s_all, s_all, r_all, on_all, libm):
            return done
        out[:, :] = 0.0
        out[:, O_TARGET] = table[:, V_TARGET]
        if _k_idm_acts(table, lanes, s_all, r_all, on_all, unread, unread_indexes, out, 0, libm) < n:
            return done
        # Road.step(dt): each vehicle's clip_actions (_clipped_action), then the bicycle model
        for i in range(n):
            speed, steering, acceleration = table[i, V_SPEED], actions[i, 0], actions[i, 1]
            if table[i, V_ACT] == 1.0:
                steering, acceleration = out[i, O_STEERING], out[i, O_ACCELERATION]
            elif table[i, V_ACT] == 2.0:  # ControlledVehicle.act: speed_control(target_speed)
                steering = out[i, O_STEERING]
                acceleration = facts[i, F_KP_A] * (table[i, V_TARGET_SPEED] - speed)
            if facts[i, F_CRASHED]:
                steering, acceleration = 0.0, -1.0 * speed
            if speed > facts[i, F_MAX_SPEED]:
                bound = 1.0 * (facts[i, F_MAX_SPEED] - speed)
                if bound < acceleration:
                    acceleration = bound  # min(acceleration, bound)
            elif speed < facts[i, F_MIN_SPEED]:
                bound = 1.0 * (facts[i, F_MIN_SPEED] - speed)
                if bound > acceleration:
                    acceleration = bound  # max(acceleration, bound)
            motion[i, 0], motion[i, 1], motion[i, 2], motion[i, 3] = steering, acceleration, speed, table[i, V_HEADING]
            motion[i, 4], motion[i, 5], motion[i, 6] = table[i, V_X], table[i, V_Y], facts[i, F_HALF_LENGTH]
        if not _k_motion(motion, unread_beta, dt, states, lanes, closest, libm):
            return done
        # Road.step's pair loop: where a pair may collide, handle_collisions is Python's (the frame is not done)
        for i in range(n):
            collision_facts[i, 0], collision_facts[i, 1] = states[i, 0], states[i, 1]
            collision_facts[i, 2], collision_facts[i, 3] = states[i, 2], states[i, 3]
            collision_facts[i, 4], collision_facts[i, 5] = facts[i, F_HALF_DIAGONAL], facts[i, F_HALF_LENGTH]
            collision_facts[i, 6], collision_facts[i, 7] = facts[i, F_HALF_WIDTH], facts[i, F_CHECK]
            collision_facts[i, 8] = facts[i, F_COLLIDABLE]
        if _k_collision_pairs(collision_facts, dt, pairs) != 0:
            return done
        # the frame is whole: commit it
        for i in range(n):
            actions[i, 0], actions[i, 1] = motion[i, 0], motion[i, 1]
            table[i, V_X], table[i, V_Y], table[i, V_HEADING], table[i, V_SPEED] = states[i, 0], states[i, 1], states[i, 2], states[i, 3]
            table[i, V_LANE] = closest[i]
            if table[i, V_ACT] == 1.0:
                table[i, V_TARGET] = out[i, O_TARGET]
                if out[i, O_RESET]:
                    table[i, V_TIMER], timer_reset[i] = 0.0, 1.0  # self.timer = 0
            if facts[i, F_HOW] == 2.0:
                table[i, V_TIMER] = table[i, V_TIMER] + dt  # IDMVehicle.step: self.timer += dt
    return n_frames

# Several frames in one call: False, one frame at a time (the tests compare both).
FRAMES = True


def _compiled_frames(road, n_frames: int, dt) -> int:
    """Up to n_frames frames of `road.act(); road.step(dt)` in one _k_frames call, where every one of
    them would run the compiled acts with no copy in between, the compiled steps and the compiled collision
    filter (and libm: the kernels compute every function themselves). The vehicles' state is then stored
    back as those frames leave it, in the stock types. Returns the number of frames run; 0, with nothing
    changed, where the frames do not qualify (then the caller runs a frame the usual way)."""
    vehicles = road.vehicles
    if (not (FRAMES and kernels._LIBM_EXACT and compiled._acts_compilable(vehicles) and compiled._steps_compilable(vehicles))
            or road.objects or road.record_history or type(dt) not in _NUMBER
            or RoadObject._is_colliding is not _STOCK_IS_COLLIDING
            or utils.are_polygons_intersecting is not _STOCK_POLYGONS_INTERSECTING):
        return 0
    if any(v.impact is not None for v in vehicles):
        return 0  # a collision's impact to apply: _compiled_steps' copy (and, as a rule, touching pairs: Python's)
    checks = road._checks()
    frame = road._frame(checks)
    if not (frame.intact and frame.fast_closest and checks.intact):
        return 0
    acts = [frame.act_of(v) for v in vehicles]
    if None in acts:
        return 0
    found = compiled._act_table(road, frame, acts)
    if found is None:
        return 0
    rows, table, (indexes, lane_objects, lane_table, _) = found
    if len({id(v.position) for v in vehicles}) != len(vehicles):
        return 0
    facts, hows = [], []
    for v, row in zip(vehicles, rows):
        how = frame.step_of(v, dt)
        act = row[V_ACT]
        if (act == -1.0 or not how or v.road is not road or type(v.action) is not dict
                or not (checks.vehicle(v).collisions and v.LENGTH > 0 and v.WIDTH > 0)):
            return 0
        # (a controlled row's acceleration is the stock speed_control's: act_of gives a copy only where
        # speed_control resolves to it, known.py)
        constants = (v.MAX_SPEED, v.MIN_SPEED, v.KP_A if act == 2.0 else 0.0)
        if not all(type(c) in _NUMBER for c in constants):
            return 0
        facts.append((how, bool(v.crashed), *constants, v.LENGTH / 2, float(v.diagonal) / 2, v.WIDTH / 2,
                      bool(v.check_collisions), bool(v.collidable)))
        hows.append(how)
    actions, timer_reset = np.zeros((len(vehicles), 2)), np.zeros(len(vehicles))
    done = _k_frames(table, lane_table, np.array(facts, dtype=float), n_frames, float(dt), actions, timer_reset,
                     kernels._LIBM_EXACT)
    if not done:
        return 0
    # What the frames leave on each vehicle, as _compiled_acts and _compiled_steps store it
    memo = frame.memo
    memo.clear()  # (positions have moved: only a cache, emptied as Road.step empties it)
    for v, row, how, state, (steering, acceleration), reset in zip(
            vehicles, rows, hows, table.tolist(), actions.tolist(), timer_reset.tolist()):
        position = v.position
        position[0], position[1] = state[V_X], state[V_Y]
        v.heading = np.float64(state[V_HEADING])
        v.speed = np.float64(state[V_SPEED]) if type(v.speed) is np.float64 else state[V_SPEED]
        lane = int(state[V_LANE])
        v.lane_index, v.lane = indexes[lane], lane_objects[lane]
        if row[V_ACT] == 1.0 and state[V_TARGET] != row[V_TARGET]:
            v.target_lane_index = indexes[int(state[V_TARGET])]
        if how == 2:  # timer += dt after each frame; a timer reset to 0 (an int) is a float after it
            v.timer = np.float64(state[V_TIMER]) if type(v.timer) is np.float64 and not reset else state[V_TIMER]
        if row[V_ACT] == 0.0:  # a crashed IDM vehicle's act returns at once: clip_actions writes into its dict
            v.action["steering"], v.action["acceleration"] = steering, acceleration
        else:
            v.action = {"steering": steering, "acceleration": acceleration}
    return done


def _warm_up() -> None:
    """Compile _k_frames (or load it from numba's cache beside this file) in the importing process, as
    kernels._warm_up does for the others."""
    lanes, table = kernels._warm_up_tables()
    for libm in (False, True):
        _k_frames(table.copy(), lanes, np.ones((1, F_COLUMNS)), 1, 0.1, np.zeros((1, 2)), np.zeros(1), libm)


if kernels._KERNELS_EXACT:
    _warm_up()
