"""A policy step's frames checked once: the loops of frames that highway-env's envs run themselves.

Every frame checks that highway-env's classes still hold the functions of import time, and each vehicle's
own dictionary (known.py). Between two frames of `AbstractEnv._simulate` (the frames of one policy step)
and of the intersection's warm-up in `IntersectionEnv._make_vehicles` nothing runs but `road.act()` and
`road.step()`: the ego's `act(action)` comes before the first frame (steps aligned), rendering needs a
viewer, and the vehicles spawned before or after the warm-up are checked at their first frame. So inside
such a loop the frames may share one `_Checks` (`FastRoad.checked_once`), made at the first frame. Code
that fastsim does not drive (a stock act() or step(), a collision method, prediction or front_distance_to
of a vehicle's own) makes the next frame check everything again (`_Checks.forget`). An edit to a class therefore still
takes effect from the next policy step, or the next frame after such code.

`frames_checked_once(env, loop)` gives the context for one call of `loop`, a bound method of the env that
runs frames: the scope only where `loop` is one of the two functions above as imported, their source the
text this reasoning was made on (`VERIFIED_LOOP_FINGERPRINTS`), the road and network exactly fastsim's
classes and the road rules' methods those of import time; else a context that changes nothing.
"""

from __future__ import annotations

import contextlib
import warnings

from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.regulation import RegulatedRoad

from .known import methods_fingerprint
from .network import FastRoadNetwork
from .regulation import FastRegulatedRoad
from .road import FastRoad

# The loops read for the reasoning above (highway-env 1.12.1), by methods_fingerprint.
VERIFIED_LOOP_FINGERPRINTS = {
    (AbstractEnv, "_simulate"): "7f560dbb345ab013efae02dbedaa54247ea5091cb0957255788ac2647e48418a",
    (IntersectionEnv, "_make_vehicles"): "23a86029d62e736bf0e2391c17f4acfe906d603b81ff8aef4e91524bcb4b344b",
}


def _verified_loops() -> frozenset:
    verified = set()
    for (cls, name), fingerprint in VERIFIED_LOOP_FINGERPRINTS.items():
        if methods_fingerprint(cls, (name,)) == fingerprint:
            verified.add(vars(cls)[name])
        else:
            warnings.warn(f"fastsim: {cls.__name__}.{name} is not the code fastsim read, so its frames are "
                          f"checked one by one", stacklevel=2)
    return frozenset(verified)


_LOOPS = _verified_loops()
_SIMULATE = vars(AbstractEnv)["_simulate"]
# What runs inside a frame of the intersection's road besides FastRoad: RegulatedRoad's own methods.
_RULES = ("step", "enforce_road_rules", "respect_priorities")
_RULES_AT_IMPORT = tuple(vars(RegulatedRoad)[name] for name in _RULES)


def frames_checked_once(env, loop):
    """FastRoad.checked_once for the env's road while `loop` (a bound method of env) runs, where that is
    provably safe (the module's docstring); else a context that does nothing."""
    road = getattr(env, "road", None)
    function = getattr(loop, "__func__", None)
    if (function not in _LOOPS or getattr(loop, "__self__", None) is not env
            or type(road) not in (FastRoad, FastRegulatedRoad) or type(road.network) is not FastRoadNetwork):
        return contextlib.nullcontext()
    if type(road) is FastRegulatedRoad and tuple(vars(RegulatedRoad).get(name) for name in _RULES) != _RULES_AT_IMPORT:
        return contextlib.nullcontext()
    if function is _SIMULATE:
        config = env.config
        frames = int(config["simulation_frequency"] // config["policy_frequency"])
        # The action is applied at the first frame only when the env's frame count is a multiple of
        # `frames`; a viewer renders (and may call back) between frames.
        if env.viewer is not None or config["manual_control"] or frames < 1 or env.steps % frames != 0:
            return contextlib.nullcontext()
    return road.checked_once()
