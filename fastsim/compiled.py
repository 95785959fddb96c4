"""Compiled frames, the road's side: the tables a frame's kernels read, gathered from the road's vehicles and
lanes, and what the kernels computed, stored back on the vehicles in the stock types.

kernels.py holds the arithmetic (the numba kernels, and numpy's part between them); this file decides
whether a frame can run compiled and moves the numbers:
* _motion_lanes, _act_lanes: the network's lane table (kept on the network until add_lane), where every
  lane is a StraightLane, SineLane or CircularLane running highway-env's own methods on finite numbers;
* _compiled_acts: Road.act() with the IDM vehicles' acts compiled, and the copies that the kernel leaves
  (the ego's, a lane's end) run in the road's order in between;
* _compiled_steps, _compiled_collisions: Road.step()'s motion and closest lanes, and _collisions' filter.
Each returns "no" (False or None) before anything is stored where a frame does not qualify, and the frame
runs batched.py's path (or the copies) instead. Kernels and flags are read through the kernels module
(`kernels._k_idm_acts`, `kernels.KERNELS`), so that a switch or a monkeypatch there reaches every caller."""

from __future__ import annotations

import math
import operator

import numpy as np
from highway_env import utils
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import RoadObject

from . import batched, copies, kernels
from .frame import _Frame
from .known import _CONTROLLED_ACTS, _STOCK_IS_COLLIDING, _STOCK_POLYGONS_INTERSECTING, _Checks
from .kernels import (
    L_AMPLITUDE, L_C0, L_C1, L_COLUMNS, L_CX, L_CY, L_DEAD_END, L_DIRECTION, L_FORBIDDEN, L_HAS_LIMIT, L_HEADING,
    L_KIND, L_L0, L_L1, L_LEFT, L_LENGTH, L_LIMIT, L_PHASE, L_PULSATION, L_RADIUS, L_RIGHT, L_SEGMENT,
    L_START_PHASE, L_SX, L_SY, L_VEHICLE_LENGTH, L_WIDTH, O_ACCELERATION, O_COLUMNS, O_RESET, O_TARGET, V_ACT,
    V_TARGET)
from .lanes import _LANE_KINDS, _NORM_IS_SQRT_DOT, _NUMBER, CIRCULAR, SINE
from .network import FastRoadNetwork


def _motion_row(lane, kind: int, length: float) -> list | None:
    """The lane's row of the table kernels._k_motion reads, or None where a number is not a finite float (or an
    int, or an int64 start below 2**53, which convert exactly) or an array not a 2-vector."""
    def vector(a):
        if type(a) is not np.ndarray or a.shape != (2,) or a.dtype not in (np.float64, np.int64):
            return None
        values = a.tolist()
        return values if all(abs(v) < 2**53 for v in values) else None  # (NaN fails too)

    row = [0.0] * L_COLUMNS
    row[L_KIND], row[L_LENGTH] = kind, length
    if kind == CIRCULAR:
        center, numbers = vector(lane.center), (lane.radius, lane.start_phase, lane.direction)
        if center is None or not all(type(n) in _NUMBER for n in numbers):
            return None
        row[L_CX], row[L_CY] = center
        row[L_RADIUS], row[L_START_PHASE], row[L_DIRECTION] = map(float, numbers)
    else:
        start, direction, lateral = vector(lane.start), vector(lane.direction), vector(lane.direction_lateral)
        if start is None or direction is None or lateral is None or lane.direction.dtype != np.float64 \
                or lane.direction_lateral.dtype != np.float64 or type(lane.heading) not in _NUMBER:
            return None
        row[L_SX], row[L_SY], row[L_C0], row[L_C1], row[L_L0], row[L_L1] = start + direction + lateral
        row[L_HEADING] = float(lane.heading)
        if kind == SINE:
            numbers = (lane.amplitude, lane.pulsation, lane.phase)
            if not all(type(n) in _NUMBER for n in numbers):
                return None
            row[L_AMPLITUDE], row[L_PULSATION], row[L_PHASE] = map(float, numbers)
    return row if all(math.isfinite(v) for v in row) else None


def _motion_lanes(network, lane_types: frozenset):
    """(lane indexes, lanes, their rows for the kernels, {lane index: row}) when every lane of the network
    is a StraightLane, SineLane or CircularLane running highway-env's own methods (its class in
    lane_types) on numbers _motion_row takes, else None. Kept on the network until add_lane."""
    indexes, lanes, _, facts = network._lane_table()
    cached = network.__dict__.get("_fastsim_motion_lanes")
    if cached is None or cached[0] is not network._fastsim_lanes:
        found = None
        rows = [_motion_row(lane, kind, length) if kind else None for lane, (_, kind, length, _) in zip(lanes, facts)]
        kinds = [kind for _, kind, _, _ in facts]
        if lanes and None not in rows and (CIRCULAR not in kinds or _NORM_IS_SQRT_DOT):
            row_of = {index: k for k, index in enumerate(indexes)}
            found = (indexes, lanes, np.array(rows, dtype=float), row_of, frozenset(type(lane) for lane in lanes))
        cached = network.__dict__["_fastsim_motion_lanes"] = (network._fastsim_lanes, found)
    found = cached[1]
    if found is None or not found[4] <= lane_types:
        return None  # (a lane class whose methods were replaced since)
    return found[:4]


_LANE_ATTRIBUTES = operator.attrgetter("width", "speed_limit", "VEHICLE_LENGTH", "forbidden")


def _act_lanes(network, frame: _Frame):
    """(lane indexes, lanes, the lane table, {lane index: row}) for kernels._k_idm_acts: _motion_lanes' rows with
    each lane's side lanes, road segment and whether it is a dead end (kept on the network until
    add_lane; the dead ends cleared while next_lane is not the code of import time), and its width, speed
    limit, forbidden flag and VEHICLE_LENGTH (the rows are rebuilt when one of them is not the object it was);
    None where _motion_lanes refuses the network or an attribute is not a number the kernel computes with
    exactly. Read once per _Checks: every frame, or once per policy step inside FastRoad.checked_once (only
    code fastsim does not drive could change a lane or the network's methods, and it makes new checks)."""
    known = frame.checks.lanes.get(id(network))
    if known is None or known[0] is not network:
        known = frame.checks.lanes[id(network)] = (network, _read_act_lanes(network, frame))
    return known[1]


def _read_act_lanes(network, frame: _Frame):
    """_act_lanes, read from the network and its lanes now."""
    if type(network).side_lanes is not RoadNetwork.side_lanes:
        return None
    motion = _motion_lanes(network, frame.lane_types)
    if motion is None:
        return None
    indexes, lanes, motion_rows, row_of = motion
    cached = network.__dict__.get("_fastsim_act_lanes")
    if cached is None or cached[0] is not motion_rows:
        rows = motion_rows.copy()
        segments = {}
        found = (indexes, lanes, rows, row_of)
        for k, index in enumerate(indexes):
            side = RoadNetwork.side_lanes(network, index)  # id - 1, then id + 1, on the same segment
            left = [row_of.get(s) for s in side if s[2] == index[2] - 1]
            right = [row_of.get(s) for s in side if s[2] == index[2] + 1]
            if None in left or None in right:
                found = None  # a side lane the graph does not hold
                break
            rows[k, L_LEFT], rows[k, L_RIGHT] = (left or [-1])[0], (right or [-1])[0]
            rows[k, L_SEGMENT] = segments.setdefault(index[:2], len(segments))
            # next_lane's graph[_to] raises KeyError (a plain dict: no __missing__ to add the key), after
            # it called the lane's position (the class's, checked each frame by _next_lane_as_imported)
            rows[k, L_DEAD_END] = (type(network.graph) is dict and index[1] not in network.graph
                                   and "position" not in vars(lanes[k]))
        cached = network.__dict__["_fastsim_act_lanes"] = [motion_rows, found, None, None]
    found = cached[1]
    if found is None:
        return None
    values = list(map(_LANE_ATTRIBUTES, found[1]))
    flat = [value for lane_values in values for value in lane_values]
    if cached[2] is None or not all(map(operator.is_, flat, cached[2])):
        indexes, lanes, rows, row_of = found
        rows = rows.copy()
        for k, (width, limit, vehicle_length, forbidden) in enumerate(values):
            if (type(width) not in _NUMBER or type(vehicle_length) not in _NUMBER or type(forbidden) is not bool
                    or (limit is not None and (type(limit) not in _NUMBER or not limit > 0))):
                return None
            rows[k, L_WIDTH], rows[k, L_VEHICLE_LENGTH], rows[k, L_FORBIDDEN] = width, vehicle_length, forbidden
            rows[k, L_HAS_LIMIT], rows[k, L_LIMIT] = limit is not None, 0.0 if limit is None else limit
        if not np.isfinite(rows).all():
            return None
        cached[2], cached[3] = flat, (indexes, lanes, rows, row_of)
    if not _next_lane_as_imported(network):
        indexes, lanes, rows, row_of = cached[3]
        rows = rows.copy()
        rows[:, L_DEAD_END] = 0.0  # the copies call next_lane at every lane's end
        return indexes, lanes, rows, row_of
    return cached[3]


# What network.next_lane runs at a dead end without a route (kernels._k_idm_acts keeps the target there
# itself): highway-env's next_lane and get_lane, and the lane's position.
_NEXT_LANE_AT_IMPORT = (RoadNetwork.next_lane, RoadNetwork.get_lane) + tuple(cls.position for cls in _LANE_KINDS)


def _next_lane_as_imported(network) -> bool:
    """Whether next_lane at a dead end, and what it calls there, is the code of import time."""
    cls = type(network)
    return ((cls.next_lane, cls.get_lane) + tuple(lane_cls.position for lane_cls in _LANE_KINDS) == _NEXT_LANE_AT_IMPORT
            and "next_lane" not in vars(network) and "get_lane" not in vars(network))


# Where numpy computes arcsin, ... pow between the kernels (kernels._LIBM_EXACT False: numpy's own loops
# out of reach, as on a numpy of another layout, and the C library's differing from them, as on AVX-512), a
# frame's compiled acts cost a dozen numpy calls more, whatever its size: on the roundabout's frames of
# 5 vehicles the copies ran 1.11x faster per env step, while on the intersection's (8 on average) the
# compiled acts stayed ahead (bench/README.md). There, frames of fewer vehicles act on the copies.
NUMPY_ACTS_MIN_VEHICLES = 6


def _acts_compilable(vehicles: list) -> bool:
    """Whether Road.act() may compile this frame's IDM vehicles' acts: any number of them where the kernels
    compute the five functions themselves, NUMPY_ACTS_MIN_VEHICLES or more where numpy computes them."""
    minimum = 1 if kernels._LIBM_EXACT else NUMPY_ACTS_MIN_VEHICLES
    return batched.BATCH and kernels.KERNELS and kernels._KERNELS_EXACT and len(vehicles) >= minimum


# A controlled vehicle's row: the IDM constants are unread, the steering's own follow (kernels._CONTROL_COLUMNS)
_NO_IDM_CONSTANTS = [1.0] * (len(kernels._IDM_COLUMNS) - len(kernels._CONTROL_COLUMNS))


def _act_table(road, frame: _Frame, acts: list):
    """(rows, the act table of kernels._k_idm_acts, its lanes as _act_lanes gives them) for the road's
    vehicles and their copies `acts`, or None where the frame does not qualify for the compiled acts."""
    vehicles = road.vehicles
    if not (kernels.KERNELS and kernels._KERNELS_EXACT) or road.objects or not frame.fast_neighbours or frame.points is None:
        return None
    network = frame.network
    lanes = _act_lanes(network, frame) if isinstance(network, FastRoadNetwork) else None
    if lanes is None:
        return None
    _, lane_objects, _, row_of = lanes
    libm = kernels._LIBM_EXACT  # the kernels compute arcsin, ... pow themselves (else numpy does)
    rows, constants = [], {}
    no_constants = [1.0] * len(kernels._IDM_COLUMNS)  # (read only as an IDM vehicle's own constants)
    for v, act, (x, y) in zip(vehicles, acts, frame.points):
        k = frame.kin(v)
        if not k or not frame.is_controlled(v):
            return None
        lane, target = row_of.get(v.lane_index), row_of.get(v.target_lane_index)
        if lane is None or target is None or v.lane is not lane_objects[lane]:
            return None
        # V_X, V_Y, V_SPEED, V_HEADING, V_TARGET_SPEED (a number: act_of checked it for every copy), ...
        row = [x, y, k.speed, k.heading, v.target_speed]
        route = v.route  # None, or a list of lane indexes (MOBIL reads route[0][2])
        plain_route = route is None or (type(route) is list and (
            not route or (type(route[0]) is tuple and len(route[0]) == 3)))
        if act is copies._idm_act and type(v.enable_lane_change) is bool and plain_route:
            cls = type(v)
            values = constants.get(cls)
            if values is None:
                values = constants[cls] = list(kernels._GET_IDM_COLUMNS(cls))
            # ... V_TIMER, V_DELTA, V_LANE, V_TARGET, V_ACT (0: crashed, its act returns at once),
            # V_LANE_CHANGE, V_ROUTE, V_NO_ROUTE, V_OFFSET, then the class constants
            row += [v.timer, v.DELTA, lane, target, 0.0 if v.crashed else 1.0, v.enable_lane_change,
                    bool(route) and route[0][2] is not None, not route, 0.0]
            row += values
        elif libm and act in _CONTROLLED_ACTS and type(offset := (
                0.0 if _CONTROLLED_ACTS[act] is None else getattr(v, _CONTROLLED_ACTS[act]))) in _NUMBER:
            # a controlled vehicle (the ego): its steering in the kernel, its acceleration speed_control's
            cls = type(v)
            values = constants.get(cls)
            if values is None:
                values = constants[cls] = _NO_IDM_CONSTANTS + list(kernels._GET_CONTROL_COLUMNS(cls))
            row += [0.0, 0.0, lane, target, 2.0, 0.0, 0.0, 0.0, offset]
            row += values
        else:
            row += [0.0, 0.0, lane, target, -1.0, 0.0, 0.0, 0.0, 0.0]  # its copy runs in Python
            row += no_constants
        rows.append(row)
    return rows, np.array(rows, dtype=float), lanes


def _compiled_acts(road, frame: _Frame, acts: list) -> bool:
    """Road.act() with the IDM vehicles' acts compiled (kernels._k_idm_acts) and the other copies run in Python
    where they come in the road's order (the ego's copy, or an IDM vehicle's that the kernel leaves to
    it); False, with nothing changed, where the frame does not qualify (then the copies run)."""
    vehicles = road.vehicles
    found = _act_table(road, frame, acts)
    if found is None:
        return False
    rows, table, (indexes, lane_objects, lane_table, row_of) = found
    libm = kernels._LIBM_EXACT
    ok, s_all, r_all, on_all = kernels._lane_positions(table, lane_table, libm)
    if not ok:
        return False
    powers, egos = kernels._free_road_powers(table, lane_table, s_all, on_all, libm)
    out = np.zeros((len(rows), O_COLUMNS))
    out[:, O_TARGET] = table[:, V_TARGET]
    done = []  # the rows whose acts the kernel computed: their steering follows, after the loop
    start = 0
    while start < len(rows):
        stop = start
        if rows[start][V_ACT] != -1.0:
            stop = kernels._k_idm_acts(table, lane_table, s_all, r_all, on_all, powers, egos, out, start, libm)
            _store_acts(vehicles[start:stop], rows[start:stop], out[start:stop].tolist(), indexes)
            done += [k for k in range(start, stop) if rows[k][V_ACT] >= 1.0]
            if stop == len(rows):
                break
        # The copy of the vehicle the kernel stopped at (or that it never takes), in the road's order;
        # the kernel then goes on from the next one, reading this one's target lane as their acts would.
        v = vehicles[stop]
        acts[stop](v, frame)
        target = row_of.get(v.target_lane_index)
        if target is None:  # (a lane of another network): the copies take the rest of the frame
            for v, act in zip(vehicles[stop + 1:], acts[stop + 1:]):
                act(v, frame)
            break
        out[stop, O_TARGET] = target
        start = stop + 1
    if done:  # (no act reads another vehicle's action: storing them last changes nothing)
        steering = kernels._acts_steering(table, lane_table, out, libm).tolist()
        for k in done:
            v = vehicles[k]
            if rows[k][V_ACT] == 1.0:
                v.action = {"steering": np.float64(steering[k]), "acceleration": np.float64(out[k, O_ACCELERATION])}
            else:  # ControlledVehicle.act: np.clip of steering_control, and speed_control (the stock method)
                v.action = {"steering": np.float64(steering[k]), "acceleration": v.speed_control(v.target_speed)}
    return True


def _store_acts(vehicles: list, rows: list, out: list, indexes: list) -> None:
    """The target lanes and timers kernels._k_idm_acts decided for these vehicles (their table rows, their rows of
    its output), stored as their acts would, before a copy that reads them runs (MOBIL's abort check reads
    other vehicles' target lanes); their actions wait for the steering."""
    for v, row, out_row in zip(vehicles, rows, out):
        if row[V_ACT] != 1.0:
            continue  # crashed: IDMVehicle.act returns at once
        if out_row[O_TARGET] != row[V_TARGET]:
            v.target_lane_index = indexes[int(out_row[O_TARGET])]
        if out_row[O_RESET]:
            v.timer = 0


def _steps_compilable(vehicles: list) -> bool:
    """Whether Road.step() may compile this frame's motion and collision filter, whatever
    the number of vehicles: with the roundabout's 5 and the intersection's 8 a step costs 1.2x less CPU
    than on the copies (bench/results/kernels_small_frames.json)."""
    return batched.BATCH and kernels.KERNELS and kernels._KERNELS_EXACT and batched._ARRAYS_EXACT and len(vehicles) >= 1


def _compiled_steps(road, hows: list, dt, frame: _Frame) -> list | None:
    """_batched_steps with the bicycle model and the closest lanes compiled (kernels._k_motion): the vehicles'
    new (x, y, heading, speed) as floats; None, with nothing changed, where the frame does not qualify. A
    vehicle with a collision's impact to apply steps on its copy (copies._vehicle_step)."""
    vehicles = road.vehicles
    if not (kernels.KERNELS and kernels._KERNELS_EXACT and frame.fast_closest) or road.record_history:
        return None
    network = frame.network
    lanes = _motion_lanes(network, frame.lane_types) if isinstance(network, FastRoadNetwork) else None
    if lanes is None or len({id(v.position) for v in vehicles}) != len(vehicles):
        return None
    indexes, lane_objects, lane_table, _ = lanes
    motion, clipped = [], []
    for v in vehicles:
        if v.road is not road:
            return None
        steering, acceleration = batched._clipped_action(v)  # stored below, in the stock order
        clipped.append((steering, acceleration))
        x, y = v.position.tolist()
        motion.append((steering, acceleration, float(v.speed), float(v.heading), x, y, v.LENGTH / 2))
    motion = np.array(motion, dtype=float)
    libm = kernels._LIBM_EXACT
    # Vehicle.step's slip angle: numpy's np.arctan and np.tan over the array, unless the kernel computes them (libm)
    beta = kernels._UNREAD[0] if libm else np.arctan(1 / 2 * np.tan(motion[:, 0]))
    out, closest = np.empty((len(vehicles), 4)), np.empty(len(vehicles), np.int64)
    if not kernels._k_motion(motion, beta, float(dt), out, lane_table, closest, libm):
        return None
    if not libm and not kernels._closest_lanes(lane_table, out, closest):
        return None
    states = out.tolist()
    for k, (v, how, (steering, acceleration), (x, y, heading, speed), lane) in enumerate(zip(
            vehicles, hows, clipped, states, closest.tolist())):
        if v.impact is not None:
            # A collision's impact, added after the motion and before the closest lane: this vehicle's step
            # runs on the copy (each vehicle's step reads only its own state, so the order does not matter).
            copies._vehicle_step(v, dt, frame, how == 2, True)
            x, y = v.position.tolist()
            states[k] = [x, y, float(v.heading), float(v.speed)]
            continue
        if how == 2:
            v.timer += dt  # IDMVehicle.step
        action = v.action
        action["steering"], action["acceleration"] = steering, acceleration
        position = v.position
        position[0], position[1] = x, y
        v.heading = np.float64(heading)
        v.speed = np.float64(speed) if type(v.speed) is np.float64 else speed  # speed += acceleration * dt
        v.lane_index = indexes[lane]
        v.lane = lane_objects[lane]
    return states


def _compiled_collisions(road, dt, checks: _Checks, states: list | None = None) -> bool:
    """Road.step's pair loop for a road of vehicles only, the filter of _collisions compiled
    (kernels._k_collision_pairs); False, with nothing done, where a vehicle's collision code or numbers are not
    the stock ones (then _collisions runs). states: the (x, y, heading, speed) _compiled_steps just
    stored, if it moved the vehicles (numbers that pass the checks here)."""
    vehicles = road.vehicles
    if (not (kernels.KERNELS and kernels._KERNELS_EXACT) or road.objects or not checks.intact or type(dt) not in _NUMBER
            or RoadObject._is_colliding is not _STOCK_IS_COLLIDING
            or utils.are_polygons_intersecting is not _STOCK_POLYGONS_INTERSECTING):
        return False
    facts = []
    for v, state in zip(vehicles, states or [None] * len(vehicles)):
        # _collisions' and _polygon_facts' conditions, for every vehicle
        if not (checks.vehicle(v).collisions and v.LENGTH > 0 and v.WIDTH > 0):
            return False
        if state is None:
            position, heading, speed = v.position, v.heading, v.speed
            if not (type(position) is np.ndarray and position.shape == (2,) and type(heading) in _NUMBER
                    and type(speed) in _NUMBER):
                return False
            x, y = position.tolist()
        else:
            x, y, heading, speed = state
        facts.append((x, y, heading, speed, float(v.diagonal) / 2, v.LENGTH / 2, v.WIDTH / 2,
                      bool(v.check_collisions), bool(v.collidable)))
    n = len(facts)
    pairs = np.empty((n * (n - 1) // 2, 2), np.int64)
    count = kernels._k_collision_pairs(np.array(facts, dtype=float), float(dt), pairs)
    if count < 0:
        return False
    for i, j in pairs[:count].tolist():
        vehicles[i].handle_collisions(vehicles[j], dt)
    return True
