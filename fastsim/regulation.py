"""FastRegulatedRoad: the intersection's road rules, with the stock pair loop narrowed.

`RegulatedRoad.enforce_road_rules` predicts both trajectories of every pair of vehicles. Each vehicle's
prediction is computed once per call (by a copy of ControlledVehicle.predict_trajectory_constant_speed),
and one matrix of the spherical pre-check over all pairs and time steps answers the pairs that never
come within a car's length (compiled in kernels.py where it can be). utils.rotated_rectangles_intersect
is decided on floats when each of its 9 test points is inside or outside the other rectangle by more
than the slack (its own formulas, rotations included), else by the stock code.
"""

from __future__ import annotations

import math
import operator

import numpy as np
from highway_env import utils
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from . import compiled, kernels
from .known import _stock_intact, methods_fingerprint
from .lanes import _FLOAT64, _NUMBER, CIRCULAR, SINE, _heading_at, _known_lane_types, _lane_kind, _slack
from .network import FastRoadNetwork
from .road import FastRoad


_STOCK_FRONT_DISTANCE = RoadObject.front_distance_to  # what RegulatedRoad.respect_priorities calls
_PURE_PREDICTIONS = (ControlledVehicle.predict_trajectory_constant_speed,
                     Vehicle.predict_trajectory_constant_speed)


_RECTANGLE_FUNCTIONS = ("rotated_rectangles_intersect", "has_corner_inside", "rect_corners",
                        "point_in_rotated_rectangle", "point_in_rectangle")
_GET_RECTANGLE_FUNCTIONS = operator.attrgetter(*_RECTANGLE_FUNCTIONS)
_STOCK_RECTANGLE_FUNCTIONS = _GET_RECTANGLE_FUNCTIONS(utils)


def _corner_inside(rect1, rect2):
    """utils.has_corner_inside(rect1, rect2) when the answer is clear by more than _slack, else None.

    Stock: the 9 points center + R(angle1) q of rect1 (q: its corners, edge midpoints and centre), each
    tested as point_in_rotated_rectangle does: u = R(angle2) (p - center2), inside when |u_x| <= length2 / 2
    and |u_y| <= width2 / 2. Here the same formulas on floats (math.cos: this is only a filter); a point
    inside, or all points outside, by more than the slack decides; anything closer is left to numpy."""
    (center_1, length_1, width_1, angle_1), (center_2, length_2, width_2, angle_2) = rect1, rect2
    x1, y1, x2, y2 = float(center_1[0]), float(center_1[1]), float(center_2[0]), float(center_2[1])
    c1, s1, c2, s2 = math.cos(angle_1), math.sin(angle_1), math.cos(angle_2), math.sin(angle_2)
    hl, hw, half_l, half_w = length_1 / 2, width_1 / 2, length_2 / 2, width_2 / 2
    slack = _slack(abs(x1) + abs(y1) + abs(x2) + abs(y2) + abs(length_1) + abs(width_1) + abs(length_2) + abs(width_2))
    outside = True
    for qx, qy in ((-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw), (0.0, 0.0), (-hl, 0.0), (hl, 0.0), (0.0, -hw), (0.0, hw)):
        dx, dy = x1 + c1 * qx - s1 * qy - x2, y1 + s1 * qx + c1 * qy - y2
        ux, uy = abs(c2 * dx - s2 * dy), abs(s2 * dx + c2 * dy)
        if ux < half_l - slack and uy < half_w - slack:
            return True
        if not (ux > half_l + slack or uy > half_w + slack):
            outside = False  # near the boundary (or NaN): undecided
    return False if outside else None


def _rectangles_intersect(rect1, rect2) -> bool:
    """utils.rotated_rectangles_intersect(rect1, rect2): has_corner_inside(rect1, rect2) or
    has_corner_inside(rect2, rect1), decided by _corner_inside where it can, else by the stock code."""
    if _GET_RECTANGLE_FUNCTIONS(utils) == _STOCK_RECTANGLE_FUNCTIONS:
        try:
            first = _corner_inside(rect1, rect2)
            if first is True:
                return True
            second = _corner_inside(rect2, rect1)
            if first is False and second is not None:
                return second
        except (TypeError, ValueError, IndexError, OverflowError):
            pass
    return utils.rotated_rectangles_intersect(rect1, rect2)


_STOCK_PREDICTION = ControlledVehicle.predict_trajectory_constant_speed
_STOCK_ALONG_ROUTE = RoadNetwork.position_heading_along_route
_STOCK_GET_LANE = RoadNetwork.get_lane


def _predict_constant_speed(vehicle, times, lane_types):
    """ControlledVehicle.predict_trajectory_constant_speed(times) (controller.py), with
    RoadNetwork.position_heading_along_route (road.py) and the known lanes' position and heading_at
    (lane.py) inlined, statement by statement; None where that is not the code the stock call would run."""
    network = vehicle.road.network if vehicle.road else None
    if (not lane_types or type(vehicle).predict_trajectory_constant_speed is not _STOCK_PREDICTION
            or "predict_trajectory_constant_speed" in vars(vehicle) or network is None
            or type(network).position_heading_along_route is not _STOCK_ALONG_ROUTE
            or type(network).get_lane is not _STOCK_GET_LANE):
        return None
    coordinates = vehicle.lane.local_coordinates(vehicle.position)
    route = vehicle.route or [vehicle.lane_index]
    current_lane_index = vehicle.lane_index
    graph = network.graph

    def route_head(route_):  # position_heading_along_route's _get_route_head_with_id
        lane_index_ = route_[0]
        if lane_index_[2] is None:
            id_ = (current_lane_index[2]
                   if current_lane_index[2] < len(graph[current_lane_index[0]][current_lane_index[1]]) else 0)
            lane_index_ = (lane_index_[0], lane_index_[1], id_)
        return lane_index_

    positions, headings = [], []
    for t in times:
        longitudinal, lateral, route_t = coordinates[0] + vehicle.speed * t, 0, route
        lane_index = route_head(route_t)
        while len(route_t) > 1 and longitudinal > network.get_lane(lane_index).length:
            longitudinal -= network.get_lane(lane_index).length
            route_t = route_t[1:]
            lane_index = route_head(route_t)
        lane = network.get_lane(lane_index)
        kind = _lane_kind(lane, lane_types)
        if not kind:
            positions.append(lane.position(longitudinal, lateral))
            headings.append(lane.heading_at(longitudinal))
            continue
        s = float(longitudinal)
        if kind == CIRCULAR:
            # CircularLane.position: center + (radius - lateral * direction) * [cos(phi), sin(phi)],
            # phi = direction * longitudinal / radius + start_phase
            phi = lane.direction * longitudinal / lane.radius + lane.start_phase
            radius = lane.radius - lateral * lane.direction
            x = float(lane.center[0]) + radius * float(np.cos(phi))
            y = float(lane.center[1]) + radius * float(np.sin(phi))
        else:
            if kind == SINE:
                # SineLane.position: the straight one, at lateral + amplitude * sin(pulsation * s + phase)
                lateral = lateral + lane.amplitude * float(np.sin(lane.pulsation * longitudinal + lane.phase))
            # StraightLane.position: start + longitudinal * direction + lateral * direction_lateral
            (sx, sy), (dx, dy), (lx, ly) = lane.start.tolist(), lane.direction.tolist(), lane.direction_lateral.tolist()
            x = sx + s * dx + lateral * lx
            y = sy + s * dy + lateral * ly
        positions.append(np.array([x, y]))
        headings.append(_heading_at(lane, kind, longitudinal))
    return tuple(positions), tuple(headings)  # stock: tuple(zip(*pos_heads))


# RegulatedRoad.step as read for FastRegulatedRoad._frames_free_of_other_code (highway-env 1.12.1)
_REGULATED_STEP = vars(RegulatedRoad)["step"]
_REGULATED_STEP_VERIFIED = (methods_fingerprint(RegulatedRoad, ("step",))
                            == "655306360a842d796a4478887ec8fa6ded52d19735b99e3b1dc1f7c332dcc0fe")


class FastRegulatedRoad(RegulatedRoad, FastRoad):
    """RegulatedRoad (intersection). Its step() applies the road rules, then calls FastRoad.step."""

    _fastsim_predictions: dict | None = None  # set only while enforce_road_rules() runs
    _fastsim_apart: tuple | None = None  # (id(vehicle) -> row, matrix), built by the first pair's query
    _fastsim_lane_types: frozenset | None = None  # the lane types _predict_constant_speed may copy

    def _frames_free_of_other_code(self, n_frames: int, dt: float) -> int:
        """The next frames whose RegulatedRoad.step does not enforce the road rules (it counts self.steps and
        enforces them where the count is a multiple of int(1 / dt / REGULATION_FREQUENCY)), up to n_frames;
        none where RegulatedRoad.step is not the code read for this (or a subclass has its own frame code)."""
        cls = type(self)
        if not (_REGULATED_STEP_VERIFIED and cls.step is _REGULATED_STEP and cls.act is FastRoad.act
                and "act" not in vars(self) and "step" not in vars(self) and type(self.steps) is int):
            return 0
        period = int(1 / dt / self.REGULATION_FREQUENCY)
        if period < 1:
            return 0  # (stock: a ZeroDivisionError, which the frame run the usual way raises)
        free = 0
        while free < n_frames and (self.steps + free + 1) % period != 0:
            free += 1
        return free

    def _frames_done(self, n_frames: int) -> None:
        self.steps += n_frames  # RegulatedRoad.step's count, once per frame

    def enforce_road_rules(self) -> None:
        # The rules change target speeds and colours only, never what a prediction reads (position,
        # speed, heading, lane, route, steering), so one prediction per vehicle serves every pair.
        self._fastsim_predictions = {}
        self._fastsim_lane_types = _known_lane_types() if _stock_intact() else frozenset()
        if not all(type(v).front_distance_to is _STOCK_FRONT_DISTANCE and "front_distance_to" not in vars(v)
                   for v in self.vehicles):
            self._other_code_runs()  # respect_priorities calls a front_distance_to of a vehicle's own
        try:
            super().enforce_road_rules()
        finally:
            self._fastsim_predictions = self._fastsim_apart = self._fastsim_lane_types = None

    def _prediction(self, vehicle, horizon, step):
        """vehicle.predict_trajectory_constant_speed(times), and its positions as an array."""
        cache, key = self._fastsim_predictions, (vehicle, horizon, step)
        if cache is None or type(vehicle).predict_trajectory_constant_speed not in _PURE_PREDICTIONS:
            cache = {}  # outside enforce_road_rules, or a prediction fastsim does not know
        if key not in cache:
            times = np.arange(step, horizon, step)
            prediction = _predict_constant_speed(vehicle, times, self._fastsim_lane_types)
            if prediction is None:
                if (type(vehicle).predict_trajectory_constant_speed not in _PURE_PREDICTIONS
                        or "predict_trajectory_constant_speed" in vars(vehicle)):
                    self._other_code_runs()  # a prediction of its own
                prediction = vehicle.predict_trajectory_constant_speed(times)
            positions, headings = prediction
            cache[key] = positions, headings, np.array(positions, dtype=float).reshape(-1, 2)
        return cache[key]

    def _compiled_predictions(self, horizon, step) -> None:
        """Put every vehicle's prediction that _predict_constant_speed would copy in the cache, by one
        call of kernels._predictions on the network's lanes where it takes them (the rest: _prediction)."""
        network, lane_types, cache = self.network, self._fastsim_lane_types, self._fastsim_predictions
        if (not (kernels.KERNELS and kernels._KERNELS_EXACT) or not lane_types or cache is None
                or not isinstance(network, FastRoadNetwork)
                or type(network).position_heading_along_route is not _STOCK_ALONG_ROUTE
                or type(network).get_lane is not _STOCK_GET_LANE):
            return
        lanes = compiled._motion_lanes(network, lane_types)
        if lanes is None:
            return
        _, lane_objects, lane_table, row_of = lanes
        graph = network.graph
        chosen, rows, routes = [], [], []
        for v in self.vehicles:
            # _predict_constant_speed's conditions, and numbers the kernel takes
            if ((v, horizon, step) in cache or type(v).predict_trajectory_constant_speed is not _STOCK_PREDICTION
                    or "predict_trajectory_constant_speed" in vars(v) or v.road is not self):
                continue
            position, speed, current = v.position, v.speed, v.lane_index
            lane = row_of.get(current)
            if (lane is None or v.lane is not lane_objects[lane] or type(position) is not np.ndarray
                    or position.dtype is not _FLOAT64 or position.shape != (2,) or type(speed) not in _NUMBER):
                continue
            heads = []
            for lane_index in v.route or [current]:  # route_head of each step of the route, as a lane row
                if type(lane_index) is not tuple or len(lane_index) != 3:
                    heads.append(-1)  # (the stock code fails there, if it gets there)
                    continue
                if lane_index[2] is None:
                    id_ = current[2] if current[2] < len(graph[current[0]][current[1]]) else 0
                    lane_index = (lane_index[0], lane_index[1], id_)
                heads.append(row_of.get(lane_index, -1))
            x, y = position.tolist()
            chosen.append(v)
            rows.append((x, y, speed, lane))
            routes.append(heads)
        if not chosen:
            return
        table = np.full((len(routes), max(map(len, routes))), -1, dtype=np.int64)
        for k, heads in enumerate(routes):
            table[k, :len(heads)] = heads
        done, positions, headings = kernels._predictions(lane_table, np.array(rows, dtype=float), table,
                                                 np.array([len(heads) for heads in routes], dtype=np.int64),
                                                 np.arange(step, horizon, step), kernels._LIBM_EXACT)
        for v, ok, array, values in zip(chosen, done.tolist(), positions, headings.tolist()):
            if ok:
                cache[(v, horizon, step)] = tuple(array), tuple(values), array

    def _apart(self, horizon, step):
        """(row of each vehicle, apart, near): near[i, j, t] unless vehicles i and j fail the spherical
        pre-check of is_conflict_possible at time step t, with room for rounding, and apart[i, j] when
        near at no time step. enforce_road_rules asks about every pair of self.vehicles, so every vehicle
        is predicted anyway (predictions are pure: which one comes first does not matter)."""
        if self._fastsim_apart is None:
            self._compiled_predictions(horizon, step)
            rows, arrays, lengths = {}, [], []
            for v in self.vehicles:
                if type(v).predict_trajectory_constant_speed in _PURE_PREDICTIONS and id(v) not in rows:
                    rows[id(v)] = len(arrays)
                    arrays.append(self._prediction(v, horizon, step)[2])
                    lengths.append(float(v.LENGTH))
            if len(arrays) < 2 or len({len(a) for a in arrays}) != 1:
                self._fastsim_apart = ({}, None, None)
            elif kernels.KERNELS and kernels._KERNELS_EXACT:
                self._fastsim_apart = (rows, *kernels._k_apart(np.stack(arrays), np.array(lengths)))
            else:
                a = np.stack(arrays)  # (vehicles, times, 2)
                gaps = np.sqrt(((a[None, :, :, :] - a[:, None, :, :]) ** 2).sum(axis=-1))
                reach = np.array(lengths)[:, None, None]  # v1.LENGTH, v1 = the row
                slack = _slack(2 * float(np.abs(a).max(initial=0)) + float(np.abs(reach).max()))
                far = gaps > reach + slack
                self._fastsim_apart = (rows, far.all(axis=-1), ~far)
        return self._fastsim_apart

    def is_conflict_possible(self, v1, v2, horizon: int = 3, step: float = 0.25) -> bool:
        # RegulatedRoad.is_conflict_possible (a staticmethod there), on the time steps that can pass its
        # spherical pre-check.
        near = None
        if self._fastsim_predictions is not None and horizon == 3 and step == 0.25:
            rows, apart, near_all = self._apart(horizon, step)
            i, j = rows.get(id(v1)), rows.get(id(v2))
            if i is not None and j is not None:
                if apart[i, j]:
                    return None  # no time step passes the pre-check: the stock loop ends and returns None
                near = near_all[i, j]
        positions_1, headings_1, array_1 = self._prediction(v1, horizon, step)
        positions_2, headings_2, array_2 = self._prediction(v2, horizon, step)
        if near is None:
            n = min(len(positions_1), len(positions_2))  # the stock zip(strict=False)
            gaps = np.sqrt(((array_2[:n] - array_1[:n]) ** 2).sum(axis=1))
            slack = _slack(float(np.abs(array_1[:n]).max(initial=0)) + float(np.abs(array_2[:n]).max(initial=0)))
            near = ~(gaps > v1.LENGTH + slack)
        for t in np.flatnonzero(near):
            position_1, heading_1 = positions_1[t], headings_1[t]
            position_2, heading_2 = positions_2[t], headings_2[t]
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:
                continue
            if _rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True
