"""Copies of highway-env's vehicle code (vehicle/behavior.py, controller.py, kinematics.py), statement by
statement; each cites the stock code it replaces.

FastRoad.act() and FastRoad.step() run these copies of `IDMVehicle.act` (with follow_road,
change_lane_policy, mobil, steering_control, acceleration, desired_gap), `ControlledVehicle.act` /
`MDPVehicle.act` without an action, and `Vehicle.step` (with clip_actions and on_state_update), for the
vehicles whose classes known.py lets them drive. Each copy keeps the stock statements in their order and
changes only how a number is computed, in ways that give the same IEEE double:

* + - * / % and comparisons on Python floats instead of numpy scalars: both are IEEE double operations,
  exactly rounded; Python's float % and numpy's remainder both take fmod and add the divisor when the
  signs differ; max(x, 0) is the same builtin. Operands are converted with float() only when their type
  is float, int or np.float64 (checked), so numpy's promotion rules (a float32 operand) cannot change a
  precision. sqrt is correctly rounded everywhere.
* np.clip on a scalar: lanes.clip.
* Everything that is not exactly rounded stays numpy's, one scalar at a time, on the same float64 value:
  np.arcsin, np.arctan, np.tan, np.sin, np.cos, np.arctan2, np.power (numpy's SIMD versions differ from
  libm's by an ulp at times, so math.* is never used for them) and np.dot (OpenBLAS fuses the
  multiply-add of a 2-vector dot product). batched.py runs the same ufuncs over arrays.
* Per frame (frame.py): each vehicle's speed, heading, velocity and direction (what `desired_gap` reads)
  are read once; IDM's free-road term once per (IDM vehicle, ego), its interaction term once per (class,
  ego, front), since MOBIL asks for the same pairs as the vehicles' own acts. Positions, speeds, headings,
  lanes and target speeds do not change while `Road.act()` runs.

Results keep the stock types: stored headings and action values are np.float64 where stock's are, speeds
and timers come from the stock expressions themselves. Every copy takes the vehicle and `frame`, the
frame.py `_Frame` of the Road.act() or Road.step() that calls it.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from .lanes import _NUMBER, PI, _heading_at, clip


_STOCK_ACCELERATION = IDMVehicle.acceleration
_STOCK_DESIRED_GAP = IDMVehicle.desired_gap


class _Kinematics:
    """One vehicle's speed and heading as floats, and (built on demand) its velocity as floats and its
    direction array, as RoadObject.direction and Vehicle.velocity compute them (objects.py, kinematics.py):
    direction = np.array([np.cos(heading), np.sin(heading)]), velocity = speed * direction."""

    __slots__ = ("speed", "heading", "vx", "vy", "direction")

    def __init__(self, speed: float, heading: float) -> None:
        self.speed, self.heading = speed, heading
        self.vx = self.direction = None

    def build(self, v) -> None:
        cos, sin = float(np.cos(v.heading)), float(np.sin(v.heading))
        self.direction = np.array([cos, sin])
        self.vx, self.vy = self.speed * cos, self.speed * sin  # elementwise, as speed * direction


def follow_road(self, frame):
    """ControlledVehicle.follow_road: at the end of a lane, switch to the next one.
    Stock: if network.get_lane(target_lane_index).after_end(position): target_lane_index = network.next_lane(...)
    Returns (target lane index, its lane, the coordinates on it) when the target was kept, for the
    steering to reuse; else None."""
    network = self.road.network
    index = self.target_lane_index
    lane = network.get_lane(index)
    coords = None
    if frame.lane_kind(lane):
        # AbstractLane.after_end: longitudinal > length - VEHICLE_LENGTH / 2
        coords = frame.coords(lane, self)
        after_end = coords[0] > lane.length - lane.VEHICLE_LENGTH / 2
    else:
        after_end = lane.after_end(self.position)
    if after_end:
        self.target_lane_index = network.next_lane(
            self.target_lane_index, route=self.route, position=self.position, np_random=self.road.np_random
        )
        return None
    return (index, lane, coords) if coords is not None else None


def steering_control(self, frame, k: _Kinematics, target_lane_index, known=None,
                     lateral_offset: float = 0.0) -> float:
    """ControlledVehicle.steering_control, as a Python float (stock: float(np.clip(...))).
    known: (index, lane, coordinates) from follow_road, used when index is target_lane_index.
    lateral_offset: track the point this far from the lane's centre line (a registered class's variant,
    see register_act); the stock 0.0 changes nothing, since x - 0.0 is x for every float, ±0 and NaN."""
    if known is not None and known[0] is target_lane_index:
        target_lane, lane_coords = known[1], known[2]
    else:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = frame.coords(target_lane, self)
    lane_next_coords = lane_coords[0] + k.speed * self.TAU_PURSUIT
    kind = frame.lane_kind(target_lane)
    if kind:
        lane_future_heading = _heading_at(target_lane, kind, lane_next_coords)
    else:
        lane_future_heading = target_lane.heading_at(lane_next_coords)
    # Lateral position control: -KP_LATERAL * lateral
    lateral_speed_command = -self.KP_LATERAL * (lane_coords[1] - lateral_offset)
    # Lateral speed to heading: np.arcsin(np.clip(lateral_speed_command / not_zero(speed), -1, 1))
    speed = utils.not_zero(k.speed)
    heading_command = float(np.arcsin(clip(float(lateral_speed_command / speed), -1.0, 1.0)))
    # heading_ref = lane_future_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_ref = float(lane_future_heading) + clip(heading_command, -PI / 4, PI / 4)
    # Heading control: KP_HEADING * wrap_to_pi(heading_ref - heading)  (on floats: Python arithmetic)
    heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - k.heading)
    # Heading rate to steering angle: np.arcsin(np.clip(LENGTH / 2 / not_zero(speed) * rate, -1, 1))
    slip_angle = np.arcsin(clip(self.LENGTH / 2 / speed * heading_rate_command, -1.0, 1.0))
    # np.arctan(2 * np.tan(slip_angle)), clipped to ±MAX_STEERING_ANGLE
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    return clip(float(steering_angle), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)


def _desired_gap(self, frame, ego, k: _Kinematics, front, kf: _Kinematics) -> float:
    """IDMVehicle.desired_gap(ego, front), projected:
    d0 + speed * tau + speed * np.dot(ego.velocity - front.velocity, ego.direction) / (2 * np.sqrt(ab))"""
    d0 = self.DISTANCE_WANTED
    tau = self.TIME_WANTED
    ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
    if k.vx is None:
        k.build(ego)
    if kf.vx is None:
        kf.build(front)
    # ego.velocity - front.velocity is elementwise; the dot product stays numpy's (it may fuse).
    dv = float(np.dot(np.array((k.vx - kf.vx, k.vy - kf.vy)), k.direction))
    return d0 + k.speed * tau + k.speed * dv / (2 * float(np.sqrt(ab)))


def _acceleration(self, frame, ego, front, gap=None):
    """IDMVehicle.acceleration(self, ego_vehicle=ego, front_vehicle=front): a float, or 0 as stock.
    gap: ego.lane_distance_to(front) where the caller has it."""
    if ego is None:
        return 0  # stock: `if not ego_vehicle ...: return 0`
    k = frame.kin(ego)
    kf = frame.kin(front) if front is not None else None
    target = getattr(ego, "target_speed", 0)
    if not k or kf is False or type(target) not in _NUMBER:
        return _STOCK_ACCELERATION(self, ego, front)
    if not isinstance(ego, Vehicle):
        return 0
    lane = ego.lane
    # The free-road term depends on self's constants and ego's target speed, lane and speed only: one
    # per (self, ego) and frame serves the up to seven calls of an act() (MOBIL), while neither changes.
    key = (id(self), id(ego))
    cached = frame.free.get(key)
    if cached is not None and cached[0] is target and cached[1] is lane:
        acceleration = cached[2]
    else:
        target_f = float(target)
        if lane and lane.speed_limit is not None:
            limit = lane.speed_limit
            if type(limit) not in _NUMBER:
                return _STOCK_ACCELERATION(self, ego, front)
            target_f = clip(target_f, 0.0, float(limit))  # np.clip(ego_target_speed, 0, lane.speed_limit)
        # COMFORT_ACC_MAX * (1 - np.power(max(speed, 0) / abs(not_zero(target_speed)), DELTA))
        acceleration = self.COMFORT_ACC_MAX * (
            1 - float(np.power(max(k.speed, 0) / abs(utils.not_zero(target_f)), self.DELTA))
        )
        frame.free[key] = (target, lane, acceleration)
    if front is not None:
        # acceleration -= COMFORT_ACC_MAX * np.power(desired_gap(ego, front) / not_zero(d), 2)
        # That term reads self's class constants only (instances do not override them: _Frame.act_of),
        # so one per (class, ego, front) and frame serves every vehicle's MOBIL.
        key = (type(self), id(ego), id(front))
        term = frame.pairs.get(key)
        if term is None:
            d = frame.lane_distance(ego, front) if gap is None else gap
            d_star = _desired_gap(self, frame, ego, k, front, kf)
            term = frame.pairs[key] = self.COMFORT_ACC_MAX * float(np.power(d_star / utils.not_zero(d), 2))
        acceleration -= term
    return acceleration


def _mobil(self, frame, k: _Kinematics, lane_index) -> bool:
    """IDMVehicle.mobil: should the vehicle change to lane_index?"""
    # Is the maneuver unsafe for the new following vehicle?
    new_preceding, new_following = frame.neighbours(self, lane_index)
    new_following_a = _acceleration(self, frame, new_following, new_preceding)
    new_following_pred_a = _acceleration(self, frame, new_following, self)
    if new_following_pred_a < -self.LANE_CHANGE_MAX_BRAKING_IMPOSED:
        return False
    # Do I have a planned route for a specific lane which is safe for me to access?
    old_preceding, old_following = frame.neighbours(self)
    self_pred_a = _acceleration(self, frame, self, new_preceding)
    if self.route and self.route[0][2] is not None:
        # Wrong direction
        if np.sign(lane_index[2] - self.target_lane_index[2]) != np.sign(self.route[0][2] - self.target_lane_index[2]):
            return False
        # Unsafe braking required
        elif self_pred_a < -self.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
    # Is there an acceleration advantage for me and/or my followers to change lane?
    else:
        self_a = _acceleration(self, frame, self, old_preceding)
        old_following_a = _acceleration(self, frame, old_following, self)
        old_following_pred_a = _acceleration(self, frame, old_following, old_preceding)
        jerk = (self_pred_a - self_a + self.POLITENESS * (
            new_following_pred_a - new_following_a + old_following_pred_a - old_following_a))
        if jerk < self.LANE_CHANGE_MIN_ACC_GAIN:
            return False
    # All clear, let's go!
    return True


def _change_lane_policy(self, frame, k: _Kinematics) -> None:
    """IDMVehicle.change_lane_policy: abort a lane change another vehicle also makes, or decide one
    (MOBIL) every LANE_CHANGE_DELAY."""
    # If a lane change is already ongoing
    if self.lane_index != self.target_lane_index:
        # If we are on correct route but bad lane: abort it if someone else is already changing into the same lane
        if self.lane_index[:2] == self.target_lane_index[:2]:
            for v in self.road.vehicles:
                if (v is not self and v.lane_index != self.target_lane_index
                        and frame.is_controlled(v) and v.target_lane_index == self.target_lane_index):
                    kv = frame.kin(v)
                    if kv:
                        d = frame.lane_distance(self, v)
                        d_star = _desired_gap(self, frame, self, k, v, kv)
                    else:
                        d = self.lane_distance_to(v)
                        d_star = _STOCK_DESIRED_GAP(self, self, v)
                    if 0 < d < d_star:
                        self.target_lane_index = self.lane_index
                        break
        return
    # else, at a given frequency (utils.do_every: duration < timer),
    if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
        return
    self.timer = 0
    # decide to make a lane change
    network = self.road.network
    for lane_index in network.side_lanes(self.lane_index):
        # Is the candidate lane close enough?
        lane = network.get_lane(lane_index)
        if frame.lane_kind(lane):
            # AbstractLane.is_reachable_from: not forbidden, np.abs(lateral) <= 2 * width and
            # 0 <= longitudinal < length + VEHICLE_LENGTH
            if lane.forbidden:
                continue
            longitudinal, lateral = frame.coords(lane, self)
            if not (abs(lateral) <= 2 * lane.width and 0 <= longitudinal < lane.length + lane.VEHICLE_LENGTH):
                continue
        elif not lane.is_reachable_from(self.position):
            continue
        # Only change lane when the vehicle is moving (np.abs(speed) < 1)
        if abs(k.speed) < 1:
            continue
        # Does the MOBIL model recommend a lane change?
        if _mobil(self, frame, k, lane_index):
            self.target_lane_index = lane_index


def _idm_act(self, frame) -> None:
    """IDMVehicle.act(): MOBIL lane changes, steering, IDM acceleration; then Vehicle.act(action)."""
    if self.crashed:
        return
    known = _idm_lateral(self, frame)
    _idm_control(self, frame, known)


def _idm_lateral(self, frame):
    """The lateral half of IDMVehicle.act: follow the road, then MOBIL. Returns follow_road's result."""
    known = follow_road(self, frame)
    if self.enable_lane_change:
        _change_lane_policy(self, frame, frame.kin(self))
    return known


def _idm_control(self, frame, known) -> None:
    """The rest of IDMVehicle.act: steering towards the target lane, IDM behind the front vehicle of the
    current lane and, while changing lane, of the target lane (the smaller), both clipped."""
    action = {}
    steering = steering_control(self, frame, frame.kin(self), self.target_lane_index, known)
    # np.clip(action["steering"], -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE): an np.float64, as stock
    action["steering"] = np.float64(clip(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
    # Longitudinal: IDM
    front_vehicle, rear_vehicle, gap = frame.neighbours_and_gap(self, self.lane_index)
    acceleration = _acceleration(self, frame, self, front_vehicle, gap)
    # When changing lane, check both current and target lanes
    if self.lane_index != self.target_lane_index:
        front_vehicle, rear_vehicle, gap = frame.neighbours_and_gap(self, self.target_lane_index)
        target_idm_acceleration = _acceleration(self, frame, self, front_vehicle, gap)
        acceleration = min(acceleration, target_idm_acceleration)
    # np.clip(action["acceleration"], -ACC_MAX, ACC_MAX): an np.float64, as stock
    action["acceleration"] = np.float64(clip(float(acceleration), -self.ACC_MAX, self.ACC_MAX))
    self.action = action  # Vehicle.act(self, action): `if action: self.action = action`


def _controlled_act(self, frame) -> None:
    """MDPVehicle.act() / ControlledVehicle.act() with no action: follow the road, then both controllers."""
    k = frame.kin(self)
    known = follow_road(self, frame)
    action = {
        "steering": steering_control(self, frame, k, self.target_lane_index, known),
        "acceleration": self.speed_control(self.target_speed),  # the stock method
    }
    action["steering"] = np.float64(clip(action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
    self.action = action  # Vehicle.act(self, action)


def _vehicle_step(self, dt, frame, timer: bool, closest: bool) -> None:
    """IDMVehicle.step (timer += dt, then) Vehicle.step: clip the actions, integrate the bicycle model,
    then on_state_update (the closest lane)."""
    if timer:
        self.timer += dt
    # Vehicle.clip_actions, verbatim
    action = self.action
    if self.crashed:
        action["steering"] = 0
        action["acceleration"] = -1.0 * self.speed
    action["steering"] = float(action["steering"])
    action["acceleration"] = float(action["acceleration"])
    if self.speed > self.MAX_SPEED:
        action["acceleration"] = min(action["acceleration"], 1.0 * (self.MAX_SPEED - self.speed))
    elif self.speed < self.MIN_SPEED:
        action["acceleration"] = max(action["acceleration"], 1.0 * (self.MIN_SPEED - self.speed))
    # beta = np.arctan(1 / 2 * np.tan(delta_f))
    delta_f = action["steering"]
    beta = np.arctan(1 / 2 * np.tan(delta_f))
    # v = speed * np.array([np.cos(heading + beta), np.sin(heading + beta)]); position += v * dt
    speed, heading, beta_f = float(self.speed), float(self.heading), float(beta)
    angle = heading + beta_f
    position = self.position
    x, y = position.tolist()
    position[0] = x + speed * float(np.cos(angle)) * dt
    position[1] = y + speed * float(np.sin(angle)) * dt
    if self.impact is not None:
        self.position += self.impact
        self.crashed = True
        self.impact = None
    # heading += speed * np.sin(beta) / (LENGTH / 2) * dt: an np.float64, as stock
    self.heading = np.float64(heading + speed * float(np.sin(beta)) / (self.LENGTH / 2) * dt)
    self.speed += action["acceleration"] * dt  # verbatim: the stock type
    # Vehicle.on_state_update
    road = self.road
    if road:
        network = road.network
        if closest and network is frame.network:
            self.lane_index = network._closest_lane_index(position, self.heading, frame)
        else:
            self.lane_index = network.get_closest_lane_index(self.position, self.heading)
        self.lane = network.get_lane(self.lane_index)
        if road.record_history:
            self.history.appendleft(self.create_from(self))
