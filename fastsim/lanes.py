"""Exact float arithmetic on highway-env's lanes, and the numbers fastsim accepts.

Every filter of the other layers is conservative: it drops an item only when it fails its test by more
than _slack() metres, far more than the rounding error of a few float operations.

Lane coordinates come from the lane's own `local_coordinates`, except where a formula here gives the
same double: CircularLane's statements with np.linalg.norm(delta) written as the sqrt(delta.dot(delta))
it is (numpy 2.3/2.4's source), and a StraightLane along an axis, whose products are exact
(_axis_aligned). A memo of lane coordinates: `local_coordinates` of the stock lanes is a pure function
of the lane and the position's two values, and lanes never move, so its results are kept per
(lane, x, y) from one `Road.step()` to the next (the closest-lane search after a move computes exactly
the coordinates the next frame's controllers need). A coordinate equal to ±0 is keyed with its sign as
well (0.0 == -0.0 as a key, but their arithmetic can differ).

np.clip(x, lo, hi) on a scalar becomes a comparison when x lies strictly inside or outside the bounds
(any clip returns x, lo or hi there); on a bound or for NaN numpy's own np.clip decides, since the sign
of a zero result depends on how it orders its min and max.
"""

from __future__ import annotations

import math
import operator

import numpy as np
from highway_env import utils
from highway_env.road.lane import CircularLane, SineLane, StraightLane


NEIGHBOUR_MARGIN = 1  # the `margin=1` of Road.neighbour_vehicles' on_lane test [m]
PI = np.pi  # a Python float: utils.wrap_to_pi's and the controllers' np.pi
_EPS = 1e-2  # utils.not_zero's eps


def _slack(magnitude: float) -> float:
    """Extra room [m] for rounding: coordinates of size M carry errors of about 1e-16 * M, so this is
    more than a million times the error of any short float formula on them."""
    return 1e-6 + 1e-9 * magnitude


# Types whose arithmetic is IEEE double in numpy and in Python alike (ints convert exactly).
_NUMBER = frozenset({float, int, np.float64})
_FLOAT64 = np.dtype(np.float64)  # the dtype of positions (another instance, e.g. byte-swapped: stock code)


_LANE_METHODS = ("local_coordinates", "heading_at", "width_at", "on_lane", "is_reachable_from",
                 "after_end", "distance", "distance_with_heading", "local_angle")
STRAIGHT, SINE, CIRCULAR = 1, 2, 3  # lane kinds; 0: a lane fastsim does not know
_LANE_KINDS = {StraightLane: STRAIGHT, SineLane: SINE, CircularLane: CIRCULAR}


_LANE_METHOD_NAMES = frozenset(_LANE_METHODS)
_GET_LANE_METHODS = operator.attrgetter(*_LANE_METHODS)
_STOCK_LANES = {cls: _GET_LANE_METHODS(cls) for cls in _LANE_KINDS}
_ALL_LANE_TYPES = frozenset(_LANE_KINDS)


def _known_lane_types() -> frozenset:
    """The stock lane classes whose methods are still those of import time."""
    known = [cls for cls, methods in _STOCK_LANES.items() if _GET_LANE_METHODS(cls) == methods]
    return _ALL_LANE_TYPES if len(known) == len(_ALL_LANE_TYPES) else frozenset(known)


def _lane_kind(lane, lane_types: frozenset) -> int:
    """STRAIGHT, SINE or CIRCULAR for an exact stock lane whose methods are highway-env's own, else 0."""
    kind = type(lane)
    if kind not in lane_types or not _LANE_METHOD_NAMES.isdisjoint(vars(lane)):
        return 0
    return _LANE_KINDS[kind]


def _heading_at(lane, kind: int, longitudinal):
    """lane.heading_at(longitudinal) for a known lane kind, by its own formula (lane.py)."""
    if kind == STRAIGHT:
        return lane.heading  # StraightLane.heading_at
    if kind == SINE:
        # SineLane.heading_at: super().heading_at(s) + np.arctan(amplitude * pulsation * np.cos(pulsation * s + phase))
        return lane.heading + np.arctan(lane.amplitude * lane.pulsation * np.cos(lane.pulsation * longitudinal + lane.phase))
    # CircularLane.heading_at: phi = direction * s / radius + start_phase; psi = phi + np.pi / 2 * direction
    phi = lane.direction * longitudinal / lane.radius + lane.start_phase
    return phi + PI / 2 * lane.direction


# np.linalg.norm of a 1-D float64 array is sqrt(x.dot(x)) in the numpy versions whose source was read
# (numpy/linalg/_linalg.py, norm: "sqnorm = x.dot(x); ret = sqrt(sqnorm)"); other versions get the stock call.
_NORM_IS_SQRT_DOT = np.__version__.split(".")[:2] in (["2", "3"], ["2", "4"])


def _local_coordinates(lane, kind: int, position):
    """lane.local_coordinates(position) for a known lane. CircularLane's own statements, with its
    np.linalg.norm(delta) spelled as the sqrt(delta.dot(delta)) it is (not the wrapper's 3 µs)."""
    if kind != CIRCULAR or not _NORM_IS_SQRT_DOT:
        return lane.local_coordinates(position)
    delta = position - lane.center
    if type(delta) is not np.ndarray or delta.dtype != np.float64 or delta.shape != (2,):
        return lane.local_coordinates(position)
    start_phase, radius, direction = lane.start_phase, lane.radius, lane.direction
    if type(start_phase) not in _NUMBER or type(radius) not in _NUMBER or type(direction) not in _NUMBER:
        # CircularLane.local_coordinates, verbatim but for the norm
        phi = np.arctan2(delta[1], delta[0])
        phi = lane.start_phase + utils.wrap_to_pi(phi - lane.start_phase)
        r = np.sqrt(delta.dot(delta))  # np.linalg.norm(delta)
        longitudinal = lane.direction * (phi - lane.start_phase) * lane.radius
        lateral = lane.direction * (lane.radius - r)
        return longitudinal, lateral
    # The same statements on floats; both results are np.float64, as stock's (phi and r are).
    dx, dy = delta.tolist()
    phi = float(np.arctan2(dy, dx))  # np.arctan2(delta[1], delta[0])
    start_phase = float(start_phase)
    phi = start_phase + utils.wrap_to_pi(phi - start_phase)
    r = math.sqrt(float(delta.dot(delta)))  # np.linalg.norm(delta), correctly rounded either way
    return np.float64(direction * (phi - start_phase) * radius), np.float64(direction * (radius - r))


def _axis_aligned(lane) -> tuple | None:
    """(start x, start y, direction x, y, lateral direction x, y) as floats for a StraightLane along an axis
    (every direction component -1, 0 or 1, as on highway-v0's road), else None.

    StraightLane.local_coordinates computes np.dot(position - start, direction) (and the same with
    direction_lateral); OpenBLAS may fuse that multiply-add, which float arithmetic cannot. But with
    components -1, 0 or 1 both products are exact, so fused or not the result is the one rounding of
    the exact sum: `0.0 + dx * c0 + dy * c1` on floats gives the same double (the dot product's sum
    starts at +0.0, which decides the sign of an exact zero, see _DOT_RULES)."""
    start, direction, lateral = lane.start, lane.direction, lane.direction_lateral
    arrays = (start, direction, lateral)
    if any(type(a) is not np.ndarray or a.shape != (2,) for a in arrays):
        return None
    if direction.dtype != np.float64 or lateral.dtype != np.float64 or start.dtype not in (np.float64, np.int64):
        return None
    sx, sy = start.tolist()
    components = direction.tolist() + lateral.tolist()
    if not all(c in (-1.0, 0.0, 1.0) for c in components) or not (abs(sx) < 2**53 and abs(sy) < 2**53):
        return None  # (an int64 start converts to float exactly below 2**53; NaN fails the test)
    return (float(sx), float(sy), *components)


def _axis_coordinates(axis: tuple, x: float, y: float) -> tuple[float, float]:
    """StraightLane.local_coordinates((x, y)) for an _axis_aligned lane (finite x and y: else the stock
    code, where inf * 0 makes NaN either way but which one is not worth reasoning about)."""
    sx, sy, c0, c1, l0, l1 = axis
    dx, dy = x - sx, y - sy  # position - self.start, elementwise
    if not (math.isfinite(dx) and math.isfinite(dy)):
        return None
    return 0.0 + dx * c0 + dy * c1, 0.0 + dx * l0 + dy * l1


def _ring(lane) -> tuple:
    """(cx, cy, r0, r1), or None: a CircularLane point with |p - centre| outside [r0, r1] is not on the lane
    (|lateral| > width / 2 + margin), with room for the rounding of both distances."""
    if not lane.radius > 0:
        return None
    half = lane.width / 2 + NEIGHBOUR_MARGIN
    cx, cy = float(lane.center[0]), float(lane.center[1])
    slack = _slack(abs(cx) + abs(cy) + abs(lane.radius) + half)
    return cx, cy, lane.radius - half - slack, lane.radius + half + slack


def clip(x: float, lo: float, hi: float) -> float:
    """float(np.clip(x, lo, hi)) for Python floats. Strictly inside or outside the bounds every clip
    returns x, lo or hi; on a bound (where the sign of a zero depends on numpy's implementation) and for
    NaN, numpy decides."""
    if lo < x < hi:
        return x
    if lo < hi:
        if x < lo:
            return lo
        if x > hi:
            return hi
    return float(np.clip(x, lo, hi))


def _memo_key(lane, x: float, y: float) -> tuple:
    """The memo's key for a lane and a position: the two floats, and their signs where one is zero
    (0.0 == -0.0 as keys, but not in every formula)."""
    if x and y:
        return lane, x, y
    return lane, x, y, math.copysign(1.0, x), math.copysign(1.0, y)


def _memo_of(network) -> dict:
    """The network's memo of lane coordinates, {(lane, x, y): lane.local_coordinates((x, y))}."""
    memo = network.__dict__.get("_fastsim_memo")
    if memo is None:
        memo = network.__dict__["_fastsim_memo"] = {}
    return memo


def _lane_box(lane) -> tuple[np.ndarray, np.ndarray] | None:
    """An axis-aligned box holding every point where `lane.on_lane(p, margin=NEIGHBOUR_MARGIN)` can be
    True, or None for lane types whose geometry fastsim does not know."""
    kind = type(lane)
    if kind is StraightLane or kind is SineLane:
        # on_lane needs -VEHICLE_LENGTH <= s < length + VEHICLE_LENGTH and |lateral| <= width/2 + margin;
        # a SineLane's lateral coordinate is the straight one minus amplitude * sin(...).
        half = lane.width / 2 + NEIGHBOUR_MARGIN + (abs(lane.amplitude) if kind is SineLane else 0.0)
        a = lane.start - lane.VEHICLE_LENGTH * lane.direction
        b = lane.start + (lane.length + lane.VEHICLE_LENGTH) * lane.direction
        lo, hi = np.minimum(a, b) - half, np.maximum(a, b) + half
    elif kind is CircularLane:
        # |lateral| = |radius - r| <= width/2 + margin, so the point is within that distance of the centre.
        reach = abs(lane.radius) + lane.width / 2 + NEIGHBOUR_MARGIN
        lo, hi = lane.center - reach, lane.center + reach
    else:
        return None
    slack = _slack(float(np.max(np.abs(np.concatenate([lo, hi])))))
    return tuple((lo - slack).tolist()), tuple((hi + slack).tolist())
