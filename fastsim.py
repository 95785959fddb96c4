"""Faster highway-env roads and vehicles with bit-identical trajectories.

    fastsim.accelerate_road(env.unwrapped.road)   # right after the scenario creates its road

Stock highway-env spends its time in two places: scans over all vehicles or all lanes, and
per-vehicle control code that does scalar arithmetic through numpy (np.clip on a Python float costs
3 µs, a numpy scalar operation several times a float one). Both are kept here, rearranged so that every
value the simulation stores is still computed by the same IEEE operations on the same operands.

1. Road-level scans: a test drops the items that provably cannot change the result, then
   highway-env's own code (or the copies of section 2) runs on the rest, in the original order.
   Every filter is conservative: it drops an item only when it fails its test by more than _slack()
   metres, far more than the rounding error of a few float operations.

* Neighbours (`Road.neighbour_vehicles`: every vehicle, every frame, computes the lane coordinates of
  every other). Positions do not change while `Road.act()` runs (every vehicle decides, then all move
  in `Road.step()`), so inside `act()` one snapshot of positions serves every query. Per lane and per
  frame, a box test (and for a circular lane a ring test) drops the vehicles that cannot be on that
  lane, and the lane coordinates and the `on_lane` test run on the rest once, not once per query. Each
  query then runs the stock comparisons over that list, so it picks the same vehicles, ties included.
* Collisions (`Road.step`: every pair). `handle_collisions` returns at once, with no side effects, when
  neither object checks collisions or one is not collidable, and `_is_colliding` returns "no contact"
  when two objects are further apart than (diagonal_i + diagonal_j) / 2 + speed_i * dt. Those pairs are
  dropped (pair by pair when few, by one distance matrix when many), and so are the pairs on which a
  separating axis of the two rectangles, with their displacements over dt, proves that
  are_polygons_intersecting finds neither contact nor a coming one. `handle_collisions` runs on the
  others in the stock pair order (it mutates state, so order matters).
* Closest lane (`RoadNetwork.get_closest_lane_index`: every vehicle, every frame, all lanes; 20 lanes
  at the intersection, 32 at the roundabout). Lower bounds of every lane's distance, computed once per
  2 m grid cell, pick the lanes worth the exact distance; the first lane of smallest distance wins, as
  np.argmin does. Inside `Road.step()` the distance is AbstractLane.distance_with_heading's formula on
  floats (see 2), from memoised coordinates.
* Road rules (`RegulatedRoad.enforce_road_rules`, intersection: every pair predicts both trajectories).
  Each vehicle's prediction is computed once per call (by a copy of
  ControlledVehicle.predict_trajectory_constant_speed, see 2), and one matrix of the spherical
  pre-check over all pairs and time steps answers the pairs that never come within a car's length.
  utils.rotated_rectangles_intersect is decided on floats when each of its 9 test points is inside or
  outside the other rectangle by more than the slack (its own formulas, rotations included), else by
  the stock code.

2. Vehicle code: `FastRoad.act()` and `FastRoad.step()` run their own copies of `IDMVehicle.act` (with
   follow_road, change_lane_policy, mobil, steering_control, acceleration, desired_gap),
   `ControlledVehicle.act` / `MDPVehicle.act` without an action, and `Vehicle.step` (with clip_actions
   and on_state_update), for the vehicles whose classes they know (3). Each copy keeps the stock
   statements in their order, cites them, and changes only how a number is computed, in ways that give
   the same IEEE double:
* + - * / % and comparisons on Python floats instead of numpy scalars: both are IEEE double
  operations, exactly rounded; Python's float % and numpy's remainder both take fmod and add the
  divisor when the signs differ; max(x, 0) is the same builtin. Operands are converted with float()
  only when their type is float, int or np.float64 (checked), so numpy's promotion rules (a float32
  operand) cannot change a precision. sqrt is correctly rounded everywhere.
* np.clip(x, lo, hi) on a scalar becomes a comparison when x lies strictly inside or outside the
  bounds (any clip returns x, lo or hi there); on a bound or for NaN numpy's own np.clip decides,
  since the sign of a zero result depends on how it orders its min and max.
* Everything that is not exactly rounded stays numpy's, one scalar at a time, on the same float64
  value: np.arcsin, np.arctan, np.tan, np.sin, np.cos, np.arctan2, np.power (numpy's SIMD versions
  differ from libm's by an ulp at times, so math.* is never used for them) and np.dot (OpenBLAS fuses
  the multiply-add of a 2-vector dot product). Section 4 runs the same ufuncs over arrays. Lane coordinates
  come from the lane's own `local_coordinates`, except CircularLane's, whose statements are copied
  with np.linalg.norm(delta) written as the sqrt(delta.dot(delta)) it is (numpy 2.3/2.4's source).
* A memo of lane coordinates: `local_coordinates` of the stock lanes is a pure function of the lane
  and the position's two values, and lanes never move, so its results are kept per (lane, x, y) from
  one `Road.step()` to the next (the closest-lane search after a move computes exactly the coordinates
  the next frame's controllers need). A coordinate equal to ±0 is keyed with its sign as well
  (0.0 == -0.0 as a key, but their arithmetic can differ).
* Per frame: each vehicle's speed, heading, velocity and direction (what `desired_gap` reads) are read
  once; IDM's free-road term once per (IDM vehicle, ego), its interaction term once per (class, ego,
  front), since MOBIL asks for the same pairs as the vehicles' own acts. Positions, speeds, headings,
  lanes and target speeds do not change while `Road.act()` runs.
Results keep the stock types: stored headings and action values are np.float64 where stock's are,
speeds and timers come from the stock expressions themselves.

3. Which classes are known. A copy runs only for a vehicle whose class resolves every method the copy
replaces to highway-env's own function (a subclass may only add classes in front of the stock MRO, as
envs.py's IntersectionIDMVehicle, which only carries constants), whose class and instance override
none of them nor the constants the copy reads from the class, whose numbers have the types above, and
(for Vehicle.step) whose position is a float64 array of shape (2,). A class outside highway-env must not
customise attribute access, truth value, equality or hashing, nor define data descriptors (examined
once per class). Every frame first checks that highway-env's classes, utils and Road still hold the
functions of import time, and each class outside highway-env that its methods and constants are
unchanged, so a monkeypatched method gets the stock path from the next frame on. Anything else, and
any lane, road or network class this file does not know, gets highway-env's own code. A class outside
highway-env with its own variant of the controllers (envs.py's NineActionVehicle) may register an
exact copy of its act() built from the copies here (register_act); the same checks hold for it.

4. Batched frames: on a frame of many vehicles (highway-v0's 50) that all run copies, the copies'
arithmetic runs once over arrays of all of them: elementwise ufuncs give each element the bits they
give a lone float (checked at import), np.dot's fused multiply-add is emulated exactly, and lanes along
an axis get their coordinates and closest lanes from exact float formulas. The section's comment says
what is reordered and why that is safe. `fastsim.BATCH = False` turns the batched frames off.

5. Compiled frames: on a frame of any size on a network of known lanes (all four scenarios), the IDM
vehicles' whole act(), every vehicle's motion and closest lane, the collision filter, and the road
rules' predictions and pre-check run as numba kernels, vehicle by vehicle in the stock order: section
2's statements on the same doubles (numba without fastmath fuses and reorders nothing; its C-library
arcsin, arctan, tan, sin, cos and pow are checked against numpy's at import, and the kernels are off
where one differs). An act the kernel cannot take (the ego's, a lane's end) runs its copy in between.
The section's comment lists what they take and what they leave to section 4. `fastsim.KERNELS = False`
turns them off.

Assumptions (all hold in highway-env 1.12.1): Vehicle.act() changes no vehicle's position, speed,
heading or lane; lanes never move; a network's lanes change only through RoadNetwork.add_lane.
"""

from __future__ import annotations

import abc
import bisect
import hashlib
import inspect
import math
import operator
import textwrap
import warnings

import numpy as np
from highway_env import utils

try:
    import numba
except ImportError:  # pragma: no cover - in requirements.txt; without it section 5 is off
    numba = None
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle, RoadObject

__all__ = ["accelerate_road", "FastRoad", "FastRegulatedRoad", "FastRoadNetwork", "register_act",
           "methods_fingerprint", "follow_road", "steering_control", "clip"]

NEIGHBOUR_MARGIN = 1  # the `margin=1` of Road.neighbour_vehicles' on_lane test [m]
PI = np.pi  # a Python float: utils.wrap_to_pi's and the controllers' np.pi


def _slack(magnitude: float) -> float:
    """Extra room [m] for rounding: coordinates of size M carry errors of about 1e-16 * M, so this is
    more than a million times the error of any short float formula on them."""
    return 1e-6 + 1e-9 * magnitude


# --------------------------------------------------------------------------------------------------
# What fastsim knows: the stock functions it re-implements, checked before each use
# --------------------------------------------------------------------------------------------------

# Types whose arithmetic is IEEE double in numpy and in Python alike (ints convert exactly).
_NUMBER = frozenset({float, int, np.float64})
_FLOAT64 = np.dtype(np.float64)  # the dtype of positions (another instance, e.g. byte-swapped: stock code)

_LANE_METHODS = ("local_coordinates", "heading_at", "width_at", "on_lane", "is_reachable_from",
                 "after_end", "distance", "distance_with_heading", "local_angle")
STRAIGHT, SINE, CIRCULAR = 1, 2, 3  # lane kinds; 0: a lane this file does not know
_LANE_KINDS = {StraightLane: STRAIGHT, SineLane: SINE, CircularLane: CIRCULAR}

_VEHICLE_METHODS = ("act", "step", "clip_actions", "on_state_update", "follow_road", "change_lane_policy",
                    "steering_control", "speed_control", "acceleration", "desired_gap", "mobil",
                    "lane_distance_to", "velocity", "direction")
# Constants the copies read; class values are type-checked once per frame, instances must not override
# them (IDMVehicle.randomize_behavior sets DELTA per instance: checked per vehicle).
_IDM_CONSTANTS = ("ACC_MAX", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED",
                  "POLITENESS", "LANE_CHANGE_MIN_ACC_GAIN", "LANE_CHANGE_MAX_BRAKING_IMPOSED",
                  "LANE_CHANGE_DELAY")
_CONTROL_CONSTANTS = ("TAU_PURSUIT", "KP_LATERAL", "KP_HEADING", "MAX_STEERING_ANGLE", "LENGTH", "KP_A")
_OVERRIDABLE = frozenset(_VEHICLE_METHODS + _IDM_CONSTANTS + _CONTROL_CONSTANTS)


def _resolved(cls: type, names) -> tuple:
    return tuple(getattr(cls, name, None) for name in names)


# What each stock class resolves these names to, at import: a class (or a monkeypatched stock class)
# that resolves any of them differently does not get the copy that replaces them.
_STOCK = {cls: _resolved(cls, _VEHICLE_METHODS) for cls in (Vehicle, ControlledVehicle, MDPVehicle, IDMVehicle)}
_STOCK_VEHICLE_STEP, _STOCK_IDM_STEP = Vehicle.step, IDMVehicle.step
_STOCK_VEHICLE_ACT, _STOCK_CONTROLLED_ACT = Vehicle.act, ControlledVehicle.act
_STEP_METHODS = ("clip_actions", "on_state_update")
_STOCK_STEP = _resolved(Vehicle, _STEP_METHODS)
_KINEMATIC_METHODS = ("lane_distance_to", "direction")
_STOCK_KINEMATIC = _resolved(RoadObject, _KINEMATIC_METHODS)
_VELOCITIES = (RoadObject.__dict__["velocity"], Vehicle.__dict__["velocity"])
_LANE_METHOD_NAMES = frozenset(_LANE_METHODS)
_GET_LANE_METHODS = operator.attrgetter(*_LANE_METHODS)
_STOCK_LANES = {cls: _GET_LANE_METHODS(cls) for cls in _LANE_KINDS}
_ALL_LANE_TYPES = frozenset(_LANE_KINDS)
_GET_UTILS = operator.attrgetter("not_zero", "wrap_to_pi", "do_every")
_STOCK_UTILS = _GET_UTILS(utils)
_GET_ROAD = operator.attrgetter("act", "neighbour_vehicles")
_STOCK_ROAD = _GET_ROAD(Road)
_STOCK_ACCELERATION = IDMVehicle.acceleration
_STOCK_DESIRED_GAP = IDMVehicle.desired_gap
# highway-env's classes whose dictionaries fastsim knows: no data descriptors but the stock properties.
_TRUSTED_BASES = frozenset((RoadObject, Vehicle, ControlledVehicle, MDPVehicle, IDMVehicle, Obstacle, Landmark,
                            abc.ABC, object))

# Attribute protocol: a class whose instances behave like plain objects has object's entries here and
# none of _ABSENT.
_PROTOCOL = ("__getattribute__", "__setattr__", "__delattr__", "__eq__", "__hash__")
_STOCK_PROTOCOL = operator.attrgetter(*_PROTOCOL)(object)
_ABSENT = ("__getattr__", "__bool__", "__len__")

# Monkeypatch detection. Everything a _Kind depends on lives in the dictionaries of the classes of the
# MRO: the methods the copies replace, the protocol entries, the constants they read. A dictionary is
# taken as unchanged when its length and the values and types under those names are (an added entry
# changes the length, a replaced one the value: functions compare by identity). highway-env's classes
# are checked once per frame, against their methods at import; a class outside highway-env whenever its
# _Kind is looked up (once per frame).
_METHOD_NAMES = _VEHICLE_METHODS + _STEP_METHODS + _PROTOCOL + _ABSENT + ("__slots__", "polygon", "_is_colliding")
_RELEVANT = frozenset(_METHOD_NAMES + _IDM_CONSTANTS + _CONTROL_CONSTANTS)
_CONSTANT_NAMES = frozenset(_IDM_CONSTANTS + _CONTROL_CONSTANTS)
_WATCHED = (RoadObject, Vehicle, ControlledVehicle, MDPVehicle, IDMVehicle, Obstacle, Landmark)


class _ClassState:
    """What of a class's own dictionary the copies depend on, to notice a change cheaply."""

    __slots__ = ("cls", "length", "get", "values", "types")

    def __init__(self, cls: type) -> None:
        d = vars(cls)
        # Two dummy names make itemgetter return a tuple whatever the number of relevant names.
        self.cls, self.length = cls, len(d)
        self.get = operator.itemgetter("__module__", "__module__", *sorted(_RELEVANT.intersection(d)))
        self.values = self.get(d)
        has_constants = not _CONSTANT_NAMES.isdisjoint(d)
        self.types = tuple(map(type, self.values)) if has_constants else None

    def unchanged(self) -> bool:
        d = vars(self.cls)
        if len(d) != self.length:
            return False
        values = self.get(d)
        return values == self.values and (self.types is None or tuple(map(type, values)) == self.types)


def _methods_of(cls: type) -> tuple:
    d = vars(cls)
    return tuple(d.get(name) for name in _METHOD_NAMES)


_STOCK_METHODS = {cls: _methods_of(cls) for cls in _WATCHED}  # as imported
_STOCK_STATES = [_ClassState(cls) for cls in _WATCHED]


def _stock_classes_intact() -> bool:
    """highway-env's vehicle classes still have their methods of import time and number constants.
    A change of constants (the intersection sets IDMVehicle's) is accepted after a look; a replaced
    method is not."""
    for k, state in enumerate(_STOCK_STATES):
        if not state.unchanged():
            cls = state.cls
            if _methods_of(cls) != _STOCK_METHODS[cls] or not _numbers(cls, _CONSTANT_NAMES.intersection(vars(cls))):
                return False
            _STOCK_STATES[k] = _ClassState(cls)
            _KIND_CACHE.clear()
    return True

_KIND_CACHE: dict = {}  # class -> (_Kind, states of its classes outside highway-env)


def _stock_intact() -> bool:
    """Whether everything the copies rely on in highway-env's vehicle classes, utils and Road is as
    imported."""
    return _GET_UTILS(utils) == _STOCK_UTILS and _GET_ROAD(Road) == _STOCK_ROAD and _stock_classes_intact()


def _known_lane_types() -> frozenset:
    """The stock lane classes whose methods are still those of import time."""
    known = [cls for cls, methods in _STOCK_LANES.items() if _GET_LANE_METHODS(cls) == methods]
    return _ALL_LANE_TYPES if len(known) == len(_ALL_LANE_TYPES) else frozenset(known)


def _plain(cls: type) -> bool:
    """Attribute access, truth value, equality and hashing are object's, and no class in cls's MRO outside
    highway-env's known ones defines a data descriptor (property, slot) that could hide an attribute."""
    if operator.attrgetter(*_PROTOCOL)(cls) != _STOCK_PROTOCOL or any(hasattr(cls, name) for name in _ABSENT):
        return False
    for c in cls.__mro__:
        if c in _TRUSTED_BASES:
            continue
        for name, value in vars(c).items():
            if name in ("__dict__", "__weakref__"):
                continue
            kind = type(value)
            if hasattr(kind, "__set__") or hasattr(kind, "__delete__"):
                return False
    return True


def _numbers(owner, names) -> bool:
    return all(type(getattr(owner, name, None)) in _NUMBER for name in names)


class _Kind:
    """What the copies may do for one vehicle class.
    act: the copy of its act(), or None; step: 0 (stock), 1 (Vehicle.step), 2 (IDMVehicle.step);
    kinematic: its lane_distance_to, velocity and direction are the stock ones."""

    __slots__ = ("act", "step", "kinematic", "polygon")

    def __init__(self, cls: type) -> None:
        self.act, self.step, self.kinematic, self.polygon = None, 0, False, False
        if not (isinstance(cls, type) and issubclass(cls, RoadObject) and _plain(cls)):
            return
        self.kinematic = (_resolved(cls, _KINEMATIC_METHODS) == _STOCK_KINEMATIC
                          and getattr(cls, "velocity") in _VELOCITIES)
        # Its polygon() and velocity are what RoadObject._is_colliding reads of it.
        self.polygon = self.kinematic and cls.polygon is _STOCK_POLYGON and _numbers(cls, ("LENGTH", "WIDTH"))
        if not issubclass(cls, Vehicle):
            return
        if _resolved(cls, _STEP_METHODS) == _STOCK_STEP and _numbers(cls, ("LENGTH",)):
            if cls.step is _STOCK_VEHICLE_STEP:
                self.step = 1
            elif cls.step is _STOCK_IDM_STEP:
                # IDMVehicle.step calls super().step: nothing between it and Vehicle may override step,
                # and Vehicle.step must still be the stock one.
                mro = cls.__mro__
                between = mro[mro.index(IDMVehicle) + 1: mro.index(Vehicle)]
                if not any("step" in vars(c) for c in between) and Vehicle.step is _STOCK_VEHICLE_STEP:
                    self.step = 2
        # The acting copies: for IDMVehicle, ControlledVehicle, MDPVehicle, and for their subclasses that
        # only add classes in front of the stock MRO (so every super() in the stock methods goes where
        # it goes for the stock class) and override none of the replaced methods (envs.py's
        # IntersectionIDMVehicle, which only carries its own constants).
        base = _stock_base(cls)
        stock = _STOCK.get(base)
        registered = _REGISTERED_ACTS.get(cls)
        if registered is not None and stock is not None:
            # A registered class: its own methods must be those it registered with, the rest stock.
            copy, own = registered
            stock = tuple(own.get(name, method) for name, method in zip(_VEHICLE_METHODS, stock))
        if (not self.kinematic or stock is None or _resolved(cls, _VEHICLE_METHODS) != stock
                or cls.__mro__[-len(base.__mro__):] != base.__mro__
                or not _numbers(cls, _CONTROL_CONSTANTS) or Vehicle.act is not _STOCK_VEHICLE_ACT):
            return
        # (MDPVehicle.act calls ControlledVehicle.act, which calls Vehicle.act: those must be stock too.)
        if registered is not None:
            if base is MDPVehicle and ControlledVehicle.act is _STOCK_CONTROLLED_ACT:
                self.act = copy
        elif base is IDMVehicle and _numbers(cls, _IDM_CONSTANTS):
            self.act = _idm_act
        elif (base is MDPVehicle or base is ControlledVehicle) and ControlledVehicle.act is _STOCK_CONTROLLED_ACT:
            self.act = _controlled_act


# class -> (its copy of act(), {method name: the class's own function at registration})
_REGISTERED_ACTS: dict = {}


def methods_fingerprint(cls: type, names: tuple[str, ...]) -> str:
    """sha256 of the source text of cls's own methods `names` (dedented, so moving them keeps it): what
    a copy of them was verified against. Any edit inside them, a comment included, changes it."""
    digest = hashlib.sha256()
    for name in names:
        digest.update(name.encode() + b"\0" + textwrap.dedent(inspect.getsource(vars(cls)[name])).encode() + b"\0")
    return digest.hexdigest()


def register_act(cls: type, copy, replaces: tuple[str, ...], verified: str) -> bool:
    """Let FastRoad.act() run copy(vehicle, frame) instead of vehicle.act() for the vehicles of exactly
    this class, an MDPVehicle subclass outside highway-env whose `replaces` methods (its act among them)
    are its own variants of the stock ones. The copy must give what cls.act() with no action gives, bit
    for bit, and may use this file's copies (follow_road, steering_control, clip, frame.kin/coords).

    verified: methods_fingerprint(cls, replaces) of the code the copy was checked against. Where the
    methods' source no longer has it (someone edited them), the copy is not registered, a warning says
    so, and the class's own methods run on every frame; returns whether it was registered. The rules of
    section 3 still hold: every other method resolves to the stock one, and the copy runs only while the
    class's methods are those of registration (a change at run time gets the stock path)."""
    if not (isinstance(cls, type) and issubclass(cls, MDPVehicle)) or "act" not in replaces:
        raise ValueError(f"register_act: {cls!r} must be an MDPVehicle subclass that replaces act")
    unknown = sorted(set(replaces) - set(_VEHICLE_METHODS))
    if unknown:
        raise ValueError(f"register_act: cannot replace {unknown}; replaceable: {list(_VEHICLE_METHODS)}")
    inherited = sorted(name for name in replaces if name not in vars(cls))
    if inherited:
        raise ValueError(f"register_act: {cls.__name__} does not define {inherited} itself")
    _KIND_CACHE.pop(cls, None)
    if methods_fingerprint(cls, replaces) != verified:
        _REGISTERED_ACTS.pop(cls, None)
        warnings.warn(f"fastsim: {cls.__name__}'s {', '.join(replaces)} are not the code its copy was verified "
                      f"against, so they run as written on every frame (the copy is off)", stacklevel=2)
        return False
    _REGISTERED_ACTS[cls] = (copy, {name: vars(cls)[name] for name in replaces})
    return True


def _stock_base(cls: type):
    """The first of the stock classes with an acting copy in cls's MRO, or None."""
    for c in cls.__mro__:
        if c in _STOCK:
            return c
    return None


def _kind_of(cls: type) -> _Kind:
    """cls's _Kind, worked out again when one of its classes outside highway-env changed."""
    cached = _KIND_CACHE.get(cls)
    if cached is not None and all(state.unchanged() for state in cached[1]):
        return cached[0]
    kind = _Kind(cls)
    if isinstance(cls, type):
        if len(_KIND_CACHE) > 1000:
            _KIND_CACHE.clear()
        states = tuple(_ClassState(c) for c in cls.__mro__ if c not in _TRUSTED_BASES)
        _KIND_CACHE[cls] = (kind, states)
    return kind


_NO_KIND = _Kind(object)  # the stock code for everything


class _Checks:
    """The checks one simulation frame shares: made by Road.act(), reused by the Road.step() after it."""

    __slots__ = ("intact", "lane_types", "kinds")

    def __init__(self) -> None:
        self.intact = _stock_intact()
        self.lane_types = _known_lane_types() if self.intact else frozenset()
        self.kinds: dict = {}  # class -> _Kind, this frame

    def kind(self, cls: type) -> _Kind:
        kind = self.kinds.get(cls)
        if kind is None:
            kind = self.kinds[cls] = _kind_of(cls) if self.intact else _NO_KIND
        return kind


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


_SORTED_LANE = 8  # lanes with this many vehicles are searched by bisection (highway-v0: about 12)
_UNSORTED = object()  # _sorted_search's answer where the loop must decide
_MEMO_LIMIT = 100_000  # entries; the memo is emptied at every Road.step anyway


# --------------------------------------------------------------------------------------------------
# Neighbours, and the frame every vehicle of one Road.act() shares
# --------------------------------------------------------------------------------------------------


def _lane_box(lane) -> tuple[np.ndarray, np.ndarray] | None:
    """An axis-aligned box holding every point where `lane.on_lane(p, margin=NEIGHBOUR_MARGIN)` can be
    True, or None for lane types whose geometry this file does not know."""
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


class _Frame:
    """What every vehicle of one `Road.act()` (or `Road.step()`) shares: the stock-code check, the
    candidates and their positions, per lane the (vehicle, longitudinal coordinate) of those on it in the
    original iteration order, per class what the copies may do, per vehicle its kinematics."""

    def __init__(self, road: FastRoad, checks: _Checks, snapshot: bool = True) -> None:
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
        self.kins: dict = {}  # id(vehicle) -> _Kinematics, or False: stock code for it
        self.free: dict = {}  # (id(idm vehicle), id(ego)) -> (target speed, lane, IDM free-road term)
        self.controlled: dict = {}  # class -> isinstance(an instance, ControlledVehicle)
        self.pairs: dict = {}  # (class, id(ego), id(front)) -> IDM interaction term
        self.xy: dict = {}  # id(candidate) -> (x, y), from the snapshot
        self.fast_neighbours = (self.intact and type(road).neighbour_vehicles is FastRoad.neighbour_vehicles
                                and not road.neighbour_vehicles_connected_lanes)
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
        """v's _Kinematics, or False where the copies must leave v to the stock code."""
        k = self.kins.get(id(v))
        if k is None:
            k = False
            if id(v) in self.xy and self.kind(type(v)).kinematic and "lane_distance_to" not in vars(v):
                speed, heading = v.speed, v.heading
                if type(speed) in _NUMBER and type(heading) in _NUMBER:
                    k = _Kinematics(float(speed), float(heading))
            self.kins[id(v)] = k
        return k

    # -- lane coordinates ------------------------------------------------------------------------
    def coords(self, lane, v):
        """lane.local_coordinates(v.position), memoised for the lanes this file knows."""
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
        act = self.kind(type(v)).act
        if act is None or v.road is not self.road or not _OVERRIDABLE.isdisjoint(vars(v)):
            return None
        if not self.kin(v) or type(v.target_speed) not in _NUMBER:
            return None
        if act is _idm_act and (type(v.DELTA) not in _NUMBER or type(v.timer) not in _NUMBER):
            return None
        return act

    def step_of(self, v, dt) -> int:
        """0: stock v.step(dt); 1: the copy of Vehicle.step; 2: of IDMVehicle.step."""
        how = self.kind(type(v)).step
        if not how or not _OVERRIDABLE.isdisjoint(vars(v)):
            return 0
        position = v.position
        if type(position) is not np.ndarray or position.dtype is not _FLOAT64 or position.shape != (2,):
            return 0
        if type(v.speed) not in _NUMBER or type(v.heading) not in _NUMBER or type(dt) not in _NUMBER:
            return 0
        if how == 2 and type(v.timer) not in _NUMBER:
            return 0
        return how


# --------------------------------------------------------------------------------------------------
# Vehicles: copies of highway-env's controllers and kinematics (vehicle/behavior.py, controller.py,
# kinematics.py), statement by statement; each cites the stock code it replaces.
# --------------------------------------------------------------------------------------------------


def follow_road(self, frame: _Frame):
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


def steering_control(self, frame: _Frame, k: _Kinematics, target_lane_index, known=None,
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


def _desired_gap(self, frame: _Frame, ego, k: _Kinematics, front, kf: _Kinematics) -> float:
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


def _acceleration(self, frame: _Frame, ego, front, gap=None):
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


def _mobil(self, frame: _Frame, k: _Kinematics, lane_index) -> bool:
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


def _change_lane_policy(self, frame: _Frame, k: _Kinematics) -> None:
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


def _idm_act(self, frame: _Frame) -> None:
    """IDMVehicle.act(): MOBIL lane changes, steering, IDM acceleration; then Vehicle.act(action)."""
    if self.crashed:
        return
    known = _idm_lateral(self, frame)
    _idm_control(self, frame, known)


def _idm_lateral(self, frame: _Frame):
    """The lateral half of IDMVehicle.act: follow the road, then MOBIL. Returns follow_road's result."""
    known = follow_road(self, frame)
    if self.enable_lane_change:
        _change_lane_policy(self, frame, frame.kin(self))
    return known


def _idm_control(self, frame: _Frame, known) -> None:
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


def _controlled_act(self, frame: _Frame) -> None:
    """MDPVehicle.act() / ControlledVehicle.act() with no action: follow the road, then both controllers."""
    k = frame.kin(self)
    known = follow_road(self, frame)
    action = {
        "steering": steering_control(self, frame, k, self.target_lane_index, known),
        "acceleration": self.speed_control(self.target_speed),  # the stock method
    }
    action["steering"] = np.float64(clip(action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
    self.action = action  # Vehicle.act(self, action)


def _vehicle_step(self, dt, frame: _Frame, timer: bool, closest: bool) -> None:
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


# --------------------------------------------------------------------------------------------------
# Batched frames: the same arithmetic on numpy arrays over the vehicles of a frame
# --------------------------------------------------------------------------------------------------
# The copies above spend most of a highway-v0 frame (50 vehicles) on per-vehicle numpy scalar calls
# (np.arcsin, np.tan, np.arctan, np.power, np.sin, np.cos, np.dot: a few µs each on one float) and on
# per-vehicle lookups. Four changes, each exact:
#
# 1. Ufuncs over arrays. An elementwise ufunc computes each element of an array as it computes a lone
#    float (the same loop), so the steering, IDM and bicycle-model arithmetic runs once per frame over
#    all vehicles. _array_ufuncs_exact() checks this at import; where it fails, nothing is batched.
#    What may be reordered: in Road.act() a vehicle's steering and acceleration read its own target lane
#    and every vehicle's position, speed, heading and lane, which no act changes; what an act does
#    change (its own target lane, by follow_road and MOBIL, and the road's random generator) stays a
#    loop in the stock order. So when every vehicle of the frame runs a copy, the lateral decisions run
#    vehicle by vehicle, then the steering and acceleration of all IDM vehicles at once. In Road.step()
#    a vehicle's motion reads only its own state: the bicycle model runs for all at once, then each
#    vehicle in turn stores its new state and finds its lane.
# 2. np.dot of desired_gap's 2-vectors. OpenBLAS fuses its multiply-add; _fma emulates one rounding
#    exactly (Boldo and Melquiond's algorithm), and _np_dot_rule() checks at import which formula
#    gives np.dot's bits here. Where none does, nothing is batched.
# 3. Lanes along an axis (every lane of highway-v0 and highway-fast). With direction components -1, 0
#    or 1 the products of local_coordinates are exact, so its np.dot is float arithmetic, and the
#    closest lane of all vehicles after a move is one (vehicles, lanes) array of distances.
# 4. A lane with many vehicles is searched for front and rear by bisection (_Frame._sorted_search).
#
# Rows whose numbers are not all finite go to the per-vehicle copies (a NaN's bits are not worth
# reasoning about), as do vehicles whose clip bounds are not positive (the sign of a zero result is
# numpy's choice) or whose numbers the copies would leave to the stock code. Below BATCH_MIN_VEHICLES a
# frame's fixed numpy cost exceeds what it saves (the roundabout, the intersection): the copies run.

BATCH = True  # False: no batched frames, every vehicle runs the per-vehicle copies (the tests compare both);
# 3's coordinates on floats and 4's bisection serve the copies too (they are exact either way)


def _array_ufuncs_exact() -> bool:
    """Whether the ufuncs the batch uses give, over an array, the bits they give on each float alone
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
    return np.clip(x, -0.5, 0.5).tobytes() == np.array([clip(v, -0.5, 0.5) for v in x.tolist()]).tobytes()


_ARRAYS_EXACT = _array_ufuncs_exact()
BATCH_MIN_VEHICLES = 16  # fewer vehicles: the copies (measured in docs/fastsim.md, "Batched frames")
_EPS = 1e-2  # utils.not_zero's eps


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
        # (A lane this file does not know goes to the copies first: its methods then run once, there.)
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
        _idm_control(v, frame, known)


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


# --------------------------------------------------------------------------------------------------
# 5. Compiled frames: the IDM vehicles' act(), the motion and the collision filter as numba kernels
# --------------------------------------------------------------------------------------------------
# After section 4 a highway-v0 frame is still per-vehicle Python: MOBIL's lane decisions, the neighbour
# searches, gathering the batch, storing the motion, the collision filter; and the roundabout's and the
# intersection's frames are too small for section 4 at all. Where every lane of the network is a known
# one (_motion_lanes: straight, sine, circular, on any road segments) and nothing odd is on the road, the
# kernels take a frame of any size:
# * Road.act(): the IDM vehicles' whole act(), vehicle by vehicle in the stock order, on arrays gathered
#   once (_k_idm_acts). It stops where a vehicle's act is not its to run: another class's copy (the
#   ego's), a target lane past its end (follow_road's next_lane walks the graph and may draw a random
#   road), MOBIL on a route that names its lane; that vehicle's copy runs in Python, and the kernel goes
#   on from the next one, reading the target lane the copy chose (_compiled_acts).
# * Road.step(): the motion and closest lanes (_k_motion), and _collisions' filter (_k_collision_pairs).
# * RegulatedRoad.enforce_road_rules(): the vehicles' predictions along their routes (_k_predictions)
#   and the spherical pre-check of every pair (_k_apart).
# The kernels are section 2's copies and _collisions' filter, statement for statement, on the same doubles
# (the comments name the code each block follows). What makes that exact:
# * numba compiles without fastmath: + - * / and comparisons are the IEEE operations Python does, none
#   fused or reordered, and float % is Python's.
# * arcsin, arctan, tan, sin, cos and pow come from the C library in compiled code, where numpy may use
#   its own SIMD versions; np.power(x, 2) is x * x in numpy. _kernels_exact() checks all of it at import
#   on sampled doubles, and the compiled frames are off where any differs (the Intel VM of
#   bench/results/exactness_probe.json: libm's tan, arcsin, arctan and pow differ from numpy's there).
# * desired_gap's np.dot must be the unfused rule (_DOT_RULE): no fused multiply-add to emulate.
# * a StraightLane's two np.dot are then the unfused rule for any direction, and CircularLane's norm
#   is sqrt of that rule (_NORM_IS_SQRT_DOT): _k_lane_coords, _k_lane_heading and _k_lane_position
#   compute every known lane's methods.
# Anything a kernel cannot take (a number that is not finite, an impact to apply) returns "no" before
# anything is stored, and the frame runs section 4's path (or the copies) instead.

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
    if numba is None or _DOT_RULE != "unfused" or not _ARRAYS_EXACT:
        return False
    rng = np.random.default_rng(2025)
    x = np.concatenate([rng.uniform(-1, 1, 2000), rng.normal(0, 3, 2000), rng.uniform(-40, 40, 2000),
                        [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, PI / 4, -PI / 4]])
    exponent = np.concatenate([np.full(3000, 4.0), rng.uniform(3.5, 4.5, x.size - 3000)])
    try:
        out = _k_functions(x, exponent)
    except Exception:  # pragma: no cover - a numba that cannot compile here: the frames of section 4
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
    """Whether Road.act() may compile this frame's IDM vehicles' acts (section 5), whatever their number."""
    return BATCH and KERNELS and _KERNELS_EXACT and len(vehicles) >= 1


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
        if act is _idm_act and type(v.enable_lane_change) is bool and plain_route:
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
    """Whether Road.step() may compile this frame's motion and collision filter (section 5), whatever
    the number of vehicles: with the roundabout's 5 and the intersection's 8 a step costs 1.2x less CPU
    than on the copies (bench/results/kernels_small_frames.json)."""
    return BATCH and KERNELS and _KERNELS_EXACT and _ARRAYS_EXACT and len(vehicles) >= 1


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
        steering, acceleration = _clipped_action(v)  # stored below, in the stock order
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


# --------------------------------------------------------------------------------------------------
# Collisions, and the road that runs the copies
# --------------------------------------------------------------------------------------------------


def _stock_collisions(obj) -> bool:
    """Whether `obj.handle_collisions` is highway-env's, whose early exit the prefilter reproduces."""
    kind = type(obj)
    return (kind.handle_collisions is RoadObject.handle_collisions
            and kind._is_colliding is RoadObject._is_colliding)


_STOCK_POLYGON = RoadObject.polygon
_COLLISION_METHODS = frozenset(("polygon", "_is_colliding", "handle_collisions"))
_STOCK_IS_COLLIDING = RoadObject._is_colliding
_STOCK_POLYGONS_INTERSECTING = utils.are_polygons_intersecting


def _polygon_facts(everything: list, dt: float, checks: _Checks | None):
    """Per object, what are_polygons_intersecting reads of it as floats: (x, y, cos, sin, half length,
    half width, displacement x, y = velocity * dt), or None where its polygon or velocity is not the
    stock one (or its numbers are odd); None for all when the stock collision functions were replaced."""
    if (checks is None or RoadObject._is_colliding is not _STOCK_IS_COLLIDING
            or utils.are_polygons_intersecting is not _STOCK_POLYGONS_INTERSECTING or type(dt) not in _NUMBER):
        return None
    facts = []
    for o in everything:
        fact = None
        position, heading, speed = o.position, o.heading, o.speed
        if (checks.kind(type(o)).polygon and _COLLISION_METHODS.isdisjoint(vars(o)) and type(position) is np.ndarray
                and position.shape == (2,) and type(heading) in _NUMBER and type(speed) in _NUMBER
                and o.LENGTH > 0 and o.WIDTH > 0):
            c, s = math.cos(heading), math.sin(heading)
            x, y = position.tolist()
            fact = (x, y, c, s, o.LENGTH / 2, o.WIDTH / 2, speed * c * dt, speed * s * dt)
        facts.append(fact)
    return facts


def _polygons_apart(a, b) -> bool:
    """Whether utils.are_polygons_intersecting(a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt)
    provably returns (False, False, None), so that handle_collisions does nothing.

    Stock: for each edge normal n of both rectangles it projects both and sets intersecting = False if
    the intervals are apart, and will_intersect = False if they are apart once a's interval is extended
    by n . (displacement_a - displacement_b); both flags only ever go from True to False. So one normal
    on which both gaps exceed the slack settles it. The normals are the rectangles' axes; a rectangle's
    projection is centre . n +- (half length |axis . n| + half width |normal . n|). On floats (math.cos):
    this is only a filter."""
    if a is None or b is None:
        return False
    return _k_polygons_apart(*a, *b)  # the arithmetic (section 5; compiled where numba is installed)


_PYTHON_PAIRS = 80  # up to about this many pairs the pre-check runs pair by pair, above it as one matrix


def _collisions(vehicles: list, everything: list, dt: float, checks: _Checks | None = None) -> None:
    """The pair loop of Road.step: vehicles[i].handle_collisions(everything[j], dt) for j > i, in that
    order, skipping the calls that provably return at once with no side effects (RoadObject's own
    handle_collisions and _is_colliding, objects.py):
      `not (self.check_collisions or other.check_collisions)` or `not (self.collidable and other.collidable)`;
      the spherical pre-check: |p_j - p_i| > (diagonal_i + diagonal_j) / 2 + speed_i * dt (by more than _slack).
    A vehicle with other collision code gets all its calls. With checks (the stock functions intact),
    a pair that passes the spherical pre-check is still dropped when _polygons_apart proves that
    are_polygons_intersecting would find neither contact nor contact within dt."""
    n, m = len(vehicles), len(everything)
    stock = [_stock_collisions(v) for v in vehicles]
    collidable = [bool(o.collidable) for o in everything]
    checking = [bool(o.check_collisions) for o in everything]
    active = [j for j in range(m) if checking[j] and collidable[j]]
    rows_scanned = n if len(active) == m else sum(not s or (c and k) for s, c, k in zip(stock, checking, collidable))
    if len(active) < m and rows_scanned * m + len(active) <= 4 * _PYTHON_PAIRS:
        # Few vehicles check collisions (highway-fast: the ego only): list the pairs that can matter.
        pairs = []
        for i in range(n):
            if not stock[i]:
                pairs += [(i, j, False) for j in range(i + 1, m)]
            elif not collidable[i]:
                continue
            elif checking[i]:
                pairs += [(i, j, True) for j in range(i + 1, m) if collidable[j]]
            else:
                pairs += [(i, j, True) for j in active if j > i]
    elif n * (m - (n + 1) / 2) <= _PYTHON_PAIRS:
        pairs = [(i, j, stock[i]) for i in range(n) for j in range(i + 1, m)]
    else:
        pairs = None
    if pairs is not None:
        if not pairs:
            return
        points = np.array([o.position for o in everything], dtype=float).reshape(-1, 2).tolist()
        halves = [float(o.diagonal) / 2 for o in everything]
        moves = [float(v.speed) * dt for v in vehicles]
        # One slack for the frame, from the largest coordinate and reach (as the matrix version). A NaN
        # makes it infinite: every pair is checked (max() skips a NaN unless it comes first).
        size = max(max(map(abs, p)) for p in points) + 2 * max(halves) + max(map(abs, moves))
        slack = _slack(size) if size < math.inf else math.inf
        sat = None
        for i, j, test in pairs:
            if test:
                (xi, yi), (xj, yj) = points[i], points[j]
                if math.hypot(xj - xi, yj - yi) > halves[i] + halves[j] + moves[i] + slack:
                    continue  # provably apart ("not provably apart" keeps NaN)
                if sat is None:
                    sat = _polygon_facts(everything, dt, checks) or ()
                if sat and _polygons_apart(sat[i], sat[j]):
                    continue
            vehicles[i].handle_collisions(everything[j], dt)
        return
    positions = np.array([o.position for o in everything], dtype=float).reshape(-1, 2)
    diagonals = np.array([o.diagonal for o in everything], dtype=float)
    speeds = np.array([v.speed for v in vehicles], dtype=float)
    x, y = positions[:, 0], positions[:, 1]
    dx, dy = x[None, :] - x[:n, None], y[None, :] - y[:n, None]
    distances = np.sqrt(dx * dx + dy * dy)  # (a filter: any rounding is covered by the slack)
    # _is_colliding's spherical pre-check, for vehicle i (rows) against object j (columns).
    reach = (diagonals[:n, None] + diagonals[None, :]) / 2 + speeds[:, None] * dt
    slack = _slack(float(np.max(np.abs(positions))) + float(np.max(np.abs(reach))))
    maybe = ~(distances > reach + slack)  # "not provably apart": NaN stays a candidate
    if len(active) < m:
        checks, coll = np.array(checking), np.array(collidable)
        maybe &= (checks[:n, None] | checks[None, :]) & coll[:n, None] & coll[None, :]
    for i in range(n):
        if not stock[i]:
            maybe[i] = True  # unknown collision code: check all its pairs, as the stock loop does
    # Columns j > i only: the other vehicles after i, then all objects. np.nonzero walks the
    # matrix row by row, so pairs come in the stock order.
    sat = None
    for i, j in zip(*np.nonzero(np.triu(maybe, k=1))):
        if stock[i]:
            if sat is None:
                sat = _polygon_facts(everything, dt, checks) or ()
            if sat and _polygons_apart(sat[i], sat[j]):
                continue
        vehicles[i].handle_collisions(everything[j], dt)


class FastRoad(Road):
    """highway-env's Road with its neighbour and collision scans narrowed to what can matter, and the
    vehicles it knows driven by fastsim's copies of their code."""

    _fastsim_frame: _Frame | None = None  # set only while act() runs

    def act(self) -> None:
        checks = _Checks()
        frame = self._fastsim_frame = _Frame(self, checks)  # built now: nothing moves until step()
        try:
            if not frame.intact:
                super().act()  # something fastsim relies on was replaced: the stock loop
                return
            compilable, batchable = _acts_compilable(self.vehicles), _acts_batchable(self.vehicles)
            acts = [frame.act_of(vehicle) for vehicle in self.vehicles] if compilable or batchable else ()
            if acts and None not in acts and compilable and _compiled_acts(self, frame, acts):
                pass  # the IDM vehicles' acts compiled (see "Compiled frames")
            elif acts and None not in acts and batchable:
                # Every vehicle runs a copy: the lateral decisions in order, then the IDM vehicles'
                # steering and acceleration in one batch (see "Batched frames").
                lateral_done = []
                for vehicle, act in zip(self.vehicles, acts):
                    if act is not _idm_act:
                        act(vehicle, frame)
                    elif not vehicle.crashed:  # _idm_act's lateral half now, its control in the batch
                        lateral_done.append((vehicle, _idm_lateral(vehicle, frame)))
                _batched_idm_acts(lateral_done, frame)
            else:
                # Road.act: every vehicle decides, in order (act_of again for each: a stock act() may
                # change what the next vehicle's check finds).
                for vehicle in self.vehicles:
                    act = frame.act_of(vehicle)
                    if act is None:
                        vehicle.act()
                    else:
                        act(vehicle, frame)
        finally:
            self._fastsim_frame = None  # queries outside act() get the stock scan
        self._fastsim_checks = checks  # for the step() of this frame

    def neighbour_vehicles(self, vehicle, lane_index=None):
        frame = self._fastsim_frame
        if frame is None or not frame.fast_neighbours:
            return super().neighbour_vehicles(vehicle, lane_index)
        return frame.neighbours(vehicle, lane_index)

    def step(self, dt: float) -> None:
        # Road.step: move every vehicle, then check every pair (i, j > i), then every vehicle
        # against every object, in that order.
        network = self.network
        if isinstance(network, FastRoadNetwork):
            _memo_of(network).clear()  # the positions are about to change; step() fills it again
        checks = self.__dict__.pop("_fastsim_checks", None) or _Checks()
        frame = _Frame(self, checks, snapshot=False)
        closest = frame.fast_closest
        batchable = frame.intact and _steps_batchable(self.vehicles)
        compilable = frame.intact and _steps_compilable(self.vehicles)
        hows = [frame.step_of(vehicle, dt) for vehicle in self.vehicles] if batchable or compilable else ()
        states = _compiled_steps(self, hows, dt, frame) if hows and 0 not in hows else None
        moved = states is not None or (bool(hows) and 0 not in hows and batchable
                                       and _batched_steps(self.vehicles, hows, dt, frame, closest))
        if not moved:
            self._step_one_by_one(dt, frame, closest)
        vehicles, everything = self.vehicles, self.vehicles + self.objects
        if vehicles and len(everything) >= 2 and not (compilable and _compiled_collisions(self, dt, checks, states)):
            _collisions(vehicles, everything, dt, checks if frame.intact else None)

    def _step_one_by_one(self, dt: float, frame: _Frame, closest: bool) -> None:
        for vehicle in self.vehicles:
            how = frame.step_of(vehicle, dt) if frame.intact else 0
            if how:
                _vehicle_step(vehicle, dt, frame, how == 2, closest)
            else:
                vehicle.step(dt)

    def __getstate__(self):
        # Caches are rebuilt on demand; a pickle (train.py's checkpoints) need not carry them.
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_fastsim_")}


# --------------------------------------------------------------------------------------------------
# Closest lane
# --------------------------------------------------------------------------------------------------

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

    def _closest_lane_index(self, position, heading, frame: _Frame | None):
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


# --------------------------------------------------------------------------------------------------
# Road rules (intersection)
# --------------------------------------------------------------------------------------------------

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


class FastRegulatedRoad(RegulatedRoad, FastRoad):
    """RegulatedRoad (intersection). Its step() applies the road rules, then calls FastRoad.step."""

    _fastsim_predictions: dict | None = None  # set only while enforce_road_rules() runs
    _fastsim_apart: tuple | None = None  # (id(vehicle) -> row, matrix), built by the first pair's query
    _fastsim_lane_types: frozenset | None = None  # the lane types _predict_constant_speed may copy

    def enforce_road_rules(self) -> None:
        # The rules change target speeds and colours only, never what a prediction reads (position,
        # speed, heading, lane, route, steering), so one prediction per vehicle serves every pair.
        self._fastsim_predictions = {}
        self._fastsim_lane_types = _known_lane_types() if _stock_intact() else frozenset()
        try:
            super().enforce_road_rules()
        finally:
            self._fastsim_predictions = self._fastsim_apart = self._fastsim_lane_types = None

    def _prediction(self, vehicle, horizon, step):
        """vehicle.predict_trajectory_constant_speed(times), and its positions as an array."""
        cache, key = self._fastsim_predictions, (vehicle, horizon, step)
        if cache is None or type(vehicle).predict_trajectory_constant_speed not in _PURE_PREDICTIONS:
            cache = {}  # outside enforce_road_rules, or a prediction this file does not know
        if key not in cache:
            times = np.arange(step, horizon, step)
            prediction = _predict_constant_speed(vehicle, times, self._fastsim_lane_types)
            if prediction is None:
                prediction = vehicle.predict_trajectory_constant_speed(times)
            positions, headings = prediction
            cache[key] = positions, headings, np.array(positions, dtype=float).reshape(-1, 2)
        return cache[key]

    def _compiled_predictions(self, horizon, step) -> None:
        """Put every vehicle's prediction that _predict_constant_speed would copy in the cache, by one
        call of _k_predictions on the network's lanes where it takes them (the rest: _prediction)."""
        network, lane_types, cache = self.network, self._fastsim_lane_types, self._fastsim_predictions
        if (not (KERNELS and _KERNELS_EXACT) or not lane_types or cache is None
                or not isinstance(network, FastRoadNetwork)
                or type(network).position_heading_along_route is not _STOCK_ALONG_ROUTE
                or type(network).get_lane is not _STOCK_GET_LANE):
            return
        lanes = _motion_lanes(network, lane_types)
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
        done, positions, headings = _k_predictions(lane_table, np.array(rows, dtype=float), table,
                                                   np.array([len(heads) for heads in routes], dtype=np.int64),
                                                   np.arange(step, horizon, step))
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
            elif KERNELS and _KERNELS_EXACT:
                self._fastsim_apart = (rows, *_k_apart(np.stack(arrays), np.array(lengths)))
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


# --------------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------------

_FAST_CLASSES: dict[type, type] = {Road: FastRoad, RegulatedRoad: FastRegulatedRoad,
                                   RoadNetwork: FastRoadNetwork}


def _fast_class(base: type, fast_base: type) -> type:
    """The accelerated subclass of `base`. For a class this file does not name, base's own overrides
    come first in the MRO and `fast_base` fills in the rest."""
    if base not in _FAST_CLASSES:
        _FAST_CLASSES[base] = type("Fast" + base.__name__, (base, fast_base), {})
    return _FAST_CLASSES[base]


def accelerate_road(road) -> None:
    """Swap `road.__class__` (and its network's) to accelerated subclasses of their types. Idempotent.
    Trajectories, rewards and observations stay bit-for-bit those of stock highway-env."""
    if not isinstance(road, Road):
        raise TypeError(f"accelerate_road needs a highway-env Road, got {type(road).__name__}")
    if not isinstance(road, FastRoad):
        fast_base = FastRegulatedRoad if isinstance(road, RegulatedRoad) else FastRoad
        road.__class__ = _fast_class(type(road), fast_base)
    network = road.network
    if isinstance(network, RoadNetwork) and not isinstance(network, FastRoadNetwork):
        network.__class__ = _fast_class(type(network), FastRoadNetwork)
