"""Faster highway-env roads and vehicles with bit-identical trajectories.

    fastsim.accelerate_road(env.unwrapped.road)   # right after the scenario creates its road

Stock highway-env spends its time in two places: scans over all vehicles or all lanes, and per-vehicle
control code that does scalar arithmetic through numpy (np.clip on a Python float costs 3 µs, a numpy
scalar operation several times a float one). Both are kept here, rearranged so that every value the
simulation stores is still computed by the same IEEE operations on the same operands.

The files are the layers, in import order (each imports only those above it):

    lanes.py       exact float arithmetic on highway-env's lanes (coordinates, headings, np.clip) and the
                   memo of lane coordinates
    copies.py      copies of the vehicle code (IDMVehicle.act, ControlledVehicle.act, Vehicle.step),
                   statement by statement, on Python floats
    known.py       which classes the copies may drive: highway-env's functions as imported, the checks
                   that they still are, and register_act for a class outside highway-env
    network.py     FastRoadNetwork: the closest-lane search narrowed by a grid of lane bounds
    frame.py       what every vehicle of one Road.act() or Road.step() shares: positions, the vehicles on
                   each lane, the neighbour search
    batched.py     the copies' arithmetic over arrays of a frame's vehicles (`batched.BATCH`)
    numpy_loops.py numpy's own loops for arcsin, arctan, tan, arctan2 and power, callable from the kernels
    kernels.py     whole frames' arithmetic as numba kernels, and numpy's part between them (`kernels.KERNELS`)
    compiled.py    compiled frames: the kernels' tables gathered from the road, their results stored back
    frames_at_once.py  several frames in one compiled call, the state kept in the kernel's tables between them
                   (`frames_at_once.FRAMES`)
    road.py        FastRoad: act() and step() pick the layer each frame can take; the collision filter;
                   run_frames: several frames in one compiled call where they qualify
    regulation.py  FastRegulatedRoad: the intersection's road rules
    steps.py       frames_checked_once: the frames of one policy step (and the intersection's warm-up) share
                   their checks; simulate, make_vehicles: a policy step's frames and the warm-up's handed
                   to road.run_frames at once

Each frame takes the first layer it can: the compiled frame (every lane of the network known, the
kernels exact on this CPU), else the batched frame (at least batched.BATCH_MIN_VEHICLES vehicles,
numpy's array loops exact), else each vehicle's copy, else highway-env's own code. Every layer gives
the same bits; test_all.py compares each against stock highway-env, frame by frame.

Assumptions (all hold in highway-env 1.12.1): Vehicle.act() changes no vehicle's position, speed,
heading or lane; lanes never move; a network's lanes change only through RoadNetwork.add_lane.

Names with a leading underscore are the package's own, not an API. The code of the three ways of running
a frame (copies.py, batched.py, kernels.py with compiled.py) is called through its module
(`copies._idm_act`, `compiled._compiled_acts`, `kernels._k_idm_acts`): the reader sees which of them
runs, and a test's monkeypatch of one reaches every caller. The other files' names are imported directly.
"""

from __future__ import annotations

from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork

from .known import methods_fingerprint, register_act
from .lanes import clip
from .network import FastRoadNetwork
from .regulation import FastRegulatedRoad
from .road import FastRoad
from .steps import frames_checked_once, make_vehicles, simulate
from .copies import follow_road, steering_control

__all__ = ["accelerate_road", "FastRoad", "FastRegulatedRoad", "FastRoadNetwork", "register_act",
           "methods_fingerprint", "follow_road", "steering_control", "clip", "frames_checked_once", "simulate",
           "make_vehicles"]


_FAST_CLASSES: dict[type, type] = {Road: FastRoad, RegulatedRoad: FastRegulatedRoad,
                                   RoadNetwork: FastRoadNetwork}


def _fast_class(base: type, fast_base: type) -> type:
    """The accelerated subclass of `base`. For a class this package does not name, base's own overrides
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
