"""What every vehicle of one `Road.act()` (or `Road.step()`) shares: the frame.

Neighbours (`Road.neighbour_vehicles`: every vehicle, every frame, computes the lane coordinates of
every other). Positions do not change while `Road.act()` runs (every vehicle decides, then all move in
`Road.step()`), so inside `act()` one snapshot of positions serves every query. Per lane and per frame,
a box test (and for a circular lane a ring test) drops the vehicles that cannot be on that lane, and the
lane coordinates and the `on_lane` test run on the rest once, not once per query. Each query then runs
the stock comparisons over that list, so it picks the same vehicles, ties included. A lane with many
vehicles is searched for front and rear by bisection (_Frame._sorted_search).

The frame also says which copy each vehicle gets (act_of, step_of: known.py's rules, per instance) and
holds each vehicle's kinematics as floats (copies._Kinematics).
"""

from __future__ import annotations

import bisect
import math

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.objects import Landmark

from . import copies
from .known import _Checks
from .lanes import (_ALL_LANE_TYPES, _FLOAT64, _NUMBER, CIRCULAR, NEIGHBOUR_MARGIN, STRAIGHT, _axis_aligned,
                    _axis_coordinates, _lane_box, _lane_kind, _local_coordinates, _memo_key, _memo_of, _ring)
from .network import FastRoadNetwork


_SORTED_LANE = 8  # lanes with this many vehicles are searched by bisection (highway-v0: about 12)
_UNSORTED = object()  # _sorted_search's answer where the loop must decide
_MEMO_LIMIT = 100_000  # entries; the memo is emptied at every Road.step anyway


class _Frame:
    """What every vehicle of one `Road.act()` (or `Road.step()`) shares: the stock-code check, the
    candidates and their positions, per lane the (vehicle, longitudinal coordinate) of those on it in the
    original iteration order, per class what the copies may do, per vehicle its kinematics."""

    def __init__(self, road, checks: _Checks, snapshot: bool = True, fast_neighbours: bool = False) -> None:
        self.road = road
        self.network = network = road.network
        self.checks = checks
        self.intact = checks.intact
        self.lane_types = checks.lane_types
        self.memo = _memo_of(network) if isinstance(network, FastRoadNetwork) else {}
        if len(self.memo) > _MEMO_LIMIT or self.lane_types is not _ALL_LANE_TYPES:
            self.memo.clear()  # too big, or a lane method was replaced since it was filled
        self.kind = checks.kind  # vehicle class -> _Kind
        self.lanes: dict = {}  # id(lane) -> (lane, kind, _axis_aligned(lane) for a straight lane)
        self.axes = road.__dict__.setdefault("_fastsim_axes", {})  # lane -> _axis_aligned(lane): lanes never move
        self.kins: dict = {}  # id(vehicle) -> copies._Kinematics, or False: stock code for it
        self.free: dict = {}  # (id(idm vehicle), id(ego)) -> (target speed, lane, IDM free-road term)
        self.controlled: dict = {}  # class -> isinstance(an instance, ControlledVehicle)
        self.pairs: dict = {}  # (class, id(ego), id(front)) -> IDM interaction term
        self.xy: dict = {}  # id(candidate) -> (x, y), from the snapshot
        # fast_neighbours: the road's neighbour_vehicles is FastRoad's (road.py), which asks this frame
        self.fast_neighbours = self.intact and fast_neighbours and not road.neighbour_vehicles_connected_lanes
        self.fast_closest = (self.intact and isinstance(network, FastRoadNetwork)
                             and type(network).get_closest_lane_index is FastRoadNetwork.get_closest_lane_index)
        if not snapshot:
            return
        # The stock scan: `self.vehicles + self.objects`, skipping landmarks.
        self.candidates = [v for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
        points = np.array([v.position for v in self.candidates], dtype=float)
        if points.shape == (len(self.candidates), 2):
            self.points = points.tolist()
            self.xy = {id(v): (p[0], p[1]) for v, p in zip(self.candidates, self.points)
                       if type(v.position) is np.ndarray}
        else:
            self.points = None  # positions that are not 2-vectors: the stock scan, no memo
        # Lanes do not move: their boxes live as long as the road.
        self.boxes = road.__dict__.setdefault("_fastsim_boxes", {})
        self.on_lanes: dict = {}  # id(lane) -> (lane, list)
        self.sorted_lanes: dict = {}  # id(lane) -> (s values, vehicles) of on_lane, sorted by s; () if not

    # -- classes and lanes ------------------------------------------------------------------------
    def lane_kind(self, lane) -> int:
        entry = self.lanes.get(id(lane))
        if entry is None:
            kind = _lane_kind(lane, self.lane_types)
            axis = None
            if kind == STRAIGHT:
                if lane not in self.axes:
                    self.axes[lane] = _axis_aligned(lane)
                axis = self.axes[lane]
            entry = self.lanes[id(lane)] = (lane, kind, axis)
        return entry[1]

    def kin(self, v):
        """v's copies._Kinematics, or False where the copies must leave v to the stock code."""
        k = self.kins.get(id(v))
        if k is None:
            k = False
            if id(v) in self.xy and self.checks.vehicle(v).kinematic:
                speed, heading = v.speed, v.heading
                if type(speed) in _NUMBER and type(heading) in _NUMBER:
                    k = copies._Kinematics(float(speed), float(heading))
            self.kins[id(v)] = k
        return k

    # -- lane coordinates ------------------------------------------------------------------------
    def coords(self, lane, v):
        """lane.local_coordinates(v.position), memoised for the lanes fastsim knows."""
        entry = self.lanes.get(id(lane))
        if entry is None:
            self.lane_kind(lane)
            entry = self.lanes[id(lane)]
        kind = entry[1]
        if kind:
            xy = self.xy.get(id(v))
            if xy is not None:
                key = _memo_key(lane, xy[0], xy[1])
                found = self.memo.get(key)
                if found is None:
                    axis = entry[2]
                    found = _axis_coordinates(axis, xy[0], xy[1]) if axis is not None else None
                    if found is None:
                        found = _local_coordinates(lane, kind, v.position)
                    self.memo[key] = found
                return found
            return _local_coordinates(lane, kind, v.position)
        return lane.local_coordinates(v.position)

    def lane_distance(self, ego, other) -> float:
        """ego.lane_distance_to(other) (RoadObject.lane_distance_to) for kinematic ego and other:
        lane.local_coordinates(other.position)[0] - lane.local_coordinates(ego.position)[0], lane = ego.lane."""
        lane = ego.lane
        if not lane:
            return ego.lane_distance_to(other)
        return self.coords(lane, other)[0] - self.coords(lane, ego)[0]

    # -- neighbours ------------------------------------------------------------------------------
    def on_lane(self, lane) -> list:
        entry = self.on_lanes.get(id(lane))
        if entry is None:
            kind = self.lane_kind(lane)
            box = ring = None
            if kind and self.points is not None:
                shape = self.boxes.get(lane)
                if shape is None:
                    shape = self.boxes[lane] = (_lane_box(lane), _ring(lane) if kind == CIRCULAR else None)
                box, ring = shape
            found = []
            if box is not None:
                (x0, y0), (x1, y1) = box
                # width_at is the width for the known lanes; AbstractLane.on_lane with margin=1:
                # np.abs(lateral) <= width / 2 + margin and -VEHICLE_LENGTH <= s < length + VEHICLE_LENGTH
                half, rear = lane.width / 2 + NEIGHBOUR_MARGIN, -lane.VEHICLE_LENGTH
                front = lane.length + lane.VEHICLE_LENGTH
                for v, (x, y) in zip(self.candidates, self.points):
                    # "not outside" rather than "inside", so a NaN position is kept, as the stock scan would.
                    if x < x0 or x > x1 or y < y0 or y > y1:
                        continue
                    if ring is not None:
                        # CircularLane: |lateral| = |radius - |p - centre||, so |p - centre| must lie
                        # within `half` of the radius (a NaN distance passes).
                        cx, cy, r0, r1 = ring
                        r = math.hypot(x - cx, y - cy)
                        if r < r0 or r > r1:
                            continue
                    s_v, lat_v = self.coords(lane, v)
                    if abs(lat_v) <= half and rear <= s_v < front:
                        found.append((v, s_v))
            else:
                for v in self.candidates:
                    s_v, lat_v = lane.local_coordinates(v.position)
                    if lane.on_lane(v.position, s_v, lat_v, margin=NEIGHBOUR_MARGIN):
                        found.append((v, s_v))
            entry = self.on_lanes[id(lane)] = (lane, found)
        return entry[1]

    def neighbours(self, vehicle, lane_index=None):
        """Road.neighbour_vehicles(vehicle, lane_index), candidates from `on_lane`."""
        return self.neighbours_and_gap(vehicle, lane_index)[:2]

    def neighbours_and_gap(self, vehicle, lane_index=None):
        """(front, rear, gap): Road.neighbour_vehicles(vehicle, lane_index), and when the lane searched is
        vehicle.lane, vehicle.lane_distance_to(front) = s_front - s, from the very coordinates compared
        (else None)."""
        if not self.fast_neighbours:
            return (*self.road.neighbour_vehicles(vehicle, lane_index), None)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None, None
        lane = self.network.get_lane(lane_index)
        s = self.coords(lane, vehicle)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        on_lane = self.on_lane(lane)
        if len(on_lane) >= _SORTED_LANE:
            v_front, s_front, v_rear = self._sorted_search(lane, on_lane, vehicle, s)
            if v_front is not _UNSORTED:
                gap = s_front - s if v_front is not None and lane is vehicle.lane and self.lane_kind(lane) else None
                return v_front, v_rear, gap
            v_front = s_front = v_rear = None
        for v, s_v in on_lane:
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        gap = s_front - s if v_front is not None and lane is vehicle.lane and self.lane_kind(lane) else None
        return v_front, v_rear, gap

    def _sorted_search(self, lane, on_lane: list, vehicle, s):
        """The loop of neighbours_and_gap by bisection in the lane's vehicles sorted by s (stably, so
        vehicles at equal s keep their order): front = the last, in the original order, of those at the
        smallest s_v >= s; rear = the first of those at the largest s_v < s; the vehicle itself is
        skipped. (v_front, s_front, v_rear), or _UNSORTED where a coordinate is not a finite number."""
        found = self.sorted_lanes.get(id(lane))
        if found is None:
            values = [s_v for _, s_v in on_lane]
            if all(type(s_v) in _NUMBER and math.isfinite(s_v) for s_v in values):
                order = sorted(range(len(values)), key=values.__getitem__)
                found = ([values[j] for j in order], [on_lane[j][0] for j in order])
            else:
                found = ()
            self.sorted_lanes[id(lane)] = found
        if not found or not (type(s) in _NUMBER and math.isfinite(s)):
            return _UNSORTED, None, None
        values, vehicles = found
        n = len(values)
        i = bisect.bisect_left(values, s)  # values[:i] < s <= values[i:]
        v_front = s_front = v_rear = None
        j = i
        while j < n and vehicles[j] is vehicle:
            j += 1
        if j < n:
            s_front = values[j]
            last = j
            while last + 1 < n and values[last + 1] == s_front:
                last += 1
            if vehicles[last] is vehicle:
                last -= 1  # j <= last: vehicles[j] is not the vehicle
            v_front = vehicles[last]
        r = i - 1
        if r >= 0:
            while r > 0 and values[r - 1] == values[r]:
                r -= 1
            v_rear = vehicles[r]
        return v_front, s_front, v_rear

    def is_controlled(self, v) -> bool:
        """isinstance(v, ControlledVehicle), once per class and frame (an ABC's check is slow)."""
        cls = type(v)
        answer = self.controlled.get(cls)
        if answer is None or v.__class__ is not cls:
            answer = isinstance(v, ControlledVehicle)
            if v.__class__ is cls:
                self.controlled[cls] = answer
        return answer

    # -- which copy a vehicle gets ------------------------------------------------------------------
    def act_of(self, v):
        """The copy of v.act() to run, or None for the stock one."""
        act = self.checks.vehicle(v).act
        if act is None or v.road is not self.road:
            return None
        if not self.kin(v) or type(v.target_speed) not in _NUMBER:
            return None
        if act is copies._idm_act and (type(v.DELTA) not in _NUMBER or type(v.timer) not in _NUMBER):
            return None
        return act

    def step_of(self, v, dt) -> int:
        """0: stock v.step(dt); 1: the copy of Vehicle.step; 2: of IDMVehicle.step."""
        how = self.checks.vehicle(v).step
        if not how:
            return 0
        position = v.position
        if type(position) is not np.ndarray or position.dtype is not _FLOAT64 or position.shape != (2,):
            return 0
        if type(v.speed) not in _NUMBER or type(v.heading) not in _NUMBER or type(dt) not in _NUMBER:
            return 0
        if how == 2 and type(v.timer) not in _NUMBER:
            return 0
        return how
