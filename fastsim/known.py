"""Which classes the copies may drive: highway-env's functions as imported, and the checks that they
still are.

A copy (copies.py) runs only for a vehicle whose class resolves every method the copy replaces to
highway-env's own function (a subclass may only add classes in front of the stock MRO, as envs.py's
IntersectionIDMVehicle, which only carries constants), whose class and instance override none of them
nor the constants the copy reads from the class, whose numbers have the types of lanes._NUMBER, and (for
Vehicle.step) whose position is a float64 array of shape (2,). A class outside highway-env must not
customise attribute access, truth value, equality or hashing, nor define data descriptors (examined once
per class). Every frame first checks that highway-env's classes, utils and Road still hold the functions
of import time, and each class outside highway-env that its methods and constants are unchanged, so a
monkeypatched method gets the stock path from the next frame on. (The frames of one policy step share
these checks, made at its first frame, while only code fastsim drives runs between them: steps.py.)
Anything else, and any lane, road or network class fastsim does not know, gets highway-env's own code.

A class outside highway-env with its own variant of the controllers (envs.py's NineActionVehicle) may
register an exact copy of its act() built from copies.py's copies (register_act). The copy runs only
while the class's methods are the code it was verified against (methods_fingerprint); the same checks
hold for it.
"""

from __future__ import annotations

import abc
import hashlib
import inspect
import operator
import textwrap
import warnings

from highway_env import utils
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle, RoadObject

from . import copies
from .lanes import _NUMBER, _known_lane_types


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


_GET_UTILS = operator.attrgetter("not_zero", "wrap_to_pi", "do_every")
_STOCK_UTILS = _GET_UTILS(utils)
_GET_ROAD = operator.attrgetter("act", "neighbour_vehicles")
_STOCK_ROAD = _GET_ROAD(Road)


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
            self.act = copies._idm_act
        elif (base is MDPVehicle or base is ControlledVehicle) and ControlledVehicle.act is _STOCK_CONTROLLED_ACT:
            self.act = copies._controlled_act


# class -> (its copy of act(), {method name: the class's own function at registration})
_REGISTERED_ACTS: dict = {}
# The copies that are ControlledVehicle.act() with no action wherever the target lane is kept, which the act
# kernel may compute (kernels.V_ACT 2): copy -> the vehicle attribute its steering's lateral offset is
# read from (None: no offset). register_act adds a class's copy given its steering_offset.
_CONTROLLED_ACTS: dict = {copies._controlled_act: None}


def methods_fingerprint(cls: type, names: tuple[str, ...]) -> str:
    """sha256 of the source text of cls's own methods `names` (dedented, so moving them keeps it): what
    a copy of them was verified against. Any edit inside them, a comment included, changes it."""
    digest = hashlib.sha256()
    for name in names:
        digest.update(name.encode() + b"\0" + textwrap.dedent(inspect.getsource(vars(cls)[name])).encode() + b"\0")
    return digest.hexdigest()


def register_act(cls: type, copy, replaces: tuple[str, ...], verified: str, steering_offset: str | None = None) -> bool:
    """Let FastRoad.act() run copy(vehicle, frame) instead of vehicle.act() for the vehicles of exactly
    this class, an MDPVehicle subclass outside highway-env whose `replaces` methods (its act among them)
    are its own variants of the stock ones. The copy must give what cls.act() with no action gives, bit
    for bit, and may use fastsim's copies (follow_road, steering_control, clip, frame.kin/coords).

    verified: methods_fingerprint(cls, replaces) of the code the copy was checked against. Where the
    methods' source no longer has it (someone edited them), the copy is not registered, a warning says
    so, and the class's own methods run on every frame; returns whether it was registered. The rules of
    this module still hold: every other method resolves to the stock one, and the copy runs only while the
    class's methods are those of registration (a change at run time gets the stock path).

    steering_offset: the name of the vehicle attribute whose metres the copy's steering tracks off the target
    lane's centre (steering_control's lateral_offset), where the copy is otherwise ControlledVehicle.act()
    whenever follow_road keeps the target lane: the compiled frames then compute it in the act kernel
    (kernels.V_ACT 2), and run the copy where the target lane ends. None: always the copy."""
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
    if steering_offset is None:
        _CONTROLLED_ACTS.pop(copy, None)  # (a registration before may have given one)
    else:
        _CONTROLLED_ACTS[copy] = steering_offset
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


class _Vehicle:
    """What the copies may do for one vehicle: its class's _Kind as far as its own dictionary lets it (an
    instance attribute named like a replaced method or a constant turns its copies off). Worked out once per
    _Checks: the numbers' types, which the copies' stores keep, are still read every frame."""

    __slots__ = ("vehicle", "act", "step", "kinematic", "collisions")

    def __init__(self, vehicle, kind: _Kind) -> None:
        names = vars(vehicle).keys()
        own = names.isdisjoint(_OVERRIDABLE)  # (a dict's keys against a set: the shorter one is walked)
        self.vehicle = vehicle
        self.act = kind.act if own else None
        self.step = kind.step if own else 0
        self.kinematic = kind.kinematic and "lane_distance_to" not in names
        # _compiled_collisions: RoadObject's collision code, its polygon and velocity the stock ones
        self.collisions = kind.polygon and _stock_collisions(vehicle) and names.isdisjoint(_COLLISION_METHODS)


class _Checks:
    """The checks simulation frames share: made by a Road.act(), reused by the Road.step() after it and,
    inside FastRoad.checked_once, by the frames after it while `clean` (only code fastsim drives ran since).
    forget() is called where other code may have run: the vehicles are checked again, and the next frame
    makes new checks."""

    __slots__ = ("intact", "lane_types", "kinds", "vehicles", "lanes", "clean")

    def __init__(self) -> None:
        self.intact = _stock_intact()
        self.lane_types = _known_lane_types() if self.intact else frozenset()
        self.kinds: dict = {}  # class -> _Kind
        self.vehicles: dict = {}  # id(vehicle) -> _Vehicle
        self.lanes: dict = {}  # id(network) -> (network, compiled._act_lanes' answer)
        self.clean = True

    def kind(self, cls: type) -> _Kind:
        kind = self.kinds.get(cls)
        if kind is None:
            kind = self.kinds[cls] = _kind_of(cls) if self.intact else _NO_KIND
        return kind

    def vehicle(self, v) -> _Vehicle:
        entry = self.vehicles.get(id(v))
        if entry is None or entry.vehicle is not v:
            entry = self.vehicles[id(v)] = _Vehicle(v, self.kind(type(v)))
        return entry

    def forget(self) -> None:
        """Code fastsim does not drive ran (a stock act() or step(), a vehicle's own collision code, prediction
        or front_distance_to): it may have changed a vehicle's dictionary, or a class."""
        self.vehicles.clear()
        self.lanes.clear()
        self.clean = False


def _stock_collisions(obj) -> bool:
    """Whether `obj.handle_collisions` is highway-env's, whose early exit the prefilter reproduces."""
    kind = type(obj)
    return (kind.handle_collisions is RoadObject.handle_collisions
            and kind._is_colliding is RoadObject._is_colliding)


_STOCK_POLYGON = RoadObject.polygon
_COLLISION_METHODS = frozenset(("polygon", "_is_colliding", "handle_collisions"))
_STOCK_IS_COLLIDING = RoadObject._is_colliding
_STOCK_POLYGONS_INTERSECTING = utils.are_polygons_intersecting
