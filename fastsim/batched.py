"""Batched frames: the copies' arithmetic on numpy arrays over the vehicles of a frame.

On a frame of many vehicles (highway-v0's 50) that all run copies, the copies' arithmetic runs once
over arrays of all of them: elementwise ufuncs give each element the bits they give a lone float
(checked at import), np.dot's fused multiply-add is emulated exactly, and lanes along an axis get their
coordinates and closest lanes from exact float formulas. `batched.BATCH = False` turns them off.

The copies (copies.py) spend most of a highway-v0 frame (50 vehicles) on per-vehicle numpy scalar calls
(np.arcsin, np.tan, np.arctan, np.power, np.sin, np.cos, np.dot: a few µs each on one float) and on
per-vehicle lookups. Four changes, each exact:

1. Ufuncs over arrays. An elementwise ufunc computes each element of an array as it computes a lone
   float (the same loop), so the steering, IDM and bicycle-model arithmetic runs once per frame over
   all vehicles. _array_ufuncs_exact() checks this at import; where it fails, nothing is batched.
   What may be reordered: in Road.act() a vehicle's steering and acceleration read its own target lane
   and every vehicle's position, speed, heading and lane, which no act changes; what an act does
   change (its own target lane, by follow_road and MOBIL, and the road's random generator) stays a
   loop in the stock order. So when every vehicle of the frame runs a copy, the lateral decisions run
   vehicle by vehicle, then the steering and acceleration of all IDM vehicles at once. In Road.step()
   a vehicle's motion reads only its own state: the bicycle model runs for all at once, then each
   vehicle in turn stores its new state and finds its lane.
2. np.dot of desired_gap's 2-vectors. OpenBLAS fuses its multiply-add; _fma emulates one rounding
   exactly (Boldo and Melquiond's algorithm), and _np_dot_rule() checks at import which formula
   gives np.dot's bits here. Where none does, nothing is batched.
3. Lanes along an axis (every lane of highway-v0 and highway-fast). With direction components -1, 0
   or 1 the products of local_coordinates are exact, so its np.dot is float arithmetic, and the
   closest lane of all vehicles after a move is one (vehicles, lanes) array of distances.
4. A lane with many vehicles is searched for front and rear by bisection (frame.py's
   _Frame._sorted_search).

Rows whose numbers are not all finite go to the per-vehicle copies (a NaN's bits are not worth
reasoning about), as do vehicles whose clip bounds are not positive (the sign of a zero result is
numpy's choice) or whose numbers the copies would leave to the stock code. Below BATCH_MIN_VEHICLES a
frame's fixed numpy cost exceeds what it saves (the roundabout, the intersection): the copies run."""

from __future__ import annotations

import numpy as np

from . import copies
from .frame import _Frame
from .lanes import _EPS, _NUMBER, PI, _heading_at, _memo_key, clip
from .network import FastRoadNetwork


BATCH = True  # False: no batched frames, every vehicle runs the per-vehicle copies (the tests compare both);
# 3's coordinates on floats (lanes.py) and 4's bisection (frame.py) serve the copies too (they are exact
# either way)


def _array_ufuncs_exact() -> bool:
    """Whether the ufuncs the batch (and the compiled frames) use give, over an array, the bits they give on each float alone
    (numpy's SIMD dispatch could in principle differ by length), and np.remainder equals Python's %."""
    rng = np.random.default_rng(12345)
    x = np.concatenate([rng.uniform(-1, 1, 256), rng.normal(0, 3, 256), rng.uniform(-40, 40, 256),
                        [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, np.pi / 4, -np.pi / 4]])
    positive = np.abs(x) + 1e-3
    for ufunc in (np.arcsin, np.arctan, np.tan, np.sin, np.cos):
        xs = np.clip(x, -1, 1) if ufunc is np.arcsin else x
        if ufunc(xs).tobytes() != np.array([ufunc(v) for v in xs.tolist()]).tobytes():
            return False
    for exponent in (np.full(x.shape, 4.0), rng.uniform(3.5, 4.5, x.shape), 2):
        e = exponent.tolist() if isinstance(exponent, np.ndarray) else [exponent] * len(x)
        one_by_one = np.array([np.power(v, k) for v, k in zip(positive.tolist(), e)])
        if np.power(positive, exponent).tobytes() != one_by_one.tobytes():
            return False
    if np.remainder(x, 2 * PI).tobytes() != np.array([v % (2 * PI) for v in x.tolist()]).tobytes():
        return False
    reverse = x[::-1].copy()  # arctan2 over arrays: compiled frames take CircularLane's phi from numpy
    if np.arctan2(x, reverse).tobytes() != np.array([np.arctan2(v, w) for v, w in zip(x.tolist(), reverse.tolist())]).tobytes():
        return False
    return np.clip(x, -0.5, 0.5).tobytes() == np.array([clip(v, -0.5, 0.5) for v in x.tolist()]).tobytes()


_ARRAYS_EXACT = _array_ufuncs_exact()
BATCH_MIN_VEHICLES = 16  # fewer vehicles: the copies (measured in docs/fastsim.md, "Batched frames")


def _not_zero(x: np.ndarray) -> np.ndarray:
    """utils.not_zero elementwise: x if |x| > eps, else eps with x's sign (-eps for NaN)."""
    return np.where(np.abs(x) > _EPS, x, np.where(x >= 0, _EPS, -_EPS))


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    return ((x + PI) % (2 * PI)) - PI  # utils.wrap_to_pi


def _two_product(a: np.ndarray, b: np.ndarray):
    """(a * b, its rounding error), both exact: Dekker's product with Veltkamp's split."""
    split = 134217729.0  # 2**27 + 1
    t = split * a
    a_hi = t - (t - a)
    a_lo = a - a_hi
    t = split * b
    b_hi = t - (t - b)
    b_lo = b - b_hi
    p = a * b
    return p, ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo


def _two_sum(a: np.ndarray, b: np.ndarray):
    """(a + b, its rounding error), both exact: Knuth's sum."""
    s = a + b
    z = s - a
    return s, (a - (s - z)) + (b - z)


def _fma(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a * b + c with one rounding, from ordinary operations (Boldo and Melquiond, "Emulation of FMA and
    correctly rounded sums: proved algorithms using rounding to odd", IEEE TC 2008): the exact product,
    added to c exactly, and the two error terms summed rounded to odd before the last rounding. Exact
    while nothing overflows or underflows: callers keep every nonzero magnitude within 2**±300."""
    product, product_error = _two_product(a, b)
    high, low = _two_sum(c, product)
    s, s_error = _two_sum(low, product_error)
    # Round to odd: an inexact sum whose last mantissa bit is even moves one ulp towards the exact value.
    even = (s.view(np.int64) & 1) == 0
    s = np.where((s_error != 0) & even, np.nextafter(s, np.where(s_error > 0, np.inf, -np.inf)), s)
    return high + s


# np.dot of two 2-vectors as BLAS kernels compute it: a sum that starts at +0.0 (so an exact zero is
# +0.0, never -0.0), with or without fused multiply-adds.
_DOT_RULES = {
    "unfused": lambda a0, a1, b0, b1: (0.0 + a0 * b0) + a1 * b1,
    "fused": lambda a0, a1, b0, b1: _fma(a1, b1, 0.0 + a0 * b0),  # OpenBLAS on this x86-64 machine
    "fused, first term last": lambda a0, a1, b0, b1: _fma(a0, b0, 0.0 + a1 * b1),
}


def _np_dot_rule():
    """The formula that gives np.dot's bits for 2-vectors on this machine, of _DOT_RULES, or None."""
    rng = np.random.default_rng(2024)
    angles = rng.uniform(-4, 4, 4000)
    b = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    a = rng.normal(0, 1, (4000, 2)) * 10.0 ** rng.integers(-3, 4, (4000, 1))
    a[:40] = 0.0
    a[40:80] = -0.0  # signed zeros: the sign of an exact zero tells the rules apart too
    a[80:120, 0] = -0.0
    reference = np.array([np.dot(x, y) for x, y in zip(a, b)]).tobytes()
    for name, rule in _DOT_RULES.items():
        if rule(a[:, 0], a[:, 1], b[:, 0], b[:, 1]).tobytes() == reference:
            return name
    return None


_DOT_RULE = _np_dot_rule()


def _dot(a0, a1, b0, b1):
    """np.dot((a0, a1), (b0, b1)) row by row, and per row whether the emulation is exact for its
    magnitudes (rows where it is not go to the per-vehicle copies)."""
    exact = np.ones(a0.shape, dtype=bool)
    for x in (a0, a1, b0, b1):
        magnitude = np.abs(x)
        exact &= (magnitude == 0) | ((magnitude > 2.0**-300) & (magnitude < 2.0**300))
    return _DOT_RULES[_DOT_RULE](a0, a1, b0, b1), exact


def _batch_steering(s, lat, speed, heading, lane_heading, kp_lateral, kp_heading, half_length, max_steering):
    """steering_control for rows of (target-lane coordinates, speed, heading, lane heading ahead) and the
    class constants, lateral_offset 0, then act()'s clip: the same operations in the same order."""
    lateral_speed_command = -kp_lateral * (lat - 0.0)
    speed = _not_zero(speed)
    heading_command = np.arcsin(np.clip(lateral_speed_command / speed, -1.0, 1.0))
    heading_ref = lane_heading + np.clip(heading_command, -PI / 4, PI / 4)
    heading_rate_command = kp_heading * _wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(np.clip(half_length / speed * heading_rate_command, -1.0, 1.0))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    steering = np.clip(steering_angle, -max_steering, max_steering)
    return np.clip(steering, -max_steering, max_steering)  # IDMVehicle.act's np.clip of the action


def _batch_idm(speed, target, delta, comfort_acc_max, owner, speed_e, heading_e, speed_f, heading_f, d, d0,
               tau, two_sqrt_ab):
    """_acceleration's free-road term per vehicle, and per pair row (ego = vehicle owner[r], its front
    vehicle) that term minus the interaction term COMFORT_ACC_MAX * (desired_gap / not_zero(d)) ** 2;
    also per row whether its dot product is exact (see _dot)."""
    # COMFORT_ACC_MAX * (1 - np.power(max(speed, 0) / abs(not_zero(target_speed)), DELTA))
    free = comfort_acc_max * (1 - np.power(np.where(0 > speed, 0.0, speed) / np.abs(_not_zero(target)), delta))
    # desired_gap: dv = np.dot(ego.velocity - front.velocity, ego.direction), direction = (cos, sin)
    cos_e, sin_e = np.cos(heading_e), np.sin(heading_e)
    dv_x = speed_e * cos_e - speed_f * np.cos(heading_f)
    dv_y = speed_e * sin_e - speed_f * np.sin(heading_f)
    dv, exact = _dot(dv_x, dv_y, cos_e, sin_e)
    # d0 + speed * tau + speed * dv / (2 * np.sqrt(ab))
    d_star = d0 + speed_e * tau + speed_e * dv / two_sqrt_ab
    return free, free[owner] - comfort_acc_max[owner] * np.power(d_star / _not_zero(d), 2), exact


def _batched_idm_acts(items: list, frame: _Frame) -> None:
    """The steering and longitudinal halves of _idm_act for (vehicle, follow_road's result) items whose
    lateral decisions are made, in one batch; vehicles the batch cannot take go to the copies."""
    network = frame.network
    fallback = []  # (vehicle, known) for the per-vehicle copies
    batched = []  # per batched vehicle: (vehicle, known, its pair rows or None where no front, ACC_MAX)
    steer_in, free_in = [], []  # one row per batched vehicle
    pair_in = []  # one row per (vehicle, front vehicle): vehicle row, kinematics slots, d, constants
    slots: dict = {}  # id(vehicle) -> its row in `kinematics`, for the velocities of desired_gap
    kinematics = []  # (speed, heading) as floats
    two_sqrt_ab: dict = {}  # class -> desired_gap's 2 * np.sqrt(-COMFORT_ACC_MAX * COMFORT_ACC_MIN)
    for v, known in items:
        k = frame.kin(v)
        cls = type(v)
        # Steering inputs: the target lane's coordinates and its heading TAU_PURSUIT ahead.
        # (A lane fastsim does not know goes to the copies first: its methods then run once, there.)
        target_index = v.target_lane_index
        if known is not None and known[0] is target_index:
            lane, coords = known[1], known[2]
            kind = frame.lane_kind(lane)
        else:
            lane = network.get_lane(target_index)
            kind = frame.lane_kind(lane)
            coords = frame.coords(lane, v) if kind else None
        max_steering, acc_max = cls.MAX_STEERING_ANGLE, cls.ACC_MAX
        limit = v.lane.speed_limit if v.lane else None
        if (not kind or type(coords[0]) not in _NUMBER or type(coords[1]) not in _NUMBER
                or not max_steering > 0 or not acc_max > 0 or (limit is not None and type(limit) not in _NUMBER)):
            fallback.append((v, known))
            continue
        lane_heading = _heading_at(lane, kind, coords[0] + k.speed * cls.TAU_PURSUIT)
        if type(lane_heading) not in _NUMBER:
            fallback.append((v, known))
            continue
        # Acceleration inputs: the free-road term's, then one row per front vehicle.
        target = float(v.target_speed)
        if limit is not None:
            target = clip(target, 0.0, float(limit))  # np.clip(ego_target_speed, 0, lane.speed_limit)
        fronts = [frame.neighbours_and_gap(v, v.lane_index)]
        if v.lane_index != target_index:
            fronts.append(frame.neighbours_and_gap(v, target_index))
        rows, pairs = [], []
        if cls not in two_sqrt_ab:
            two_sqrt_ab[cls] = 2 * float(np.sqrt(-cls.COMFORT_ACC_MAX * cls.COMFORT_ACC_MIN))
        for front, _, gap in fronts:
            if front is None:
                rows.append(None)
                continue
            kf = frame.kin(front)
            if kf is False:
                break  # a front vehicle the copies leave to the stock code
            d = frame.lane_distance(v, front) if gap is None else gap
            ends = []
            for vehicle, kv in ((v, k), (front, kf)):
                slot = slots.get(id(vehicle))
                if slot is None:
                    slot = slots[id(vehicle)] = len(kinematics)
                    kinematics.append((kv.speed, kv.heading))
                ends.append(slot)
            rows.append(len(pair_in) + len(pairs))
            pairs.append((len(free_in), *ends, float(d), cls.DISTANCE_WANTED, cls.TIME_WANTED, two_sqrt_ab[cls]))
        else:
            steer_in.append((coords[0], coords[1], k.speed, k.heading, lane_heading, cls.KP_LATERAL,
                             cls.KP_HEADING, cls.LENGTH / 2, max_steering))
            free_in.append((k.speed, target, v.DELTA, cls.COMFORT_ACC_MAX))
            pair_in += pairs
            batched.append((v, known, rows, acc_max))
            continue
        fallback.append((v, known))
    if batched:
        steer_table = np.array(steer_in, dtype=float)
        free_table = np.array(free_in, dtype=float)
        pair_table = np.array(pair_in, dtype=float).reshape(-1, 7)
        steering = _batch_steering(*steer_table.T)
        owner, ego, front = (pair_table[:, j].astype(int) for j in range(3))
        speed, heading = np.array(kinematics, dtype=float).reshape(-1, 2).T
        free, interaction, exact = _batch_idm(*free_table.T, owner, speed[ego], heading[ego], speed[front],
                                              heading[front], *pair_table[:, 3:].T)
        finite = (np.isfinite(steer_table).all(axis=1) & np.isfinite(steering)
                  & np.isfinite(free_table).all(axis=1) & np.isfinite(free)).tolist()
        row_ok = (exact & np.isfinite(interaction) & np.isfinite(pair_table).all(axis=1)).tolist()
        steering, free, interaction = steering.tolist(), free.tolist(), interaction.tolist()
        for n, (v, known, rows, acc_max) in enumerate(batched):
            if not finite[n] or not all(r is None or row_ok[r] for r in rows):
                fallback.append((v, known))
                continue
            acceleration = free[n] if rows[0] is None else interaction[rows[0]]
            if len(rows) == 2:
                target_idm_acceleration = free[n] if rows[1] is None else interaction[rows[1]]
                if target_idm_acceleration < acceleration:
                    acceleration = target_idm_acceleration  # min(acceleration, target_idm_acceleration)
            v.action = {"steering": np.float64(steering[n]),
                        "acceleration": np.float64(clip(acceleration, -acc_max, acc_max))}
    for v, known in fallback:
        copies._idm_control(v, frame, known)


def _acts_batchable(vehicles: list) -> bool:
    """Whether Road.act() may batch this frame's IDM vehicles."""
    return BATCH and _ARRAYS_EXACT and _DOT_RULE is not None and len(vehicles) >= BATCH_MIN_VEHICLES


def _steps_batchable(vehicles: list) -> bool:
    """Whether Road.step() may batch this frame's motion."""
    return BATCH and _ARRAYS_EXACT and len(vehicles) >= BATCH_MIN_VEHICLES


def _clipped_action(v) -> tuple[float, float]:
    """(steering, acceleration) as Vehicle.clip_actions leaves v.action, computed as _vehicle_step does,
    without storing them."""
    action = v.action
    if v.crashed:
        steering, acceleration = 0, -1.0 * v.speed
    else:
        steering, acceleration = action["steering"], action["acceleration"]
    steering, acceleration = float(steering), float(acceleration)
    if v.speed > v.MAX_SPEED:
        acceleration = min(acceleration, 1.0 * (v.MAX_SPEED - v.speed))
    elif v.speed < v.MIN_SPEED:
        acceleration = max(acceleration, 1.0 * (v.MIN_SPEED - v.speed))
    return steering, acceleration


def _batched_steps(vehicles: list, hows: list, dt, frame: _Frame, closest: bool) -> bool:
    """_vehicle_step for every vehicle of the frame, the bicycle model as arrays; False (nothing changed)
    when a number is not finite or two vehicles share a position array, for the per-vehicle copies."""
    clipped, kinematics = [], []
    for v in vehicles:
        steering, acceleration = _clipped_action(v)  # stored below, in the stock order
        clipped.append((steering, acceleration))
        x, y = v.position.tolist()
        kinematics.append((steering, float(v.speed), float(v.heading), x, y, v.LENGTH / 2))
    if len({id(v.position) for v in vehicles}) != len(vehicles):
        return False
    table = np.array(kinematics, dtype=float)
    steering, speed, heading, x, y, half_length = table.T
    beta = np.arctan(1 / 2 * np.tan(steering))
    angle = heading + beta
    new_x = x + speed * np.cos(angle) * dt
    new_y = y + speed * np.sin(angle) * dt
    new_heading = heading + speed * np.sin(beta) / half_length * dt
    if not (np.isfinite(table).all() and np.isfinite(new_x).all() and np.isfinite(new_y).all()
            and np.isfinite(new_heading).all()):
        return False
    network = frame.network
    closest_lanes = _batched_closest_lanes(new_x, new_y, new_heading, frame) if closest else None
    for n, (v, how, (steering, acceleration), px, py, h) in enumerate(
            zip(vehicles, hows, clipped, new_x.tolist(), new_y.tolist(), new_heading.tolist())):
        if how == 2:
            v.timer += dt  # IDMVehicle.step
        action = v.action
        action["steering"], action["acceleration"] = steering, acceleration
        position = v.position
        position[0], position[1] = px, py
        impact = v.impact
        if impact is not None:
            v.position += impact
            v.crashed = True
            v.impact = None
        v.heading = np.float64(h)
        v.speed += action["acceleration"] * dt  # verbatim: the stock type
        # Vehicle.on_state_update
        road = v.road
        if road:
            if closest_lanes is not None and road.network is network and v.position is position and impact is None:
                v.lane_index = closest_lanes[n]
            elif closest and road.network is network:
                v.lane_index = road.network._closest_lane_index(position, v.heading, frame)
            else:
                v.lane_index = road.network.get_closest_lane_index(v.position, v.heading)
            v.lane = road.network.get_lane(v.lane_index)
            if road.record_history:
                v.history.appendleft(v.create_from(v))
    return True


def _batched_closest_lanes(x: np.ndarray, y: np.ndarray, heading: np.ndarray, frame: _Frame) -> list | None:
    """network.get_closest_lane_index for every vehicle's new pose at once, on a network of lanes along
    the axes (None otherwise): AbstractLane.distance_with_heading's formula, as _closest_lane_index
    computes it on floats, over (vehicles, lanes) arrays; np.argmin takes the first lane of the smallest
    distance, as stock. The coordinates go to the memo, where the next frame's controllers look."""
    network = frame.network
    table = network._axis_table(frame.lane_types) if isinstance(network, FastRoadNetwork) else None
    if table is None:
        return None
    indexes, lanes, sx, sy, c0, c1, l0, l1, length, lane_heading = table
    dx, dy = x[:, None] - sx, y[:, None] - sy  # (vehicles, lanes): position - lane.start
    s, r = 0.0 + dx * c0 + dy * c1, 0.0 + dx * l0 + dy * l1  # exact products: see _axis_aligned
    over, under = s - length, 0 - s
    distance = np.abs(r) + np.where(0 > over, 0.0, over) + np.where(0 > under, 0.0, under)
    distance = distance + 1.0 * np.abs(_wrap_to_pi(heading[:, None] - lane_heading))
    if not np.isfinite(distance).all():
        return None
    memo = frame.memo
    for xi, yi, s_i, r_i in zip(x.tolist(), y.tolist(), s.tolist(), r.tolist()):
        for lane, s_ij, r_ij in zip(lanes, s_i, r_i):
            memo[(lane, xi, yi) if xi and yi else _memo_key(lane, xi, yi)] = (s_ij, r_ij)
    return [indexes[k] for k in np.argmin(distance, axis=1).tolist()]
