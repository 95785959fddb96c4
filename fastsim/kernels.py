"""Compiled frames: the IDM vehicles' act(), the motion and the collision filter as numba kernels.

On a frame of any size on a network of known lanes (all four scenarios), the IDM vehicles' whole act(),
every vehicle's motion and closest lane, the collision filter, and the road rules' predictions and
pre-check run as numba kernels, vehicle by vehicle in the stock order: copies.py's statements on the
same doubles (numba without fastmath fuses and reorders nothing). The functions whose C-library results
may differ from numpy's (arcsin, arctan, tan, arctan2, pow) are computed only in the `_k_libm_` kernels,
by numpy's own float64 loops called from the compiled code (numpy_loops.py; the C library's where those
cannot be read), where they give numpy's bits (_LIBM_EXACT, checked at import), else by numpy over
arrays between the kernels; the C library's sin and cos are checked against numpy's at import, and the
kernels are off where they differ. An act the kernel cannot take (the ego's, a lane's
end) runs its copy in between. `kernels.KERNELS = False` turns them off. (Without _LIBM_EXACT, frames
of fewer than compiled.NUMPY_ACTS_MIN_VEHICLES vehicles act on the copies: numpy's part costs more there.)

After batched.py a highway-v0 frame is still per-vehicle Python: MOBIL's lane decisions, the neighbour
searches, gathering the batch, storing the motion, the collision filter; and the roundabout's and the
intersection's frames are too small for batched.py at all. Where every lane of the network is a known
one (_motion_lanes: straight, sine, circular, on any road segments) and nothing odd is on the road, the
kernels take a frame of any size:
* Road.act(): the IDM vehicles' whole act(), vehicle by vehicle in the stock order, on arrays gathered
  once (_k_idm_acts); without _LIBM_EXACT, IDM's free-road powers are numpy's, taken beforehand for every
  ego an act can ask about (_k_free_road), and the steering's arcsin, tan and arctan numpy's, afterwards
  for all vehicles at once (_acts_steering: no act reads another vehicle's steering). It stops where a
  vehicle's act is not its to run: another class's copy (the ego's), a target lane past its end (follow_road's next_lane
  walks the graph and may draw a random road), MOBIL on a route that names its lane; that vehicle's copy
  runs in Python, and the kernel goes on from the next one, reading the target lane the copy chose
  (_compiled_acts).
* Road.step(): the motion (_k_motion; without _LIBM_EXACT after numpy's arctan and tan of the slip
  angle), the closest lanes (_closest_lanes; without _LIBM_EXACT numpy's arctan2 on circular lanes and
  arctan on sine lanes between two kernels), and _collisions' filter (_k_collision_pairs).
* RegulatedRoad.enforce_road_rules(): the vehicles' predictions along their routes (_k_predictions)
  and the spherical pre-check of every pair (_k_apart).
* Several frames at once: frames_at_once.py's kernel calls these, frame after frame on the same tables.
The kernels are copies.py's copies and _collisions' filter, statement for statement, on the same doubles
(the comments name the code each block follows). What makes that exact:
* numba compiles without fastmath: + - * / and comparisons are the IEEE operations Python does, none
  fused or reordered, and float % is Python's.
* compiled code calls the C library's functions, where numpy may use its own SIMD versions: on the
  Intel VM of bench/results/exactness_probe.json libm's tan, arcsin, arctan and pow differ from numpy's,
  and on an AVX-512 CPU numpy's arcsin, arctan, tan, arctan2 and pow do too. So only the `_k_libm_`
  kernels compute those five, with numpy's own loops (numpy_loops.py), and only under `libm`, which the
  callers read from _LIBM_EXACT (_libm_exact() compares them with numpy's at import; a test reads the
  kernels' source for the rule). Without it numpy
  computes them over arrays between the kernels, where batched._ARRAYS_EXACT has checked that each
  gives, over an array, the bits it gives on each float the stock code passes it. Every kernel may call
  sin and cos (the C library's agree with numpy's on both VMs), % and x * x (np.power(x, 2) is x * x in
  numpy); _kernels_exact() checks those at import on sampled doubles, and the compiled frames are off
  where any differs.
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

try:
    import numba
except ImportError:  # pragma: no cover - in requirements.txt; without it the compiled frames are off
    numba = None

from . import batched, numpy_loops
from .lanes import _EPS, CIRCULAR, PI, SINE, _slack


KERNELS = True  # False: no compiled frames (the tests compare both)

if numba is not None:
    _jit = numba.njit(cache=True, nogil=True)
else:  # pragma: no cover - numba is in requirements.txt; without it the compiled frames are off
    def _jit(function):
        return function

_k_slack = _jit(_slack)  # the filters' room for rounding, in the kernels

# Columns of the lane table (one row per lane, in the network's order) and of the vehicle table.
# L_KIND and after: the lane's kind, a circular lane's centre, radius, start phase and direction, a sine
# lane's amplitude, pulsation and phase (_motion_row), the road segment (from, to) it lies on, and
# L_DEAD_END: 1 where no road leaves the lane's end (its `to` node is not a key of network.graph).
(L_SX, L_SY, L_C0, L_C1, L_L0, L_L1, L_LENGTH, L_HEADING, L_WIDTH, L_LIMIT, L_HAS_LIMIT, L_FORBIDDEN,
 L_VEHICLE_LENGTH, L_LEFT, L_RIGHT, L_KIND, L_CX, L_CY, L_RADIUS, L_START_PHASE, L_DIRECTION, L_AMPLITUDE,
 L_PULSATION, L_PHASE, L_SEGMENT, L_DEAD_END, L_COLUMNS) = range(27)
# V_ACT: 1 the vehicle's act() runs in the kernel (an IDM vehicle), 2 a controlled vehicle's act with no
# action does (ControlledVehicle.act: follow_road, steering_control towards the target lane's centre plus
# V_OFFSET metres, the acceleration left to speed_control), 0 it does nothing (a crashed one), -1 its copy
# runs in Python, the kernel stopping there (_compiled_acts). V_ROUTE: 1 where MOBIL would read the route's
# lane (route[0][2] is not None), which the kernel leaves to the copy. V_NO_ROUTE: 1 where the route is
# None or empty (network.next_lane then reads no route).
(V_X, V_Y, V_SPEED, V_HEADING, V_TARGET_SPEED, V_TIMER, V_DELTA, V_LANE, V_TARGET, V_ACT, V_LANE_CHANGE,
 V_ROUTE, V_NO_ROUTE, V_OFFSET, V_COMFORT_ACC_MAX, V_COMFORT_ACC_MIN, V_DISTANCE_WANTED, V_TIME_WANTED, V_POLITENESS,
 V_MIN_ACC_GAIN, V_MAX_BRAKING_IMPOSED, V_LANE_CHANGE_DELAY, V_ACC_MAX, V_TAU_PURSUIT, V_KP_LATERAL,
 V_KP_HEADING, V_LENGTH, V_MAX_STEERING, V_COLUMNS) = range(29)
# Columns of the acts' output: the target lane (a lane row), the timer reset, the acceleration, and
# steering_control's first operands (its arcsin, tan and arctan are numpy's, _acts_steering): the
# longitudinal position TAU_PURSUIT ahead on the target lane, the lane's heading there (a sine lane's
# without its arctan term), and the clipped argument of the first arcsin; the steering itself where the
# kernel computes it (libm).
O_TARGET, O_RESET, O_ACCELERATION, O_AHEAD, O_HEADING, O_ARCSIN, O_STEERING, O_COLUMNS = range(8)
# The free-road term's slots per IDM vehicle (_k_free_road): itself, the vehicle behind it on its lane,
# and behind it on its left and right lanes (MOBIL's old and new followers): the egos its acceleration
# calls can take.
FREE_ROAD_SLOTS = 4
_IDM_COLUMNS = ("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED", "POLITENESS",
                "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY", "ACC_MAX",
                "TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "LENGTH", "MAX_STEERING_ANGLE")
_GET_IDM_COLUMNS = operator.attrgetter(*_IDM_COLUMNS)
_CONTROL_COLUMNS = _IDM_COLUMNS[_IDM_COLUMNS.index("TAU_PURSUIT"):]  # what a controlled vehicle's steering reads
_GET_CONTROL_COLUMNS = operator.attrgetter(*_CONTROL_COLUMNS)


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


# The kernels that compute arcsin, arctan, tan, arctan2 or pow, by numpy's own loops (numpy_loops.py: the
# C library's where those cannot be read): only these (a test reads the source), and only where `libm`
# (_LIBM_EXACT: the functions they call give numpy's bits here; the name is older than numpy_loops). Elsewhere
# numpy computes them over arrays between the kernels ("numpy's part", below).


@_jit
def _k_libm_arctan2(y, x):
    return numpy_loops.arctan2(y, x)


@_jit
def _k_libm_circular_angle(lanes, lane, x, y, memo):
    # CircularLane.local_coordinates' phi = np.arctan2(delta[1], delta[0]), delta = position - center. Lanes of
    # one centre give the same operands (the roundabout's ring is 16 of its 32 lanes), so memo holds the last
    # (dx, dy, phi) a kernel call computed and is reused where both operands equal it and are not zero (equal
    # nonzero floats are the same bits; zeros of either sign compare equal but arctan2 tells them apart).
    dx, dy = x - lanes[lane, L_CX], y - lanes[lane, L_CY]
    if not (dx == memo[0] and dy == memo[1] and dx != 0.0 and dy != 0.0):
        memo[0], memo[1], memo[2] = dx, dy, numpy_loops.arctan2(dy, dx)
    return memo[2]


@_jit
def _k_libm_sine_atan(lanes, lane, s):
    # SineLane.heading_at's arctan term
    pulsation = lanes[lane, L_PULSATION]
    return numpy_loops.arctan(lanes[lane, L_AMPLITUDE] * pulsation * np.cos(pulsation * s + lanes[lane, L_PHASE]))


@_jit
def _k_libm_power(base, exponent):
    return numpy_loops.power(base, exponent)


@_jit
def _k_libm_beta(steering):
    return numpy_loops.arctan(1 / 2 * numpy_loops.tan(steering))  # Vehicle.step's slip angle


@_jit
def _k_lane_coords(lanes, lane, x, y, angle, libm, memo):
    # lane.local_coordinates((x, y)) for a lane of _motion_lanes, by its kind (lane.py); a circular lane's
    # np.arctan2(dy, dx) is the kernel's own where libm (memo: _k_libm_circular_angle's), else angle,
    # numpy's (_circular_angles)
    kind = lanes[lane, L_KIND]
    if kind == CIRCULAR:
        # CircularLane.local_coordinates, np.linalg.norm(delta) being sqrt(delta.dot(delta)) (_NORM_IS_SQRT_DOT)
        # and delta.dot(delta) the unfused rule
        dx, dy = x - lanes[lane, L_CX], y - lanes[lane, L_CY]  # delta = position - self.center
        start_phase, radius, direction = lanes[lane, L_START_PHASE], lanes[lane, L_RADIUS], lanes[lane, L_DIRECTION]
        if libm:
            angle = _k_libm_circular_angle(lanes, lane, x, y, memo)
        phi = start_phase + _k_wrap_to_pi(angle - start_phase)  # phi = np.arctan2(delta[1], delta[0]), then
        r = np.sqrt((0.0 + dx * dx) + dy * dy)
        return direction * (phi - start_phase) * radius, direction * (radius - r)
    s, r = _k_coords(lanes, lane, x, y)  # StraightLane: two np.dot, the unfused rule for any direction
    if kind == SINE:
        # SineLane.local_coordinates: lateral - amplitude * np.sin(pulsation * longitudinal + phase)
        r = r - lanes[lane, L_AMPLITUDE] * np.sin(lanes[lane, L_PULSATION] * s + lanes[lane, L_PHASE])
    return s, r


@_jit
def _k_circular_heading(lanes, lane, s):
    # CircularLane.heading_at: phi = direction * s / radius + start_phase, psi = phi + pi / 2 * direction
    direction = lanes[lane, L_DIRECTION]
    phi = direction * s / lanes[lane, L_RADIUS] + lanes[lane, L_START_PHASE]
    return phi + PI / 2 * direction


@_jit
def _k_lane_heading(lanes, lane, s, sine_atan, libm):
    # lane.heading_at(s) for a lane of _motion_lanes (_heading_at's formulas); a sine lane's
    # np.arctan(amplitude * pulsation * np.cos(pulsation * s + phase)) is the kernel's own where libm, else
    # sine_atan, numpy's (_sine_atans)
    kind = lanes[lane, L_KIND]
    if kind == CIRCULAR:
        return _k_circular_heading(lanes, lane, s)
    heading = lanes[lane, L_HEADING]
    if kind == SINE:
        if libm:
            sine_atan = _k_libm_sine_atan(lanes, lane, s)
        return heading + sine_atan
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
def _k_free_road_base(table, lanes, ego):
    # _acceleration's max(ego.speed, 0) / abs(not_zero(target_speed)), the target clipped to ego.lane's limit
    target = table[ego, V_TARGET_SPEED]
    lane = int(table[ego, V_LANE])
    if lanes[lane, L_HAS_LIMIT]:
        target = _k_clip(target, 0.0, lanes[lane, L_LIMIT])
    speed = table[ego, V_SPEED]
    if 0 > speed:
        speed = 0.0  # max(speed, 0)
    return speed / abs(_k_not_zero(target))


@_jit
def _k_free_road(table, lanes, s_all, on_all, bases, exponents, egos):
    """The operands of _acceleration's np.power(base, owner.DELTA) for every ego an IDM vehicle's act can
    ask about (FREE_ROAD_SLOTS: itself, and the vehicles behind it on its lane and on its side lanes, as
    _k_mobil finds them), into bases, exponents and egos (-1: an empty slot, whose power is 1); numpy
    then takes the powers (_free_road_powers), where the kernels' own may differ (not libm)."""
    n = table.shape[0]
    for i in range(n):
        for k in range(FREE_ROAD_SLOTS):
            bases[i, k], exponents[i, k], egos[i, k] = 1.0, 1.0, -1
        if table[i, V_ACT] != 1.0:
            continue
        lane_i = int(table[i, V_LANE])
        candidates = (i, _k_neighbours(s_all, on_all, i, lane_i)[1],
                      _k_neighbours(s_all, on_all, i, int(lanes[lane_i, L_LEFT]))[1] if lanes[lane_i, L_LEFT] >= 0 else -1,
                      _k_neighbours(s_all, on_all, i, int(lanes[lane_i, L_RIGHT]))[1] if lanes[lane_i, L_RIGHT] >= 0 else -1)
        for k in range(FREE_ROAD_SLOTS):
            ego = candidates[k]
            if ego >= 0:
                bases[i, k], exponents[i, k], egos[i, k] = _k_free_road_base(table, lanes, ego), table[i, V_DELTA], ego


@_jit
def _k_acceleration(table, lanes, s_all, powers, egos, owner, ego, front, libm):
    # _acceleration(owner, ego, front); stock returns 0 without an ego. The free-road power is the
    # kernel's own where libm, else numpy's from the owner's slot for this ego (NaN where it has none: the
    # caller leaves the act to the copy).
    if ego < 0:
        return 0.0
    power = np.nan
    if libm:
        power = _k_libm_power(_k_free_road_base(table, lanes, ego), table[owner, V_DELTA])
    else:
        for k in range(FREE_ROAD_SLOTS):
            if egos[owner, k] == ego:
                power = powers[owner, k]
                break
    acceleration = table[owner, V_COMFORT_ACC_MAX] * (1 - power)
    if front >= 0:
        lane = int(table[ego, V_LANE])
        d = s_all[lane, front] - s_all[lane, ego]  # ego.lane_distance_to(front), on ego.lane
        ratio = _k_desired_gap(table, owner, ego, front) / _k_not_zero(d)
        acceleration -= table[owner, V_COMFORT_ACC_MAX] * (ratio * ratio)  # np.power(ratio, 2)
    return acceleration


@_jit
def _k_mobil(table, lanes, s_all, on_all, powers, egos, i, lane_index, libm):
    # _mobil, without its route check (where the route names a lane, _k_idm_acts leaves the act to the
    # copy): (whether to change, whether every acceleration had its free-road power)
    new_preceding, new_following, _ = _k_neighbours(s_all, on_all, i, lane_index)
    new_following_a = _k_acceleration(table, lanes, s_all, powers, egos, i, new_following, new_preceding, libm)
    new_following_pred_a = _k_acceleration(table, lanes, s_all, powers, egos, i, new_following, i, libm)
    if new_following_pred_a < -table[i, V_MAX_BRAKING_IMPOSED]:
        return False, not (np.isnan(new_following_a) or np.isnan(new_following_pred_a))
    old_preceding, old_following, _ = _k_neighbours(s_all, on_all, i, int(table[i, V_LANE]))
    self_pred_a = _k_acceleration(table, lanes, s_all, powers, egos, i, i, new_preceding, libm)
    self_a = _k_acceleration(table, lanes, s_all, powers, egos, i, i, old_preceding, libm)
    old_following_a = _k_acceleration(table, lanes, s_all, powers, egos, i, old_following, i, libm)
    old_following_pred_a = _k_acceleration(table, lanes, s_all, powers, egos, i, old_following, old_preceding, libm)
    jerk = (self_pred_a - self_a + table[i, V_POLITENESS] * (
        new_following_pred_a - new_following_a + old_following_pred_a - old_following_a))
    return not jerk < table[i, V_MIN_ACC_GAIN], not (
        np.isnan(new_following_a) or np.isnan(new_following_pred_a) or np.isnan(self_pred_a) or np.isnan(self_a)
        or np.isnan(old_following_a) or np.isnan(old_following_pred_a))


@_jit
def _k_libm_steering(table, lanes, i, target_lane, s_t, r_t):
    # steering_control and the act's np.clip of it, its arcsin, tan and arctan the kernels' own (numpy_loops);
    # r_t: the lateral coordinate on the target lane, less the lateral_offset tracked (none for IDM vehicles)
    speed, heading = table[i, V_SPEED], table[i, V_HEADING]
    lane_future_heading = _k_lane_heading(lanes, target_lane, s_t + speed * table[i, V_TAU_PURSUIT], 0.0, True)
    lateral_speed_command = -table[i, V_KP_LATERAL] * r_t
    speed = _k_not_zero(speed)
    heading_command = numpy_loops.arcsin(_k_clip(lateral_speed_command / speed, -1.0, 1.0))
    heading_ref = lane_future_heading + _k_clip(heading_command, -PI / 4, PI / 4)
    heading_rate_command = table[i, V_KP_HEADING] * _k_wrap_to_pi(heading_ref - heading)
    slip_angle = numpy_loops.arcsin(_k_clip(table[i, V_LENGTH] / 2 / speed * heading_rate_command, -1.0, 1.0))
    steering_angle = numpy_loops.arctan(2 * numpy_loops.tan(slip_angle))
    limit = table[i, V_MAX_STEERING]
    return _k_clip(_k_clip(steering_angle, -limit, limit), -limit, limit)


@_jit
def _k_lane_positions(table, lanes, angles, s_all, r_all, on_all, libm):
    """Every vehicle's coordinates on every lane, and whether it is on the lane for the neighbour search
    (AbstractLane.on_lane with margin 1, width_at being the width), into s_all, r_all, on_all, each
    (lanes, vehicles): arrays the caller made (a kernel that returns an array makes numba unpickle its
    type on every call). angles: _circular_angles of the vehicles on every lane (unread where libm).
    Returns ok, False where a number of the table is not finite, or an IDM vehicle's ACC_MAX or a
    kernel-acting vehicle's MAX_STEERING_ANGLE is not positive (the clip bounds: the sign of a zero result
    would be numpy's)."""
    n, n_lanes = table.shape[0], lanes.shape[0]
    if not np.isfinite(table).all():
        return False
    for v in range(n):
        if table[v, V_ACT] >= 1.0 and not (table[v, V_ACC_MAX] > 0 and table[v, V_MAX_STEERING] > 0):
            return False
    memo = np.full(3, np.nan)  # _k_libm_circular_angle's, reused along a vehicle's lanes
    for v in range(n):
        for lane in range(n_lanes):
            half = lanes[lane, L_WIDTH] / 2 + 1.0  # width / 2 + margin
            rear, front = -lanes[lane, L_VEHICLE_LENGTH], lanes[lane, L_LENGTH] + lanes[lane, L_VEHICLE_LENGTH]
            s, r = _k_lane_coords(lanes, lane, table[v, V_X], table[v, V_Y], angles[lane, v], libm, memo)
            s_all[lane, v], r_all[lane, v] = s, r
            on_all[lane, v] = abs(r) <= half and rear <= s < front
    return True


@_jit
def _k_idm_acts(table, lanes, s_all, r_all, on_all, powers, egos, out, start, libm):
    """The act() of the vehicles from `start` on, in order, into `out` (rows of O_COLUMNS; O_TARGET holds
    every vehicle's target lane on entry). Where libm, all of it, the steering into O_STEERING; else all
    but the steering's arcsin, tan and arctan, which numpy and _k_steering compute from O_AHEAD, O_HEADING
    and O_ARCSIN afterwards (_acts_steering; no other vehicle's act reads a steering), and powers, egos
    are _k_free_road's slots with numpy's powers. A controlled vehicle's row (V_ACT 2, where libm) gets
    only its steering: its acceleration is speed_control's, which the caller calls. Returns the first
    vehicle whose act() the kernel leaves to its copy, its row of `out` untouched (a vehicle of another
    class, a target lane past its end, which needs network.next_lane (but for an IDM vehicle at a dead end
    without a route), MOBIL on a route's lane, an acceleration that is not finite or lacks its power), or
    the number of vehicles when it did them all."""
    n = table.shape[0]
    for i in range(start, n):
        if table[i, V_ACT] == 0.0:
            continue  # crashed: IDMVehicle.act returns at once
        if table[i, V_ACT] == 2.0:
            # ControlledVehicle.act with no action, where follow_road keeps the target lane (else the copy)
            target = int(out[i, O_TARGET])
            if not libm or s_all[target, i] > lanes[target, L_LENGTH] - lanes[target, L_VEHICLE_LENGTH] / 2:
                return i
            if libm:  # (always, here; a `_k_libm_` call stands under `if libm`, which a test reads)
                steering = _k_libm_steering(table, lanes, i, target, s_all[target, i], r_all[target, i] - table[i, V_OFFSET])
                if not np.isfinite(steering):
                    return i
                out[i, O_STEERING] = steering
            continue
        if table[i, V_ACT] != 1.0:
            return i
        lane_i, target = int(table[i, V_LANE]), int(out[i, O_TARGET])
        # follow_road: a target lane past its end (AbstractLane.after_end) needs network.next_lane, except
        # where it returns the target unchanged: no route to read, and no road from the lane's end
        # (next_lane's `self.graph[_to]` raises its KeyError; the roundabout's vehicles that drove off an exit)
        if s_all[target, i] > lanes[target, L_LENGTH] - lanes[target, L_VEHICLE_LENGTH] / 2 and not (
                table[i, V_NO_ROUTE] == 1.0 and lanes[target, L_DEAD_END] == 1.0):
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
                    change, complete = _k_mobil(table, lanes, s_all, on_all, powers, egos, i, candidate, libm)
                    if not complete:
                        return i
                    if change:
                        new_target = candidate
        # _idm_control: IDM on the current and the target lane
        front, _, _ = _k_neighbours(s_all, on_all, i, lane_i)
        a = _k_acceleration(table, lanes, s_all, powers, egos, i, i, front, libm)
        if lane_i != new_target:
            front, _, _ = _k_neighbours(s_all, on_all, i, new_target)
            target_a = _k_acceleration(table, lanes, s_all, powers, egos, i, i, front, libm)
            if target_a < a:
                a = target_a  # min(acceleration, target_idm_acceleration)
        acceleration = _k_clip(a, -table[i, V_ACC_MAX], table[i, V_ACC_MAX])
        if not np.isfinite(acceleration):
            return i
        if libm:
            steering = _k_libm_steering(table, lanes, i, new_target, s_all[new_target, i], r_all[new_target, i])
            if not np.isfinite(steering):
                return i
            out[i, O_STEERING] = steering
        else:
            # steering_control (lateral_offset 0) up to its first arcsin: lane_future_heading (a sine
            # lane's without its arctan term) and np.clip(lateral_speed_command / not_zero(speed), -1, 1)
            ahead = s_all[new_target, i] + table[i, V_SPEED] * table[i, V_TAU_PURSUIT]
            heading = lanes[new_target, L_HEADING]
            if lanes[new_target, L_KIND] == CIRCULAR:
                heading = _k_circular_heading(lanes, new_target, ahead)
            lateral_speed_command = -table[i, V_KP_LATERAL] * r_all[new_target, i]
            out[i, O_AHEAD], out[i, O_HEADING] = ahead, heading
            out[i, O_ARCSIN] = _k_clip(lateral_speed_command / _k_not_zero(table[i, V_SPEED]), -1.0, 1.0)
        out[i, O_TARGET], out[i, O_RESET], out[i, O_ACCELERATION] = new_target, reset, acceleration
    return n


@_jit
def _k_steering(table, out, heading_command, slip_arcsin):
    """steering_control between its two arcsin, for every row: from heading_command = np.arcsin of
    O_ARCSIN and the lane's heading O_HEADING (both complete: numpy's), into slip_arcsin the clipped
    argument of np.arcsin(...) that gives the slip angle."""
    for i in range(table.shape[0]):
        heading_ref = out[i, O_HEADING] + _k_clip(heading_command[i], -PI / 4, PI / 4)
        heading_rate_command = table[i, V_KP_HEADING] * _k_wrap_to_pi(heading_ref - table[i, V_HEADING])
        speed = _k_not_zero(table[i, V_SPEED])
        slip_arcsin[i] = _k_clip(table[i, V_LENGTH] / 2 / speed * heading_rate_command, -1.0, 1.0)


@_jit
def _k_motion(motion, beta, dt, out, lanes, closest, libm):
    """Vehicle.step's bicycle model after clip_actions, for rows of (steering, acceleration, speed, heading,
    x, y, LENGTH / 2); the slip angle np.arctan(1 / 2 * np.tan(steering)) is the kernel's own where libm,
    else beta, numpy's: into out, rows of (x, y, heading, speed). Where libm also on_state_update's closest
    lanes into closest (_k_closest_lanes, in the same call; else numpy's part comes first,
    _closest_lanes). False where a number is not finite."""
    if not (np.isfinite(motion).all() and np.isfinite(beta).all()):
        return False
    for i in range(motion.shape[0]):
        acceleration, speed, heading = motion[i, 1], motion[i, 2], motion[i, 3]
        x, y, half_length = motion[i, 4], motion[i, 5], motion[i, 6]
        if libm:
            slip = _k_libm_beta(motion[i, 0])
        else:
            slip = beta[i]
        angle = heading + slip
        new_x = x + speed * np.cos(angle) * dt
        new_y = y + speed * np.sin(angle) * dt
        new_heading = heading + speed * np.sin(slip) / half_length * dt
        out[i, 0], out[i, 1], out[i, 2] = new_x, new_y, new_heading
        out[i, 3] = speed + acceleration * dt
        if not (np.isfinite(new_x) and np.isfinite(new_y) and np.isfinite(new_heading) and np.isfinite(out[i, 3])):
            return False
    if libm:
        return _k_closest_lanes(lanes, out, out, out, out, closest, libm)  # (s_all, r_all, sine_atans unread)
    return True


@_jit
def _k_coordinates(lanes, states, angles, s_all, r_all):
    """Every vehicle's coordinates on every lane of _motion_lanes at its new (x, y) = states[i, :2], into
    s_all, r_all (lanes, vehicles); angles: _circular_angles of the points (numpy's arctan2)."""
    memo = np.full(3, np.nan)  # (unread: numpy's angles)
    for lane in range(lanes.shape[0]):
        for i in range(states.shape[0]):
            s_all[lane, i], r_all[lane, i] = _k_lane_coords(lanes, lane, states[i, 0], states[i, 1], angles[lane, i], False, memo)


@_jit
def _k_closest_lanes(lanes, states, s_all, r_all, sine_atans, closest, libm):
    """on_state_update's RoadNetwork.get_closest_lane_index for every vehicle at its new (x, y, heading) =
    states[i, :3]: the first lane of the smallest distance_with_heading, into closest. Where libm the
    coordinates and headings are computed here, with the kernels' own functions; else s_all, r_all come from
    _k_coordinates and sine_atans from numpy (_every_sine_atan). False where a distance is not finite."""
    memo = np.full(3, np.nan)  # _k_libm_circular_angle's, reused along a vehicle's lanes
    for i in range(states.shape[0]):
        best, best_distance = -1, 0.0
        for lane in range(lanes.shape[0]):
            if libm:
                s, r = _k_lane_coords(lanes, lane, states[i, 0], states[i, 1], 0.0, libm, memo)
                heading_at = _k_lane_heading(lanes, lane, s, 0.0, libm)
            else:
                s, r = s_all[lane, i], r_all[lane, i]
                heading_at = _k_lane_heading(lanes, lane, s, sine_atans[lane, i], libm)
            over, under = s - lanes[lane, L_LENGTH], 0 - s
            if 0 > over:
                over = 0.0
            if 0 > under:
                under = 0.0
            distance = abs(r) + over + under
            distance = distance + 1.0 * abs(_k_wrap_to_pi(states[i, 2] - heading_at))
            if not np.isfinite(distance):
                return False
            if best < 0 or distance < best_distance:
                best, best_distance = lane, distance
        closest[i] = best
    return True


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
def _k_collision_pairs(facts, dt, pairs):
    """_collisions' filter for vehicles only (no objects), every pair (i, j > i) in the stock order: the
    pairs whose handle_collisions may do something, as rows (i, j). facts rows: (x, y, heading, speed, diagonal / 2, LENGTH / 2, WIDTH / 2, check_collisions,
    collidable). A pair is dropped when handle_collisions returns at once (neither checks collisions, or
    one is not collidable), when the spherical pre-check of _is_colliding holds by more than the slack,
    or when _polygons_apart proves it. The pairs go into the first rows of pairs (n * (n - 1) / 2 rows);
    returns their number, or -1 where a fact is not finite."""
    n = facts.shape[0]
    if not np.isfinite(facts).all():
        return -1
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
    return count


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
def _k_predictions(lanes, vehicles, routes, route_lengths, times, angles, sine_lanes, libm):
    """_predict_constant_speed for rows of (x, y, speed, lane) and their routes (rows of lanes with
    route_head's lane ids filled in, -1 where the graph has no such lane; route_lengths of them each),
    lanes of _motion_lanes, angles: _circular_angles of each vehicle on its lane: (done, positions
    (vehicles, times, 2), headings (vehicles, times), longitudinal positions (vehicles, times)). done[i]
    is False where the prediction reaches a lane the graph lacks (the stock code raises there) or a
    number is not finite. On a sine lane the heading lacks its arctan term, and sine_lanes (vehicles,
    times) holds the lane (else -1) for _predictions to add it."""
    m, n_times = vehicles.shape[0], times.shape[0]
    positions = np.empty((m, n_times, 2))
    headings = np.empty((m, n_times))
    longitudinals = np.zeros((m, n_times))
    done = np.zeros(m, np.bool_)
    sine_lanes[:, :] = -1
    if not np.isfinite(times).all():
        return done, positions, headings, longitudinals
    memo = np.full(3, np.nan)  # _k_libm_circular_angle's
    for i in range(m):
        if not (np.isfinite(vehicles[i]).all() and routes[i, 0] >= 0):
            continue
        # coordinates = vehicle.lane.local_coordinates(vehicle.position)
        s_0, _ = _k_lane_coords(lanes, int(vehicles[i, 3]), vehicles[i, 0], vehicles[i, 1], angles[i], libm, memo)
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
            heading = _k_lane_heading(lanes, lane, longitudinal, 0.0, libm)  # without numpy's arctan term
            if lanes[lane, L_KIND] == SINE and not libm:
                sine_lanes[i, t] = lane
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(heading)):
                done[i] = False
                break
            positions[i, t, 0], positions[i, t, 1], headings[i, t] = x, y, heading
            longitudinals[i, t] = longitudinal
    return done, positions, headings, longitudinals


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
def _k_functions(x):
    """sin, cos, % and x * x as the kernels compute them, for _kernels_exact."""
    out = np.empty((4, x.size))
    for i in range(x.size):
        v = x[i]
        out[0, i] = np.sin(v)
        out[1, i] = np.cos(v)
        out[2, i] = v % (2 * PI)
        out[3, i] = v * v
    return out


def _sample_doubles() -> np.ndarray:
    """The 6,008 doubles the import checks compare functions on: small, moderate and large, of both
    signs, signed zeros and a few exact values."""
    rng = np.random.default_rng(2025)
    return np.concatenate([rng.uniform(-1, 1, 2000), rng.normal(0, 3, 2000), rng.uniform(-40, 40, 2000),
                           [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, PI / 4, -PI / 4]])


def _kernels_exact() -> bool:
    """Whether the C library's sin and cos, which the kernels call, give numpy's bits here (one float at a
    time, as the copies call them), and % and x * x Python's % and np.power(x, 2); False also without
    numba, or when np.dot fuses (the kernels' dot products and CircularLane's norm are the unfused rule),
    or where numpy's ufuncs over arrays are not its ufuncs on each float (batched._ARRAYS_EXACT: the
    functions the kernels leave to numpy run over arrays)."""
    if numba is None or batched._DOT_RULE != "unfused" or not batched._ARRAYS_EXACT:
        return False
    x = _sample_doubles()
    try:
        out = _k_functions(x)
    except Exception:  # pragma: no cover - a numba that cannot compile here: the batched frames
        return False
    xs = x.tolist()
    expected = [np.sin(x), np.cos(x), np.array([v % (2 * PI) for v in xs]), np.array([np.power(v, 2) for v in xs])]
    return all(row.tobytes() == np.asarray(want, dtype=float).tobytes() for row, want in zip(out, expected))


_KERNELS_EXACT = _kernels_exact()


@_jit
def _k_libm_functions(x, exponent):
    """arcsin, arctan, tan, pow and arctan2 as the kernels compute them (numpy_loops), for _libm_exact."""
    out = np.empty((5, x.size))
    for i in range(x.size):
        v = x[i]
        out[0, i] = numpy_loops.arcsin(_k_clip(v, -1.0, 1.0))
        out[1, i] = numpy_loops.arctan(v)
        out[2, i] = numpy_loops.tan(v)
        out[3, i] = _k_libm_power(abs(v) + 1e-3, exponent[i])
        out[4, i] = _k_libm_arctan2(v, x[x.size - 1 - i])  # both arguments of all signs and sizes
    return out


def _libm_exact() -> bool:
    """Whether the kernels' arcsin, arctan, tan, pow and arctan2 (numpy's own loops through numpy_loops, or
    the C library's where those cannot be read) give numpy's bits here (one float at a time, as the copies
    call them) on _sample_doubles(): then the kernels compute them themselves (the `_k_libm_` kernels),
    else numpy computes them between the kernels. (On an AVX-512 CPU the C library's give other last bits
    than numpy's own vector loops.)"""
    if not _KERNELS_EXACT:
        return False
    x = _sample_doubles()
    exponent = np.concatenate([np.full(3000, 4.0), np.random.default_rng(2026).uniform(3.5, 4.5, x.size - 3000)])
    out = _k_libm_functions(x, exponent)
    xs = x.tolist()
    expected = [np.arcsin(np.clip(x, -1, 1)), np.arctan(x), np.tan(x),
                np.array([np.power(abs(v) + 1e-3, e) for v, e in zip(xs, exponent.tolist())]),
                np.array([np.arctan2(v, w) for v, w in zip(xs, xs[::-1])])]
    return all(row.tobytes() == np.asarray(want, dtype=float).tobytes() for row, want in zip(out, expected))


_LIBM_EXACT = _libm_exact()


# numpy's part of a compiled frame, where _LIBM_EXACT is False: arcsin, arctan, tan, arctan2 and pow over
# arrays between the kernels (their C-library results differ from numpy's there: on an AVX-512 CPU numpy
# has its own vector loops for them). batched._ARRAYS_EXACT checks at import that over an array each gives
# the bits it gives on each float alone, as the stock code calls it. The functions below that take `libm`
# (read from _LIBM_EXACT by the caller) skip numpy's work where the kernels call the C library.


def _circular_phi(cx, cy, x, y):
    # CircularLane.local_coordinates: phi = np.arctan2(delta[1], delta[0]), delta = position - self.center
    return np.arctan2(y - cy, x - cx)


def _sine_term(amplitude, pulsation, phase, s):
    # SineLane.heading_at: np.arctan(self.amplitude * self.pulsation * np.cos(self.pulsation * s + self.phase))
    return np.arctan(amplitude * pulsation * np.cos(pulsation * s + phase))


def _circular_angles(lanes, lane, x, y):
    """CircularLane.local_coordinates' phi = np.arctan2(delta[1], delta[0]), delta = position - center,
    for points (x, y) each on its lane row `lane` (arrays of one shape); 0 where the lane is not circular."""
    angles = np.zeros(np.shape(x))
    circular = lanes[lane, L_KIND] == CIRCULAR
    if circular.any():
        rows = lanes[lane[circular]]
        angles[circular] = _circular_phi(rows[:, L_CX], rows[:, L_CY], x[circular], y[circular])
    return angles


def _sine_atans(lanes, lane, s):
    """SineLane.heading_at's np.arctan(amplitude * pulsation * np.cos(pulsation * s + phase)) at
    longitudinal positions s each on its lane row `lane` (arrays of one shape); 0 where not a sine lane."""
    atans = np.zeros(np.shape(s))
    sine = lanes[lane, L_KIND] == SINE
    if sine.any():
        rows = lanes[lane[sine]]
        atans[sine] = _sine_term(rows[:, L_AMPLITUDE], rows[:, L_PULSATION], rows[:, L_PHASE], s[sine])
    return atans


_CURVED = {}  # id(lane table) -> (the table, its circular rows' columns, its sine rows' columns)


def _curved_rows(lanes):
    """(circular rows, their centres' y and x as columns), (sine rows, amplitude, pulsation, phase as
    columns) of a lane table, memoised by identity (the memo holds the table, so its id is not reused)."""
    entry = _CURVED.get(id(lanes))
    if entry is None or entry[0] is not lanes:
        if len(_CURVED) > 64:
            _CURVED.clear()
        kinds = lanes[:, L_KIND]
        circular, sine = np.flatnonzero(kinds == CIRCULAR), np.flatnonzero(kinds == SINE)
        entry = _CURVED[id(lanes)] = (
            lanes, (circular, lanes[circular, L_CY, None], lanes[circular, L_CX, None]),
            (sine, lanes[sine, L_AMPLITUDE, None], lanes[sine, L_PULSATION, None], lanes[sine, L_PHASE, None]))
    return entry[1], entry[2]


def _every_circular_angle(lanes, x, y) -> np.ndarray:
    """_circular_angles of every point (x, y: 1-d) on every lane: (lanes, points), 0 off circular lanes."""
    angles = np.zeros((lanes.shape[0], x.shape[0]))
    (circular, cy, cx), _ = _curved_rows(lanes)
    if circular.size:
        angles[circular] = _circular_phi(cx, cy, x, y)
    return angles


def _every_sine_atan(lanes, s_all) -> np.ndarray:
    """_sine_atans at every lane's longitudinal positions s_all (lanes, points), 0 off sine lanes."""
    atans = np.zeros(s_all.shape)
    _, (sine, amplitude, pulsation, phase) = _curved_rows(lanes)
    if sine.size:
        atans[sine] = _sine_term(amplitude, pulsation, phase, s_all[sine])
    return atans


def _acts_steering(table, lanes, out, libm: bool) -> np.ndarray:
    """steering_control and IDMVehicle.act's clip, for every row of _k_idm_acts' output (read only where
    the kernel computed the act): the kernel's own where libm, else numpy's arcsin, tan and arctan with
    _k_steering's arithmetic between them, the copies' operations in their order."""
    if libm:
        return out[:, O_STEERING]
    heading_command = np.arcsin(out[:, O_ARCSIN])
    if _curved_rows(lanes)[1][0].size:  # lane_future_heading: a sine lane's heading + its arctan term
        target = out[:, O_TARGET].astype(np.int64)
        sine = lanes[target, L_KIND] == SINE
        if sine.any():
            out[sine, O_HEADING] = out[sine, O_HEADING] + _sine_atans(lanes, target[sine], out[sine, O_AHEAD])
    slip_arcsin = np.empty(table.shape[0])
    _k_steering(table, out, heading_command, slip_arcsin)
    steering_angle = np.arctan(2 * np.tan(np.arcsin(slip_arcsin)))
    limit = table[:, V_MAX_STEERING]
    return np.clip(np.clip(steering_angle, -limit, limit), -limit, limit)


_UNREAD = np.zeros((1, 1))  # arguments a kernel does not read in its mode
_UNREAD_INDEXES = np.zeros((1, 1), np.int64)


def _closest_lanes(lanes, states, closest) -> bool:
    """on_state_update's closest lane of every vehicle at its new (x, y, heading) = states[i, :3], as lane
    rows into closest, with numpy's arctan2 and arctan between two kernels (where libm, _k_motion finds
    them itself); False where a distance is not finite."""
    shape = (lanes.shape[0], states.shape[0])
    s_all, r_all = np.empty(shape), np.empty(shape)
    _k_coordinates(lanes, states, _every_circular_angle(lanes, states[:, 0], states[:, 1]), s_all, r_all)
    return _k_closest_lanes(lanes, states, s_all, r_all, _every_sine_atan(lanes, s_all), closest, False)


def _predictions(lanes, vehicles, routes, route_lengths, times, libm: bool):
    """_k_predictions (done, positions, headings) for rows of (x, y, speed, lane), a sine lane's headings
    completed by numpy's arctan unless libm."""
    lane = vehicles[:, 3].astype(np.int64)
    angles = np.zeros(lane.shape) if libm else _circular_angles(lanes, lane, vehicles[:, 0], vehicles[:, 1])
    sine_lanes = np.empty((vehicles.shape[0], times.shape[0]), np.int64)
    done, positions, headings, longitudinals = _k_predictions(lanes, vehicles, routes, route_lengths, times,
                                                              angles, sine_lanes, libm)
    sine = sine_lanes >= 0
    if sine.any():
        headings[sine] = headings[sine] + _sine_atans(lanes, sine_lanes[sine], longitudinals[sine])
    return done, positions, headings


def _lane_positions(table, lanes, libm: bool):
    """_k_lane_positions of the act table's vehicles (ok, s, r, on)."""
    shape = (lanes.shape[0], table.shape[0])
    s_all, r_all, on_all = np.empty(shape), np.empty(shape), np.zeros(shape, np.bool_)
    if libm:
        angles = s_all  # (unread)
    else:
        angles = _every_circular_angle(lanes, np.ascontiguousarray(table[:, V_X]), np.ascontiguousarray(table[:, V_Y]))
    return _k_lane_positions(table, lanes, angles, s_all, r_all, on_all, libm), s_all, r_all, on_all


def _free_road_powers(table, lanes, s_all, on_all, libm: bool):
    """(powers, egos): _k_free_road's slots, their np.power(base, DELTA) taken by numpy (unread where
    libm: the kernel takes the C library's pow)."""
    if libm:
        return _UNREAD, _UNREAD_INDEXES
    n = table.shape[0]
    bases, exponents = np.empty((n, FREE_ROAD_SLOTS)), np.empty((n, FREE_ROAD_SLOTS))
    egos = np.empty((n, FREE_ROAD_SLOTS), np.int64)
    _k_free_road(table, lanes, s_all, on_all, bases, exponents, egos)
    return np.power(bases, exponents), egos


def _warm_up_tables() -> tuple[np.ndarray, np.ndarray]:
    """(lane table, act table) of one straight lane and one vehicle on it: what _warm_up compiles with."""
    lanes = np.zeros((1, L_COLUMNS))
    lanes[0, L_C0] = lanes[0, L_L1] = lanes[0, L_WIDTH] = 1.0
    lanes[0, L_LENGTH], lanes[0, L_LEFT], lanes[0, L_RIGHT] = 100.0, -1.0, -1.0
    table = np.ones((1, V_COLUMNS))
    table[0, V_LANE] = table[0, V_TARGET] = 0.0
    return lanes, table


def _warm_up() -> None:
    """Compile the kernels (or load them from numba's cache beside this file) now, in the importing
    process: train.py's env workers then load what its main process compiled, rather than 24 compiling
    at once."""
    lanes, table = _warm_up_tables()
    for libm in (False, True):
        _, s_all, r_all, on_all = _lane_positions(table, lanes, libm)
        out = np.zeros((1, O_COLUMNS))
        _k_idm_acts(table, lanes, s_all, r_all, on_all, *_free_road_powers(table, lanes, s_all, on_all, libm), out, 0, libm)
        _acts_steering(table, lanes, out, libm)
        _k_motion(np.zeros((1, 7)) + 1.0, np.zeros(1), 0.1, np.empty((1, 4)), lanes, np.empty(1, np.int64), libm)
        _closest_lanes(lanes, np.ones((1, 4)), np.empty(1, np.int64))
        _predictions(lanes, np.zeros((1, 4)), np.zeros((1, 1), np.int64), np.ones(1, np.int64), np.ones(2), libm)
    _k_apart(np.zeros((2, 2, 2)), np.ones(2))
    _k_collision_pairs(np.ones((2, 9)), 0.1, np.empty((1, 2), np.int64))
    _k_polygons_apart(*[1.0] * 16)


if _KERNELS_EXACT:
    _warm_up()
