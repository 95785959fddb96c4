"""Compiled frames: the IDM vehicles' act(), the motion and the collision filter as numba kernels.

On a frame of any size on a network of known lanes (all four scenarios), the IDM vehicles' whole act(),
every vehicle's motion and closest lane, the collision filter, and the road rules' predictions and
pre-check run as numba kernels, vehicle by vehicle in the stock order: copies.py's statements on the
same doubles (numba without fastmath fuses and reorders nothing; its C-library arcsin, arctan, tan, sin,
cos and pow are checked against numpy's at import, and the kernels are off where one differs). An act
the kernel cannot take (the ego's, a lane's end) runs its copy in between. `kernels.KERNELS = False`
turns them off.

After batched.py a highway-v0 frame is still per-vehicle Python: MOBIL's lane decisions, the neighbour
searches, gathering the batch, storing the motion, the collision filter; and the roundabout's and the
intersection's frames are too small for batched.py at all. Where every lane of the network is a known
one (_motion_lanes: straight, sine, circular, on any road segments) and nothing odd is on the road, the
kernels take a frame of any size:
* Road.act(): the IDM vehicles' whole act(), vehicle by vehicle in the stock order, on arrays gathered
  once (_k_idm_acts). It stops where a vehicle's act is not its to run: another class's copy (the
  ego's), a target lane past its end (follow_road's next_lane walks the graph and may draw a random
  road), MOBIL on a route that names its lane; that vehicle's copy runs in Python, and the kernel goes
  on from the next one, reading the target lane the copy chose (_compiled_acts).
* Road.step(): the motion and closest lanes (_k_motion), and _collisions' filter (_k_collision_pairs).
* RegulatedRoad.enforce_road_rules(): the vehicles' predictions along their routes (_k_predictions)
  and the spherical pre-check of every pair (_k_apart).
The kernels are copies.py's copies and _collisions' filter, statement for statement, on the same doubles
(the comments name the code each block follows). What makes that exact:
* numba compiles without fastmath: + - * / and comparisons are the IEEE operations Python does, none
  fused or reordered, and float % is Python's.
* arcsin, arctan, tan, sin, cos and pow come from the C library in compiled code, where numpy may use
  its own SIMD versions; np.power(x, 2) is x * x in numpy. _kernels_exact() checks all of it at import
  on sampled doubles, and the compiled frames are off where any differs (the Intel VM of
  bench/results/exactness_probe.json: libm's tan, arcsin, arctan and pow differ from numpy's there).
* desired_gap's np.dot must be the unfused rule (_DOT_RULE): no fused multiply-add to emulate.
* a StraightLane's two np.dot are then the unfused rule for any direction, and CircularLane's norm
  is sqrt of that rule (_NORM_IS_SQRT_DOT): _k_lane_coords, _k_lane_heading and _k_lane_position
  compute every known lane's methods.
Anything a kernel cannot take (a number that is not finite, an impact to apply) returns "no" before
anything is stored, and the frame runs batched.py's path (or the copies) instead."""

from __future__ import annotations

import math
import operator

import numpy as np
from highway_env import utils
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import RoadObject

try:
    import numba
except ImportError:  # pragma: no cover - in requirements.txt; without it the compiled frames are off
    numba = None

from . import batched, copies
from .frame import _Frame
from .known import _COLLISION_METHODS, _STOCK_IS_COLLIDING, _STOCK_POLYGONS_INTERSECTING, _Checks, _stock_collisions
from .lanes import _EPS, _NORM_IS_SQRT_DOT, _NUMBER, CIRCULAR, PI, SINE, _slack
from .network import FastRoadNetwork


KERNELS = True  # False: no compiled frames (the tests compare both)

if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)
else:  # pragma: no cover - numba is in requirements.txt; without it the compiled frames are off
    def _jit(function):
        return function

_k_slack = _jit(_slack)  # the filters' room for rounding, in the kernels

# Columns of the lane table (one row per lane, in the network's order) and of the vehicle table.
# L_KIND and after: the lane's kind, a circular lane's centre, radius, start phase and direction, a sine
# lane's amplitude, pulsation and phase (_motion_row), and the road segment (from, to) it lies on.
(L_SX, L_SY, L_C0, L_C1, L_L0, L_L1, L_LENGTH, L_HEADING, L_WIDTH, L_LIMIT, L_HAS_LIMIT, L_FORBIDDEN,
 L_VEHICLE_LENGTH, L_LEFT, L_RIGHT, L_KIND, L_CX, L_CY, L_RADIUS, L_START_PHASE, L_DIRECTION, L_AMPLITUDE,
 L_PULSATION, L_PHASE, L_SEGMENT, L_COLUMNS) = range(26)
# V_ACT: 1 the vehicle's act() runs in the kernel (an IDM vehicle), 0 it does nothing (a crashed one),
# -1 its copy runs in Python, the kernel stopping there (_compiled_acts). V_ROUTE: 1 where MOBIL would
# read the route's lane (route[0][2] is not None), which the kernel leaves to the copy.
(V_X, V_Y, V_SPEED, V_HEADING, V_TARGET_SPEED, V_TIMER, V_DELTA, V_LANE, V_TARGET, V_ACT, V_LANE_CHANGE,
 V_ROUTE, V_COMFORT_ACC_MAX, V_COMFORT_ACC_MIN, V_DISTANCE_WANTED, V_TIME_WANTED, V_POLITENESS,
 V_MIN_ACC_GAIN, V_MAX_BRAKING_IMPOSED, V_LANE_CHANGE_DELAY, V_ACC_MAX, V_TAU_PURSUIT, V_KP_LATERAL,
 V_KP_HEADING, V_LENGTH, V_MAX_STEERING, V_COLUMNS) = range(27)
# Columns of the acts' output: the target lane (a lane row), the timer reset, steering, acceleration.
O_TARGET, O_RESET, O_STEERING, O_ACCELERATION, O_COLUMNS = range(5)
_IDM_COLUMNS = ("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED", "POLITENESS",
                "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY", "ACC_MAX",
                "TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE")
_GET_IDM_COLUMNS = operator.attrgetter(*_IDM_COLUMNS)


@_jit
def _k_not_zero(x):
    # utils.not_zero
    if abs(x) > _EPS:
        return x
    if x >= 0:
        return _EPS
    return -_EPS


@_jit
def _k_clip(x, lo, hi):
    # np.clip for lo < hi and x not NaN (the callers' bounds; a zero bound only where its sign cannot
    # matter: the target speed's, which only reaches not_zero)
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@_jit
def _k_wrap_to_pi(x):
    return ((x + PI) % (2 * PI)) - PI  # utils.wrap_to_pi


@_jit
def _k_coords(lanes, lane, x, y):
    # StraightLane.local_coordinates: its two np.dot as the unfused rule, (0.0 + dx * c0) + dy * c1
    dx, dy = x - lanes[lane, L_SX], y - lanes[lane, L_SY]
    return 0.0 + dx * lanes[lane, L_C0] + dy * lanes[lane, L_C1], 0.0 + dx * lanes[lane, L_L0] + dy * lanes[lane, L_L1]


@_jit
def _k_lane_coords(lanes, lane, x, y):
    # lane.local_coordinates((x, y)) for a lane of _motion_lanes, by its kind (lane.py)
    kind = lanes[lane, L_KIND]
    if kind == CIRCULAR:
        # CircularLane.local_coordinates, np.linalg.norm(delta) being sqrt(delta.dot(delta)) (_NORM_IS_SQRT_DOT)
        # and delta.dot(delta) the unfused rule
        dx, dy = x - lanes[lane, L_CX], y - lanes[lane, L_CY]  # delta = position - self.center
        start_phase, radius, direction = lanes[lane, L_START_PHASE], lanes[lane, L_RADIUS], lanes[lane, L_DIRECTION]
        phi = np.arctan2(dy, dx)
        phi = start_phase + _k_wrap_to_pi(phi - start_phase)
        r = np.sqrt((0.0 + dx * dx) + dy * dy)
        return direction * (phi - start_phase) * radius, direction * (radius - r)
    s, r = _k_coords(lanes, lane, x, y)  # StraightLane: two np.dot, the unfused rule for any direction
    if kind == SINE:
        # SineLane.local_coordinates: lateral - amplitude * np.sin(pulsation * longitudinal + phase)
        r = r - lanes[lane, L_AMPLITUDE] * np.sin(lanes[lane, L_PULSATION] * s + lanes[lane, L_PHASE])
    return s, r


@_jit
def _k_lane_heading(lanes, lane, s):
    # lane.heading_at(s) for a lane of _motion_lanes (_heading_at's formulas)
    kind = lanes[lane, L_KIND]
    if kind == CIRCULAR:
        direction = lanes[lane, L_DIRECTION]
        phi = direction * s / lanes[lane, L_RADIUS] + lanes[lane, L_START_PHASE]
        return phi + PI / 2 * direction
    heading = lanes[lane, L_HEADING]
    if kind == SINE:
        pulsation = lanes[lane, L_PULSATION]
        return heading + np.arctan(lanes[lane, L_AMPLITUDE] * pulsation * np.cos(pulsation * s + lanes[lane, L_PHASE]))
    return heading


@_jit
def _k_neighbours(s_all, on_all, vehicle, lane):
    # _Frame.neighbours_and_gap's loop: (front, rear, s_front - s) on `lane`, -1 for none; the
    # candidates are every vehicle on the lane (AbstractLane.on_lane with margin 1), in road order
    s = s_all[lane, vehicle]
    front = rear = -1
    s_front = s_rear = 0.0
    for v in range(s_all.shape[1]):
        if v == vehicle or not on_all[lane, v]:
            continue
        s_v = s_all[lane, v]
        if s <= s_v and (front < 0 or s_v <= s_front):
            s_front, front = s_v, v
        if s_v < s and (rear < 0 or s_v > s_rear):
            s_rear, rear = s_v, v
    return front, rear, s_front - s


@_jit
def _k_desired_gap(table, owner, ego, front):
    # _desired_gap: d0 + speed * tau + speed * np.dot(ego.velocity - front.velocity, ego.direction) / (2 * np.sqrt(ab))
    d0, tau = table[owner, V_DISTANCE_WANTED], table[owner, V_TIME_WANTED]
    ab = -table[owner, V_COMFORT_ACC_MAX] * table[owner, V_COMFORT_ACC_MIN]
    speed, heading = table[ego, V_SPEED], table[ego, V_HEADING]
    cos_e, sin_e = np.cos(heading), np.sin(heading)
    speed_f, heading_f = table[front, V_SPEED], table[front, V_HEADING]
    dv_x = speed * cos_e - speed_f * np.cos(heading_f)
    dv_y = speed * sin_e - speed_f * np.sin(heading_f)
    dv = (0.0 + dv_x * cos_e) + dv_y * sin_e  # np.dot, the unfused rule
    return d0 + speed * tau + speed * dv / (2 * math.sqrt(ab))


@_jit
def _k_acceleration(table, lanes, s_all, owner, ego, front):
    # _acceleration(owner, ego, front); stock returns 0 without an ego
    if ego < 0:
        return 0.0
    target = table[ego, V_TARGET_SPEED]
    lane = int(table[ego, V_LANE])
    if lanes[lane, L_HAS_LIMIT]:
        target = _k_clip(target, 0.0, lanes[lane, L_LIMIT])
    speed = table[ego, V_SPEED]
    if 0 > speed:
        speed = 0.0  # max(speed, 0)
    acceleration = table[owner, V_COMFORT_ACC_MAX] * (1 - (speed / abs(_k_not_zero(target))) ** table[owner, V_DELTA])
    if front >= 0:
        d = s_all[lane, front] - s_all[lane, ego]  # ego.lane_distance_to(front), on ego.lane
        ratio = _k_desired_gap(table, owner, ego, front) / _k_not_zero(d)
        acceleration -= table[owner, V_COMFORT_ACC_MAX] * (ratio * ratio)  # np.power(ratio, 2)
    return acceleration


@_jit
def _k_mobil(table, lanes, s_all, on_all, i, lane_index):
    # _mobil, without its route check (where the route names a lane, _k_idm_acts leaves the act to the copy)
    new_preceding, new_following, _ = _k_neighbours(s_all, on_all, i, lane_index)
    new_following_a = _k_acceleration(table, lanes, s_all, i, new_following, new_preceding)
    new_following_pred_a = _k_acceleration(table, lanes, s_all, i, new_following, i)
    if new_following_pred_a < -table[i, V_MAX_BRAKING_IMPOSED]:
        return False
    old_preceding, old_following, _ = _k_neighbours(s_all, on_all, i, int(table[i, V_LANE]))
    self_pred_a = _k_acceleration(table, lanes, s_all, i, i, new_preceding)
    self_a = _k_acceleration(table, lanes, s_all, i, i, old_preceding)
    old_following_a = _k_acceleration(table, lanes, s_all, i, old_following, i)
    old_following_pred_a = _k_acceleration(table, lanes, s_all, i, old_following, old_preceding)
    jerk = (self_pred_a - self_a + table[i, V_POLITENESS] * (
        new_following_pred_a - new_following_a + old_following_pred_a - old_following_a))
    return not jerk < table[i, V_MIN_ACC_GAIN]


@_jit
def _k_steering(table, lanes, i, target_lane, s_t, r_t):
    # steering_control (lateral_offset 0) and IDMVehicle.act's np.clip of it
    speed, heading = table[i, V_SPEED], table[i, V_HEADING]
    lane_future_heading = _k_lane_heading(lanes, target_lane, s_t + speed * table[i, V_TAU_PURSUIT])
    lateral_speed_command = -table[i, V_KP_LATERAL] * r_t
    speed = _k_not_zero(speed)
    heading_command = np.arcsin(_k_clip(lateral_speed_command / speed, -1.0, 1.0))
    heading_ref = lane_future_heading + _k_clip(heading_command, -PI / 4, PI / 4)
    heading_rate_command = table[i, V_KP_HEADING] * _k_wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(_k_clip(table[i, V_LENGTH] / 2 / speed * heading_rate_command, -1.0, 1.0))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    limit = table[i, V_MAX_STEERING]
    return _k_clip(_k_clip(steering_angle, -limit, limit), -limit, limit)


@_jit
def _k_lane_positions(table, lanes):
    """Every vehicle's coordinates on every lane, and whether it is on the lane for the neighbour search
    (AbstractLane.on_lane with margin 1, width_at being the width): (ok, s, r, on), each (lanes, vehicles).
    ok is False where a number of the table is not finite, or an IDM vehicle's ACC_MAX or
    MAX_STEERING_ANGLE is not positive (the clip bounds: the sign of a zero result would be numpy's)."""
    n, n_lanes = table.shape[0], lanes.shape[0]
    s_all = np.empty((n_lanes, n))
    r_all = np.empty((n_lanes, n))
    on_all = np.zeros((n_lanes, n), np.bool_)
    if not np.isfinite(table).all():
        return False, s_all, r_all, on_all
    for v in range(n):
        if table[v, V_ACT] == 1.0 and not (table[v, V_ACC_MAX] > 0 and table[v, V_MAX_STEERING] > 0):
            return False, s_all, r_all, on_all
    for lane in range(n_lanes):
        half = lanes[lane, L_WIDTH] / 2 + 1.0  # width / 2 + margin
        rear, front = -lanes[lane, L_VEHICLE_LENGTH], lanes[lane, L_LENGTH] + lanes[lane, L_VEHICLE_LENGTH]
        for v in range(n):
            s, r = _k_lane_coords(lanes, lane, table[v, V_X], table[v, V_Y])
            s_all[lane, v], r_all[lane, v] = s, r
            on_all[lane, v] = abs(r) <= half and rear <= s < front
    return True, s_all, r_all, on_all


@_jit
def _k_idm_acts(table, lanes, s_all, r_all, on_all, out, start):
    """The act() of the vehicles from `start` on, in order, into `out` (rows of O_TARGET, O_RESET,
    O_STEERING, O_ACCELERATION; O_TARGET holds every vehicle's target lane on entry). Returns the first
    vehicle whose act() the kernel leaves to its copy, its row of `out` untouched (a vehicle of another
    class, a target lane past its end, which needs network.next_lane, MOBIL on a route's lane, or a
    result that is not finite), or the number of vehicles when it did them all."""
    n = table.shape[0]
    for i in range(start, n):
        if table[i, V_ACT] == 0.0:
            continue  # crashed: IDMVehicle.act returns at once
        if table[i, V_ACT] != 1.0:
            return i
        lane_i, target = int(table[i, V_LANE]), int(out[i, O_TARGET])
        # follow_road: a target lane past its end (AbstractLane.after_end) needs network.next_lane
        if s_all[target, i] > lanes[target, L_LENGTH] - lanes[target, L_VEHICLE_LENGTH] / 2:
            return i
        new_target, reset = target, False
        # _change_lane_policy
        if table[i, V_LANE_CHANGE] == 1.0:
            if lane_i != target:
                # on the target's road segment (lane_index[:2] == target_lane_index[:2]), abort if
                # another vehicle changes into the same lane too close ahead
                if lanes[lane_i, L_SEGMENT] == lanes[target, L_SEGMENT]:
                    for v in range(n):
                        if v != i and int(table[v, V_LANE]) != target and int(out[v, O_TARGET]) == target:
                            d = s_all[lane_i, v] - s_all[lane_i, i]
                            d_star = _k_desired_gap(table, i, i, v)
                            if 0 < d < d_star:
                                new_target = lane_i
                                break
            elif table[i, V_LANE_CHANGE_DELAY] < table[i, V_TIMER]:  # utils.do_every
                reset = True  # self.timer = 0
                for side in (L_LEFT, L_RIGHT):  # network.side_lanes: id - 1, then id + 1
                    candidate = int(lanes[lane_i, side])
                    if candidate < 0 or lanes[candidate, L_FORBIDDEN]:
                        continue
                    s, r = s_all[candidate, i], r_all[candidate, i]
                    if not (abs(r) <= 2 * lanes[candidate, L_WIDTH]
                            and 0 <= s < lanes[candidate, L_LENGTH] + lanes[candidate, L_VEHICLE_LENGTH]):
                        continue
                    if abs(table[i, V_SPEED]) < 1:
                        continue
                    if table[i, V_ROUTE] == 1.0:
                        return i  # _mobil's route check reads lane ids: the copy's
                    if _k_mobil(table, lanes, s_all, on_all, i, candidate):
                        new_target = candidate
        # _idm_control: steering towards the target lane, IDM on the current and the target lane
        steering = _k_steering(table, lanes, i, new_target, s_all[new_target, i], r_all[new_target, i])
        front, _, _ = _k_neighbours(s_all, on_all, i, lane_i)
        a = _k_acceleration(table, lanes, s_all, i, i, front)
        if lane_i != new_target:
            front, _, _ = _k_neighbours(s_all, on_all, i, new_target)
            target_a = _k_acceleration(table, lanes, s_all, i, i, front)
            if target_a < a:
                a = target_a  # min(acceleration, target_idm_acceleration)
        acceleration = _k_clip(a, -table[i, V_ACC_MAX], table[i, V_ACC_MAX])
        if not (np.isfinite(steering) and np.isfinite(acceleration)):
            return i
        out[i, O_TARGET], out[i, O_RESET], out[i, O_STEERING], out[i, O_ACCELERATION] = \
            new_target, reset, steering, acceleration
    return n


@_jit
def _k_motion(motion, lanes, dt):
    """Vehicle.step's bicycle model after clip_actions, then on_state_update's closest lane, for rows of
    (steering, acceleration, speed, heading, x, y, LENGTH / 2) and lanes of _motion_lanes:
    (ok, rows of (x, y, heading, speed), closest lanes)."""
    n = motion.shape[0]
    out = np.empty((n, 4))
    closest = np.empty(n, np.int64)
    if not np.isfinite(motion).all():
        return False, out, closest
    for i in range(n):
        steering, acceleration, speed, heading = motion[i, 0], motion[i, 1], motion[i, 2], motion[i, 3]
        x, y, half_length = motion[i, 4], motion[i, 5], motion[i, 6]
        beta = np.arctan(1 / 2 * np.tan(steering))
        angle = heading + beta
        new_x = x + speed * np.cos(angle) * dt
        new_y = y + speed * np.sin(angle) * dt
        new_heading = heading + speed * np.sin(beta) / half_length * dt
        out[i, 0], out[i, 1], out[i, 2] = new_x, new_y, new_heading
        out[i, 3] = speed + acceleration * dt
        # RoadNetwork.get_closest_lane_index: the first lane of the smallest distance_with_heading
        best, best_distance = -1, 0.0
        for lane in range(lanes.shape[0]):
            s, r = _k_lane_coords(lanes, lane, new_x, new_y)
            over, under = s - lanes[lane, L_LENGTH], 0 - s
            if 0 > over:
                over = 0.0
            if 0 > under:
                under = 0.0
            distance = abs(r) + over + under
            distance = distance + 1.0 * abs(_k_wrap_to_pi(new_heading - _k_lane_heading(lanes, lane, s)))
            if not np.isfinite(distance):
                return False, out, closest
            if best < 0 or distance < best_distance:
                best, best_distance = lane, distance
        closest[i] = best
        if not (np.isfinite(new_x) and np.isfinite(new_y) and np.isfinite(new_heading) and np.isfinite(out[i, 3])):
            return False, out, closest
    return True, out, closest


@_jit
def _k_polygons_apart(xa, ya, ca, sa, la, wa, dxa, dya, xb, yb, cb, sb, lb, wb, dxb, dyb):
    # _polygons_apart's test (its docstring says why it holds) for rectangles a and b given as
    # (x, y, cos, sin, half length, half width, displacement x, y); the slack covers any rounding
    slack = _k_slack(abs(xa) + abs(ya) + abs(xb) + abs(yb) + la + wa + lb + wb + abs(dxa) + abs(dya)
                     + abs(dxb) + abs(dyb))
    rx, ry = dxa - dxb, dya - dyb
    for axis in range(4):
        if axis == 0:
            nx, ny = ca, sa
        elif axis == 1:
            nx, ny = -sa, ca
        elif axis == 2:
            nx, ny = cb, sb
        else:
            nx, ny = -sb, cb
        pa, pb = xa * nx + ya * ny, xb * nx + yb * ny
        ra = la * abs(ca * nx + sa * ny) + wa * abs(ca * ny - sa * nx)
        rb = lb * abs(cb * nx + sb * ny) + wb * abs(cb * ny - sb * nx)
        min_a, max_a, min_b, max_b = pa - ra, pa + ra, pb - rb, pb + rb
        if not max(min_b - max_a, min_a - max_b) > slack:
            continue
        shift = rx * nx + ry * ny
        if shift < 0:
            min_a += shift
        else:
            max_a += shift
        if max(min_b - max_a, min_a - max_b) > slack:
            return True
    return False


@_jit
def _k_collision_pairs(facts, dt):
    """_collisions' filter for vehicles only (no objects), every pair (i, j > i) in the stock order:
    (ok, the pairs whose handle_collisions may do something, as rows (i, j)); not ok where a fact is not
    finite. facts rows: (x, y, heading, speed, diagonal / 2, LENGTH / 2, WIDTH / 2, check_collisions,
    collidable). A pair is dropped when handle_collisions returns at once (neither checks collisions, or
    one is not collidable), when the spherical pre-check of _is_colliding holds by more than the slack,
    or when _polygons_apart proves it."""
    n = facts.shape[0]
    pairs = np.empty((n * (n - 1) // 2, 2), np.int64)
    if not np.isfinite(facts).all():
        return False, pairs
    # One slack for the frame, as _collisions computes it: _slack(the largest coordinate, twice the
    # largest half diagonal, the largest move).
    slack = _k_slack(np.abs(facts[:, :2]).max() + 2 * facts[:, 4].max() + np.abs(facts[:, 3] * dt).max())
    count = 0
    cos, sin = np.cos(facts[:, 2]), np.sin(facts[:, 2])
    for i in range(n):
        xa, ya, speed_a, half_a = facts[i, 0], facts[i, 1], facts[i, 3], facts[i, 4]
        for j in range(i + 1, n):
            if not (facts[i, 7] or facts[j, 7]) or not (facts[i, 8] and facts[j, 8]):
                continue
            xb, yb = facts[j, 0], facts[j, 1]
            if math.hypot(xb - xa, yb - ya) > half_a + facts[j, 4] + speed_a * dt + slack:
                continue
            if _k_polygons_apart(xa, ya, cos[i], sin[i], facts[i, 5], facts[i, 6], speed_a * cos[i] * dt,
                                 speed_a * sin[i] * dt, xb, yb, cos[j], sin[j], facts[j, 5], facts[j, 6],
                                 facts[j, 3] * cos[j] * dt, facts[j, 3] * sin[j] * dt):
                continue
            pairs[count, 0], pairs[count, 1] = i, j
            count += 1
    return True, pairs[:count]


@_jit
def _k_lane_position(lanes, lane, s):
    # lane.position(s, 0) for a lane of _motion_lanes, as _predict_constant_speed computes it (lane.py)
    kind = lanes[lane, L_KIND]
    if kind == CIRCULAR:
        # center + (radius - lateral * direction) * [cos(phi), sin(phi)], phi = direction * s / radius + start_phase
        direction = lanes[lane, L_DIRECTION]
        phi = direction * s / lanes[lane, L_RADIUS] + lanes[lane, L_START_PHASE]
        radius = lanes[lane, L_RADIUS] - 0.0 * direction
        return lanes[lane, L_CX] + radius * np.cos(phi), lanes[lane, L_CY] + radius * np.sin(phi)
    lateral = 0.0
    if kind == SINE:
        # the straight one, at lateral + amplitude * sin(pulsation * s + phase)
        lateral = lateral + lanes[lane, L_AMPLITUDE] * np.sin(lanes[lane, L_PULSATION] * s + lanes[lane, L_PHASE])
    # start + longitudinal * direction + lateral * direction_lateral
    return (lanes[lane, L_SX] + s * lanes[lane, L_C0] + lateral * lanes[lane, L_L0],
            lanes[lane, L_SY] + s * lanes[lane, L_C1] + lateral * lanes[lane, L_L1])


@_jit
def _k_predictions(lanes, vehicles, routes, route_lengths, times):
    """_predict_constant_speed for rows of (x, y, speed, lane) and their routes (rows of lanes with
    route_head's lane ids filled in, -1 where the graph has no such lane; route_lengths of them each),
    lanes of _motion_lanes: (done, positions (vehicles, times, 2), headings (vehicles, times)). done[i] is
    False where the prediction reaches a lane the graph lacks (the stock code raises there) or a number
    is not finite."""
    m, n_times = vehicles.shape[0], times.shape[0]
    positions = np.empty((m, n_times, 2))
    headings = np.empty((m, n_times))
    done = np.zeros(m, np.bool_)
    if not np.isfinite(times).all():
        return done, positions, headings
    for i in range(m):
        if not (np.isfinite(vehicles[i]).all() and routes[i, 0] >= 0):
            continue
        # coordinates = vehicle.lane.local_coordinates(vehicle.position)
        s_0, _ = _k_lane_coords(lanes, int(vehicles[i, 3]), vehicles[i, 0], vehicles[i, 1])
        done[i] = True
        for t in range(n_times):
            # RoadNetwork.position_heading_along_route(route, coordinates[0] + speed * t, 0, lane_index)
            longitudinal = s_0 + vehicles[i, 2] * times[t]
            k = 0
            lane = routes[i, 0]
            while k + 1 < route_lengths[i] and longitudinal > lanes[lane, L_LENGTH]:
                longitudinal -= lanes[lane, L_LENGTH]
                k += 1
                lane = routes[i, k]
                if lane < 0:
                    break
            if lane < 0:
                done[i] = False
                break
            x, y = _k_lane_position(lanes, lane, longitudinal)
            heading = _k_lane_heading(lanes, lane, longitudinal)
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(heading)):
                done[i] = False
                break
            positions[i, t, 0], positions[i, t, 1], headings[i, t] = x, y, heading
    return done, positions, headings


@_jit
def _k_apart(a, reach):
    """FastRegulatedRoad._apart's matrices for predicted positions a (vehicles, times, 2) and reach[i] =
    vehicle i's LENGTH: near[i, j, t] unless |a[j, t] - a[i, t]| > reach[i] + slack, the slack covering
    any rounding of the distance, and apart[i, j] when near at no time t (every time is near where a
    number is not finite): (apart, near)."""
    m, n_times = a.shape[0], a.shape[1]
    apart = np.zeros((m, m), np.bool_)
    near = np.ones((m, m, n_times), np.bool_)
    if not (np.isfinite(a).all() and np.isfinite(reach).all()):
        return apart, near
    top = 0.0
    for i in range(m):
        for t in range(n_times):
            top = max(top, abs(a[i, t, 0]), abs(a[i, t, 1]))
    slack = _k_slack(2 * top + np.abs(reach).max())
    for i in range(m):
        for j in range(m):
            far = True
            for t in range(n_times):
                dx, dy = a[j, t, 0] - a[i, t, 0], a[j, t, 1] - a[i, t, 1]
                if math.sqrt(dx * dx + dy * dy) > reach[i] + slack:
                    near[i, j, t] = False
                else:
                    far = False
            apart[i, j] = far
    return apart, near


@_jit
def _k_functions(x, exponent):
    """arcsin, arctan, tan, sin, cos, pow, %, x * x and arctan2 as the kernels compute them, for
    _kernels_exact."""
    out = np.empty((9, x.size))
    for i in range(x.size):
        v = x[i]
        out[0, i] = np.arcsin(_k_clip(v, -1.0, 1.0))
        out[1, i] = np.arctan(v)
        out[2, i] = np.tan(v)
        out[3, i] = np.sin(v)
        out[4, i] = np.cos(v)
        out[5, i] = (abs(v) + 1e-3) ** exponent[i]
        out[6, i] = v % (2 * PI)
        out[7, i] = v * v
        out[8, i] = np.arctan2(v, x[x.size - 1 - i])  # both arguments of all signs and sizes
    return out


def _kernels_exact() -> bool:
    """Whether the kernels' functions give numpy's bits here (one float at a time, as the copies call
    them), Python's % and np.power(x, 2); False also without numba, or when np.dot fuses (the kernels'
    dot products and CircularLane's norm are the unfused rule)."""
    if numba is None or batched._DOT_RULE != "unfused" or not batched._ARRAYS_EXACT:
        return False
    rng = np.random.default_rng(2025)
    x = np.concatenate([rng.uniform(-1, 1, 2000), rng.normal(0, 3, 2000), rng.uniform(-40, 40, 2000),
                        [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, PI / 4, -PI / 4]])
    exponent = np.concatenate([np.full(3000, 4.0), rng.uniform(3.5, 4.5, x.size - 3000)])
    try:
        out = _k_functions(x, exponent)
    except Exception:  # pragma: no cover - a numba that cannot compile here: the batched frames
        return False
    xs = x.tolist()
    expected = [np.arcsin(np.clip(x, -1, 1)), np.arctan(x), np.tan(x), np.sin(x), np.cos(x),
                np.array([np.power(abs(v) + 1e-3, e) for v, e in zip(xs, exponent.tolist())]),
                np.array([v % (2 * PI) for v in xs]), np.array([np.power(v, 2) for v in xs]),
                np.array([np.arctan2(v, w) for v, w in zip(xs, xs[::-1])])]
    return all(row.tobytes() == np.asarray(want, dtype=float).tobytes() for row, want in zip(out, expected))


_KERNELS_EXACT = _kernels_exact()


def _warm_up() -> None:
    """Compile the kernels (or load them from numba's cache beside this file) now, in the importing
    process: train.py's env workers then load what its main process compiled, rather than 24 compiling
    at once."""
    lanes = np.zeros((1, L_COLUMNS))
    lanes[0, L_C0] = lanes[0, L_L1] = lanes[0, L_WIDTH] = 1.0
    lanes[0, L_LENGTH], lanes[0, L_LEFT], lanes[0, L_RIGHT] = 100.0, -1.0, -1.0
    table = np.ones((1, V_COLUMNS))
    table[0, V_LANE] = table[0, V_TARGET] = 0.0
    _k_idm_acts(table, lanes, *_k_lane_positions(table, lanes)[1:], np.zeros((1, O_COLUMNS)), 0)
    _k_motion(np.zeros((1, 7)) + 1.0, lanes, 0.1)
    _k_predictions(lanes, np.zeros((1, 4)), np.zeros((1, 1), np.int64), np.ones(1, np.int64), np.ones(2))
    _k_apart(np.zeros((2, 2, 2)), np.ones(2))
    _k_collision_pairs(np.ones((2, 9)), 0.1)
    _k_polygons_apart(*[1.0] * 16)


if _KERNELS_EXACT:
    _warm_up()


def _motion_row(lane, kind: int, length: float) -> list | None:
    """The lane's row of the table _k_motion reads, or None where a number is not a finite float (or an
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
    """(lane indexes, lanes, the lane table, {lane index: row}) for _k_idm_acts: _motion_lanes' rows with
    each lane's side lanes and road segment (kept on the network until add_lane), and its width, speed
    limit, forbidden flag and VEHICLE_LENGTH, read now (the rows are rebuilt when one of them is not the
    object it was); None where _motion_lanes refuses the network or an attribute is not a number the
    kernel computes with exactly."""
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
    return cached[3]


def _acts_compilable(vehicles: list) -> bool:
    """Whether Road.act() may compile this frame's IDM vehicles' acts, whatever their number."""
    return batched.BATCH and KERNELS and _KERNELS_EXACT and len(vehicles) >= 1


def _compiled_acts(road, frame: _Frame, acts: list) -> bool:
    """Road.act() with the IDM vehicles' acts compiled (_k_idm_acts) and the other copies run in Python
    where they come in the road's order (the ego's copy, or an IDM vehicle's that the kernel leaves to
    it); False, with nothing changed, where the frame does not qualify (then the copies run)."""
    vehicles = road.vehicles
    if not (KERNELS and _KERNELS_EXACT) or road.objects or not frame.fast_neighbours or frame.points is None:
        return False
    network = frame.network
    lanes = _act_lanes(network, frame) if isinstance(network, FastRoadNetwork) else None
    if lanes is None:
        return False
    indexes, lane_objects, lane_table, row_of = lanes
    rows, constants = [], {}
    no_constants = [1.0] * len(_IDM_COLUMNS)  # (read only as an IDM vehicle's own constants)
    for v, act, (x, y) in zip(vehicles, acts, frame.points):
        k = frame.kin(v)
        if not k or not frame.is_controlled(v):
            return False
        lane, target = row_of.get(v.lane_index), row_of.get(v.target_lane_index)
        if lane is None or target is None or v.lane is not lane_objects[lane]:
            return False
        # V_X, V_Y, V_SPEED, V_HEADING, V_TARGET_SPEED (a number: act_of checked it for every copy), ...
        row = [x, y, k.speed, k.heading, v.target_speed]
        route = v.route  # None, or a list of lane indexes (MOBIL reads route[0][2])
        plain_route = route is None or (type(route) is list and (
            not route or (type(route[0]) is tuple and len(route[0]) == 3)))
        if act is copies._idm_act and type(v.enable_lane_change) is bool and plain_route:
            cls = type(v)
            values = constants.get(cls)
            if values is None:
                values = constants[cls] = list(_GET_IDM_COLUMNS(cls))
            # ... V_TIMER, V_DELTA, V_LANE, V_TARGET, V_ACT (0: crashed, its act returns at once),
            # V_LANE_CHANGE, V_ROUTE, then the class constants
            row += [v.timer, v.DELTA, lane, target, 0.0 if v.crashed else 1.0, v.enable_lane_change,
                    bool(route) and route[0][2] is not None]
            row += values
        else:
            row += [0.0, 0.0, lane, target, -1.0, 0.0, 0.0]  # its copy runs in Python
            row += no_constants
        rows.append(row)
    table = np.array(rows, dtype=float)
    ok, s_all, r_all, on_all = _k_lane_positions(table, lane_table)
    if not ok:
        return False
    out = np.zeros((len(rows), O_COLUMNS))
    out[:, O_TARGET] = table[:, V_TARGET]
    start = 0
    while start < len(rows):
        stop = start
        if rows[start][V_ACT] != -1.0:
            stop = _k_idm_acts(table, lane_table, s_all, r_all, on_all, out, start)
            _store_acts(vehicles[start:stop], rows[start:stop], out[start:stop].tolist(), indexes)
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
    return True


def _store_acts(vehicles: list, rows: list, out: list, indexes: list) -> None:
    """What _k_idm_acts decided for these vehicles (their table rows, their rows of its output), stored
    as their acts would."""
    for v, row, (target, reset, steering, acceleration) in zip(vehicles, rows, out):
        if row[V_ACT] != 1.0:
            continue  # crashed: IDMVehicle.act returns at once
        if target != row[V_TARGET]:
            v.target_lane_index = indexes[int(target)]
        if reset:
            v.timer = 0
        v.action = {"steering": np.float64(steering), "acceleration": np.float64(acceleration)}


def _steps_compilable(vehicles: list) -> bool:
    """Whether Road.step() may compile this frame's motion and collision filter, whatever
    the number of vehicles: with the roundabout's 5 and the intersection's 8 a step costs 1.2x less CPU
    than on the copies (bench/results/kernels_small_frames.json)."""
    return batched.BATCH and KERNELS and _KERNELS_EXACT and batched._ARRAYS_EXACT and len(vehicles) >= 1


def _compiled_steps(road, hows: list, dt, frame: _Frame) -> list | None:
    """_batched_steps with the bicycle model and the closest lanes compiled (_k_motion): the vehicles'
    new (x, y, heading, speed) as floats; None, with nothing changed, where the frame does not qualify."""
    vehicles = road.vehicles
    if not (KERNELS and _KERNELS_EXACT and frame.fast_closest) or road.record_history:
        return None
    network = frame.network
    lanes = _motion_lanes(network, frame.lane_types) if isinstance(network, FastRoadNetwork) else None
    if lanes is None or len({id(v.position) for v in vehicles}) != len(vehicles):
        return None
    indexes, lane_objects, lane_table, _ = lanes
    motion, clipped = [], []
    for v in vehicles:
        if v.impact is not None or v.road is not road:
            return None
        steering, acceleration = batched._clipped_action(v)  # stored below, in the stock order
        clipped.append((steering, acceleration))
        x, y = v.position.tolist()
        motion.append((steering, acceleration, float(v.speed), float(v.heading), x, y, v.LENGTH / 2))
    ok, out, closest = _k_motion(np.array(motion, dtype=float), lane_table, float(dt))
    if not ok:
        return None
    states = out.tolist()
    for v, how, (steering, acceleration), (x, y, heading, speed), lane in zip(
            vehicles, hows, clipped, states, closest.tolist()):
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
    (_k_collision_pairs); False, with nothing done, where a vehicle's collision code or numbers are not
    the stock ones (then _collisions runs). states: the (x, y, heading, speed) _compiled_steps just
    stored, if it moved the vehicles (numbers that pass the checks here)."""
    vehicles = road.vehicles
    if (not (KERNELS and _KERNELS_EXACT) or road.objects or not checks.intact or type(dt) not in _NUMBER
            or RoadObject._is_colliding is not _STOCK_IS_COLLIDING
            or utils.are_polygons_intersecting is not _STOCK_POLYGONS_INTERSECTING):
        return False
    facts, known = [], {}  # class -> its collision code and polygon are the stock ones
    for v, state in zip(vehicles, states or [None] * len(vehicles)):
        # _collisions' and _polygon_facts' conditions, for every vehicle
        cls = type(v)
        stock = known.get(cls)
        if stock is None:
            stock = known[cls] = _stock_collisions(v) and checks.kind(cls).polygon
        if not (stock and _COLLISION_METHODS.isdisjoint(vars(v)) and v.LENGTH > 0 and v.WIDTH > 0):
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
    ok, pairs = _k_collision_pairs(np.array(facts, dtype=float), float(dt))
    if not ok:
        return False
    for i, j in pairs.tolist():
        vehicles[i].handle_collisions(vehicles[j], dt)
    return True
