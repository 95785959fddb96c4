"""FastRoadNetwork: the closest-lane search narrowed to the lanes that can win.

`RoadNetwork.get_closest_lane_index` runs for every vehicle, every frame, over all lanes (20 lanes at
the intersection, 32 at the roundabout). Lower bounds of every lane's distance, computed once per 2 m
grid cell (_LaneTable), pick the lanes worth the exact distance; the first lane of smallest distance
wins, as np.argmin does. Inside `Road.step()` the distance is AbstractLane.distance_with_heading's
formula on floats, from memoised coordinates (lanes.py).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from .lanes import (_LANE_KINDS, _LANE_METHOD_NAMES, _NUMBER, STRAIGHT, _axis_aligned, _heading_at,
                    _local_coordinates, _memo_key, _slack)


CELL = 2.0  # [m] side of the grid cells whose lane bounds are computed once and reused
BLOCK = 8  # cells are computed BLOCK x BLOCK at a time
_TABLES: dict = {}  # lane geometry -> _LaneTable, shared by the networks of successive episodes
_MAX_TABLES = 16


def _lane_geometry(lane) -> tuple | None:
    """The numbers the lower bound of `lane.distance_with_heading` reads; None: no bound for this type."""
    kind = type(lane)
    if kind is StraightLane or kind is SineLane:
        amplitude = abs(lane.amplitude) if kind is SineLane else 0.0
        return ("straight", *map(float, lane.start), *map(float, lane.direction), float(lane.length), amplitude)
    if kind is CircularLane and lane.radius > 0 and lane.length >= 0:
        return ("circular", *map(float, lane.center), float(lane.radius),
                float(lane.start_phase), float(lane.end_phase))
    return None


def _arc_box(cx, cy, radius, phase_1, phase_2) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of an arc of circle: its end points and the compass points between them."""
    a, b = sorted((phase_1, phase_2))
    quarters = np.arange(np.ceil(a / (np.pi / 2)), np.floor(b / (np.pi / 2)) + 1) * (np.pi / 2)
    angles = np.concatenate([[a, b], quarters])
    points = np.array([cx, cy]) + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return points.min(axis=0), points.max(axis=0)


class _LaneTable:
    """Lower bounds of every lane's `distance_with_heading`, lanes in graph order, per grid cell.

    That distance is |lateral| plus how far the point lies beyond either end of the lane, plus a
    heading term >= 0, so it is at least:
      straight lane: |lateral| + overshoot, from two dot products;
      sine lane:     the same with |lateral| - amplitude (its centre wanders that far from the straight);
      circular lane: | |p - centre| - radius |, and the distance to the box of its centre line (going
                     radially to the circle, then along it to the lane end, is a path of that length);
      other lanes:   -inf, always computed exactly.
    Each bound changes by at most sqrt(2) * |dp|, so the bound at a cell's centre minus CELL holds in
    the whole cell (half-diagonal CELL / sqrt(2)). Tables depend on the lane geometry only, so the
    networks of successive episodes share one, and its cells are computed once."""

    def __init__(self, geometries: tuple) -> None:
        self.n = len(geometries)
        straight = [(k, g) for k, g in enumerate(geometries) if g is not None and g[0] == "straight"]
        circular = [(k, g) for k, g in enumerate(geometries) if g is not None and g[0] == "circular"]
        self.straight = np.array([k for k, _ in straight], dtype=int)
        rows = np.array([g[1:] for _, g in straight], dtype=float).reshape(-1, 6)
        self.start, self.direction, self.length, self.amplitude = rows[:, 0:2], rows[:, 2:4], rows[:, 4], rows[:, 5]
        self.circular = np.array([k for k, _ in circular], dtype=int)
        rows = np.array([g[1:4] for _, g in circular], dtype=float).reshape(-1, 3)
        self.center, self.radius = rows[:, 0:2], rows[:, 2]
        boxes = [_arc_box(*g[1:]) for _, g in circular]
        self.box_lo = np.array([lo for lo, _ in boxes], dtype=float).reshape(-1, 2)
        self.box_hi = np.array([hi for _, hi in boxes], dtype=float).reshape(-1, 2)
        ends = np.concatenate([self.start, self.start + self.length[:, None] * self.direction,
                               self.center - self.radius[:, None], self.center + self.radius[:, None]])
        self.magnitude = float(np.abs(ends).max(initial=0.0))
        self.blocks: dict = {}  # (bx, by) -> sorted bounds and lane numbers of its cells, row by row

    def lower_bounds(self, points: np.ndarray) -> np.ndarray:
        """(m, 2) points -> (m, lanes) lower bounds."""
        p = points[:, None, :]
        bounds = np.full((len(points), self.n), -np.inf)
        if self.straight.size:
            d = p - self.start
            s = (d * self.direction).sum(axis=-1)
            lateral = np.abs(d[..., 0] * self.direction[:, 1] - d[..., 1] * self.direction[:, 0])
            overshoot = np.maximum(s - self.length, 0) + np.maximum(-s, 0)
            bounds[:, self.straight] = np.maximum(lateral - self.amplitude, 0) + overshoot
        if self.circular.size:
            radial = np.abs(np.sqrt(((p - self.center) ** 2).sum(axis=-1)) - self.radius)
            outside = np.maximum(np.maximum(self.box_lo - p, p - self.box_hi), 0)
            bounds[:, self.circular] = np.maximum(radial, np.sqrt((outside**2).sum(axis=-1)))
        return bounds

    def cell(self, x: float, y: float) -> tuple[list, list] | None:
        """(bounds, lane numbers) for the cell holding (x, y), by increasing bound; None if unusable.
        Cells are computed a block of BLOCK x BLOCK at a time: one numpy call instead of 64."""
        (bx, rx), (by, ry) = divmod(int(x // CELL), BLOCK), divmod(int(y // CELL), BLOCK)
        block = self.blocks.get((bx, by))
        if block is None:
            i, j = np.meshgrid(np.arange(BLOCK), np.arange(BLOCK), indexing="ij")
            centres = (np.stack([bx * BLOCK + i.ravel(), by * BLOCK + j.ravel()], axis=1) + 0.5) * CELL
            slack = _slack(float(np.abs(centres).max()) + CELL + self.magnitude)
            bounds = self.lower_bounds(centres) - CELL - slack
            if np.isnan(bounds).any():
                block = None, None
            else:
                order = np.argsort(bounds, axis=1, kind="stable")
                block = np.take_along_axis(bounds, order, axis=1).tolist(), order.tolist()
            self.blocks[(bx, by)] = block
        bounds, order = block
        if bounds is None:
            return None
        row = rx * BLOCK + ry
        return bounds[row], order[row]


class FastRoadNetwork(RoadNetwork):
    """RoadNetwork whose get_closest_lane_index computes exact distances only for the lanes that can win.

    The lane list is read once; `add_lane`, the only way highway-env changes a graph, drops it."""

    _fastsim_lanes: tuple | None = None  # (lane indexes, lanes, _LaneTable), in graph order
    _fastsim_axis: tuple | None = None  # _axis_table(), () when the lanes are not all along an axis

    def add_lane(self, _from: str, _to: str, lane) -> None:
        super().add_lane(_from, _to, lane)
        self._fastsim_lanes = self._fastsim_axis = None

    def _lane_table(self) -> tuple:
        if self._fastsim_lanes is None:
            items = [((_from, _to, _id), lane) for _from, to_dict in self.graph.items()
                     for _to, lanes in to_dict.items() for _id, lane in enumerate(lanes)]
            geometries = tuple(_lane_geometry(lane) for _, lane in items)
            table = _TABLES.get(geometries)
            if table is None:
                if len(_TABLES) >= _MAX_TABLES:
                    _TABLES.pop(next(iter(_TABLES)))
                table = _TABLES[geometries] = _LaneTable(geometries)
            # Per lane, for the distance formula on floats: its class, kind (0 if its instance overrides a
            # lane method), length and, for a straight lane, heading as floats.
            facts = []
            for _, lane in items:
                kind = _LANE_KINDS.get(type(lane), 0)
                if kind and not _LANE_METHOD_NAMES.isdisjoint(vars(lane)):
                    kind = 0
                length = float(lane.length) if kind and type(lane.length) in _NUMBER else None
                heading = float(lane.heading) if kind == STRAIGHT and type(lane.heading) in _NUMBER else None
                facts.append((type(lane), kind if length is not None else 0, length, heading))
            self._fastsim_lanes = ([index for index, _ in items], [lane for _, lane in items], table, facts)
        return self._fastsim_lanes

    def get_closest_lane_index(self, position, heading=None):
        return self._closest_lane_index(position, heading, None)

    def _axis_table(self, lane_types: frozenset):
        """When every lane is a StraightLane along an axis (highway-v0, highway-fast): the lane indexes,
        the lanes, and per lane (start x, y, direction x, y, lateral x, y, length, heading) as arrays of
        shape (lanes,); else None."""
        indexes, lanes, _, facts = self._lane_table()
        if self._fastsim_axis is None:
            axes = [_axis_aligned(lane) if kind == STRAIGHT and heading is not None else None
                    for lane, (_, kind, _, heading) in zip(lanes, facts)]
            if lanes and None not in axes:
                columns = np.array([axis + (length, heading) for axis, (_, _, length, heading) in zip(axes, facts)])
                self._fastsim_axis = (indexes, lanes, *columns.T)
            else:
                self._fastsim_axis = ()
        if not self._fastsim_axis or StraightLane not in lane_types:
            return None
        return self._fastsim_axis

    def _closest_lane_index(self, position, heading, frame):
        """get_closest_lane_index; with a frame (inside FastRoad.step), known lanes' distances are
        computed here from memoised coordinates, by AbstractLane.distance_with_heading's formula."""
        indexes, lanes, table, facts = self._lane_table()
        if type(position) is np.ndarray and position.shape == (2,):
            x, y = position.tolist()
        else:
            try:
                x, y = float(position[0]), float(position[1])
            except (TypeError, IndexError, ValueError):
                return super().get_closest_lane_index(position, heading)
        numeric_heading = heading is None or type(heading) in _NUMBER
        finite_heading = heading is None or (math.isfinite(heading) if numeric_heading else np.isfinite(heading))
        if not lanes or not (math.isfinite(x) and math.isfinite(y)) or not finite_heading:
            return super().get_closest_lane_index(position, heading)  # its errors and NaN rules
        cell = table.cell(x, y)
        if cell is None:
            return super().get_closest_lane_index(position, heading)
        # The formula below runs on floats: only for a heading whose type keeps it exact.
        lane_types = frame.lane_types if frame is not None and numeric_heading else None
        heading_f = None if heading is None or lane_types is None else float(heading)
        memo = frame.memo if lane_types is not None and type(position) is np.ndarray else None
        best = best_k = None
        for bound, k in zip(*cell):
            if best is not None and bound > best:
                break  # every lane left is provably further than the best one
            lane = lanes[k]
            cls, kind, length, lane_heading = facts[k]
            if kind and lane_types is not None and cls in lane_types:
                if memo is not None:
                    key = (lane, x, y) if x and y else _memo_key(lane, x, y)
                    coords = memo.get(key)
                    if coords is None:
                        coords = memo[key] = _local_coordinates(lane, kind, position)
                else:
                    coords = _local_coordinates(lane, kind, position)
                s, r = float(coords[0]), float(coords[1])
                # AbstractLane.distance: abs(r) + max(s - length, 0) + max(0 - s, 0);
                # distance_with_heading adds heading_weight (1.0) * np.abs(wrap_to_pi(heading - heading_at(s)))
                over, under = s - length, 0 - s  # max(x, 0) is `0 if 0 > x else x`, as the builtin picks
                d = abs(r) + (0 if 0 > over else over) + (0 if 0 > under else under)
                if heading is not None:
                    if lane_heading is None:
                        lane_heading = float(_heading_at(lane, kind, coords[0]))
                    d = d + 1.0 * abs(utils.wrap_to_pi(heading_f - lane_heading))
            else:
                d = lane.distance_with_heading(position, heading)
            if d != d:  # NaN: np.argmin would pick the first NaN; leave that to the stock code
                return super().get_closest_lane_index(position, heading)
            if best is None or d < best or (d == best and k < best_k):
                best, best_k = d, k  # ties go to the first lane in graph order, as np.argmin
        return indexes[best_k]

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_fastsim_")}
