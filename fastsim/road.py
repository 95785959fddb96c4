"""FastRoad: highway-env's Road, each frame run by the first layer that can take it; the collision filter.

act(): the compiled acts (compiled.py, kernels.py) where every vehicle has a copy, else the batched acts (batched.py)
where the frame is big enough, else each vehicle's copy (copies.py) or its own act(). step(): the same
choice for the motion, then the collision filter.

Collisions (`Road.step`: every pair). `handle_collisions` returns at once, with no side effects, when
neither object checks collisions or one is not collidable, and `_is_colliding` returns "no contact"
when two objects are further apart than (diagonal_i + diagonal_j) / 2 + speed_i * dt. Those pairs are
dropped (pair by pair when few, by one distance matrix when many), and so are the pairs on which a
separating axis of the two rectangles, with their displacements over dt, proves that
are_polygons_intersecting finds neither contact nor a coming one. `handle_collisions` runs on the others
in the stock pair order (it mutates state, so order matters).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from highway_env import utils
from highway_env.road.road import Road
from highway_env.vehicle.objects import RoadObject

from . import batched, compiled, copies, frames_at_once, kernels
from .frame import _Frame
from .known import _COLLISION_METHODS, _STOCK_IS_COLLIDING, _STOCK_POLYGONS_INTERSECTING, _Checks, _stock_collisions
from .lanes import _NUMBER, _memo_of, _slack
from .network import FastRoadNetwork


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
    return kernels._k_polygons_apart(*a, *b)  # the arithmetic (compiled where numba is installed)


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
        checks = self._checks()
        frame = self._fastsim_frame = self._frame(checks)  # built now: nothing moves until step()
        try:
            if not frame.intact:
                checks.forget()
                super().act()  # something fastsim relies on was replaced: the stock loop
                return
            if not frame.fast_neighbours:
                checks.forget()  # the vehicles' copies ask the stock (or a subclass's) neighbour_vehicles
            compilable, batchable = compiled._acts_compilable(self.vehicles), batched._acts_batchable(self.vehicles)
            acts = [frame.act_of(vehicle) for vehicle in self.vehicles] if compilable or batchable else ()
            if acts and None not in acts and compilable and compiled._compiled_acts(self, frame, acts):
                pass  # the IDM vehicles' acts compiled (compiled.py)
            elif acts and None not in acts and batchable:
                # Every vehicle runs a copy: the lateral decisions in order, then the IDM vehicles'
                # steering and acceleration in one batch (batched.py).
                lateral_done = []
                for vehicle, act in zip(self.vehicles, acts):
                    if act is not copies._idm_act:
                        act(vehicle, frame)
                    elif not vehicle.crashed:  # copies._idm_act's lateral half now, its control in the batch
                        lateral_done.append((vehicle, copies._idm_lateral(vehicle, frame)))
                batched._batched_idm_acts(lateral_done, frame)
            else:
                # Road.act: every vehicle decides, in order (act_of again for each: a stock act() may
                # change what the next vehicle's check finds, so it forgets the checks of vehicles).
                for vehicle in self.vehicles:
                    act = frame.act_of(vehicle)
                    if act is None:
                        checks.forget()
                        vehicle.act()
                    else:
                        act(vehicle, frame)
        finally:
            self._fastsim_frame = None  # queries outside act() get the stock scan
        self._fastsim_checks = checks  # for the step() of this frame

    def _checks(self) -> _Checks:
        """The checks for this frame's act(): inside checked_once those of the frame before while clean,
        else new ones."""
        scope = self.__dict__.get("_fastsim_scope")
        if scope is None:
            return _Checks()
        if scope[0] is None or not scope[0].clean:
            scope[0] = _Checks()
        return scope[0]

    def _other_code_runs(self) -> None:
        """forget() this frame's checks (and those checked_once shares): code fastsim does not drive runs."""
        for checks in (self.__dict__.get("_fastsim_checks"), (self.__dict__.get("_fastsim_scope") or [None])[0]):
            if checks is not None:
                checks.forget()

    @contextlib.contextmanager
    def checked_once(self):
        """The frames run inside share one _Checks while only code fastsim knows runs in them: highway-env's
        classes and each vehicle's dictionary are checked at the first frame, not at every one. For a loop of
        frames with nothing between them but what fastsim drives (fastsim.frames_checked_once says which)."""
        self._fastsim_scope = [None]
        try:
            yield
        finally:
            self.__dict__.pop("_fastsim_scope", None)

    def _frame(self, checks: _Checks, snapshot: bool = True) -> _Frame:
        """This frame's _Frame; it answers neighbour_vehicles unless a subclass replaced FastRoad's."""
        fast_neighbours = type(self).neighbour_vehicles is FastRoad.neighbour_vehicles
        return _Frame(self, checks, snapshot, fast_neighbours)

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
        checks = self.__dict__.pop("_fastsim_checks", None) or self._checks()
        frame = self._frame(checks, snapshot=False)
        closest = frame.fast_closest
        if not (frame.intact and closest):
            checks.forget()  # the stock step, or a subclass's closest-lane search
        batchable = frame.intact and batched._steps_batchable(self.vehicles)
        compilable = frame.intact and compiled._steps_compilable(self.vehicles)
        hows = [frame.step_of(vehicle, dt) for vehicle in self.vehicles] if batchable or compilable else ()
        states = compiled._compiled_steps(self, hows, dt, frame) if hows and 0 not in hows else None
        moved = states is not None or (bool(hows) and 0 not in hows and batchable
                                       and batched._batched_steps(self.vehicles, hows, dt, frame, closest))
        if not moved:
            self._step_one_by_one(dt, frame, closest)
        vehicles, everything = self.vehicles, self.vehicles + self.objects
        if vehicles and len(everything) >= 2 and not (compilable and compiled._compiled_collisions(self, dt, checks, states)):
            _collisions(vehicles, everything, dt, checks if frame.intact else None)
            if not all(_stock_collisions(o) and checks.kind(type(o)).polygon for o in everything):
                checks.forget()  # a handle_collisions, _is_colliding or polygon of its own may have run

    def run_frames(self, n_frames: int, dt: float) -> None:
        """n_frames frames of `self.act(); self.step(dt)`, as AbstractEnv._simulate runs them (fastsim.simulate
        calls this): consecutive frames in one compiled call where frames_at_once._compiled_frames takes them, the
        others one at a time. The same bits either way (the tests compare both)."""
        left = n_frames
        while left > 0:
            free = self._frames_free_of_other_code(left, dt)
            done = frames_at_once._compiled_frames(self, free, dt) if free >= 2 else 0
            if done:
                self._frames_done(done)
            else:
                self.act()
                self.step(dt)
                done = 1
            left -= done

    def _frames_free_of_other_code(self, n_frames: int, dt: float) -> int:
        """How many of the next n_frames frames are FastRoad's own act() and step() alone, which
        frames_at_once._compiled_frames may run: all of them here, none where a subclass has its own."""
        cls = type(self)
        return n_frames if cls.act is FastRoad.act and cls.step is FastRoad.step and "act" not in vars(self) \
            and "step" not in vars(self) else 0

    def _frames_done(self, n_frames: int) -> None:
        """What the road's own step() counts per frame, after frames_at_once._compiled_frames ran n_frames (nothing here)."""

    def _step_one_by_one(self, dt: float, frame: _Frame, closest: bool) -> None:
        for vehicle in self.vehicles:
            how = frame.step_of(vehicle, dt) if frame.intact else 0
            if how:
                copies._vehicle_step(vehicle, dt, frame, how == 2, closest)
            else:
                frame.checks.forget()
                vehicle.step(dt)

    def __getstate__(self):
        # Caches are rebuilt on demand; a pickle (train.py's checkpoints) need not carry them.
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_fastsim_")}
