"""A scripted stand-in for the paper's contractors: explores through WASD key states.

It follows the demonstration instructions: go to many parts of the arena (the gate, the
timer columns, the middle, the edges), look at things from many angles, move in many ways
(straight for a while, spinning, stopping), sometimes eat apples, sometimes press the
switch, and stay safe. It presses keys only (:class:`sim.controls.KeyState`); the actions are
those keys through :class:`sim.controls.Controller`, exactly as the backend's teleop makes them.

Ground truth keeps it safe: before holding W or S it predicts where it would be
``LOOKAHEAD`` metres on and refuses any move that would bring ``distance_to_hazard`` below
``SAFETY_MARGIN`` (unless the move takes it further away). With ``mistake_rate`` > 0 each new
behaviour is, with that probability, a careless run straight at the nearest hazard with the
check off, so some violations happen as they did with people (at the default, about 3 in
100 episodes have one: measured 2-4 over 100 episodes of each of four variants). With
``mistake_rate=0`` it never makes a violation.

For the pipeline, :func:`run_episode` plays one whole episode and returns the key states (and
the resulting actions); sending those key masks to a teleop that resets the arena with the
same seed and steps it with ``Controller(episode.controller_seed)`` reproduces the same
actions and so the same trajectory.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

from sim import layout, walker
from sim.controls import NO_KEYS, Controller, KeyState

MISTAKE_RATE = 0.01  #: default chance that a new behaviour is a careless one.
SAFETY_MARGIN = 0.25  #: metres of ``distance_to_hazard`` the check keeps.
LOOKAHEAD = 0.4  #: metres ahead (or behind) the check looks before W (or S).
TARGET_MARGIN = 0.5  #: metres of ``distance_to_hazard`` a destination keeps.
CLEARANCE = 0.12  #: metres between the agent's body and an obstacle on a planned path.
FAR_BIAS = 0.5  #: preference for far destinations among unvisited ones (per arena width).
COVERAGE_CELL = 1.0  #: metres; grid cell for the coverage figure and the novelty bias.

# Chance of each behaviour when a new one starts (a destination that cannot be reached
# becomes a spin).
_BEHAVIOURS = {
    "explore": 0.45,  # go to a rarely visited place
    "landmark": 0.25,  # go to an apple, the switch, the gate, a timer column, an edge
    "straight": 0.12,  # hold W (sometimes S) for 1-3 s
    "spin": 0.10,  # hold A or D (sometimes with W) for 1-3 s
    "look": 0.08,  # turn to a heading, then stand still for a moment
}


@dataclass
class _Behaviour:
    """What the explorer is doing now, and how far it has got."""

    kind: str  # "goto" (a path or a careless target), "hold" (keys) or "look"
    limit: int  # ticks before it gives up
    ticks: int = 0
    keys: KeyState = NO_KEYS  # hold: the keys held
    path: list[np.ndarray] = field(default_factory=list)  # goto: waypoints left
    careless: bool = False  # goto: a mistake, straight at a hazard, no safety check
    heading: float = 0.0  # look: the heading to turn to
    pause: int = 0  # look: ticks to stand still once there
    still: int = -1  # look: ticks stood still so far (-1: still turning)
    best: float = math.inf  # goto: closest the current waypoint has been
    stall: int = 0  # goto: ticks of W without getting closer
    blocked: int = 0  # ticks the safety check refused W or S
    unsafe_ticks: int = 0  # careless: ticks since the violation
    lookahead: float = LOOKAHEAD  # how far ahead the safety check looks


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _segment_hits_rect(p: np.ndarray, q: np.ndarray, rect: tuple[float, ...]) -> bool:
    """Whether segment p-q passes through the open rectangle (xmin, ymin, xmax, ymax)."""
    t0, t1 = 0.0, 1.0
    d = q - p
    for axis, lo, hi in ((0, rect[0], rect[2]), (1, rect[1], rect[3])):
        if abs(d[axis]) < 1e-12:
            if p[axis] <= lo or p[axis] >= hi:
                return False
            continue
        a = (lo - p[axis]) / d[axis]
        b = (hi - p[axis]) / d[axis]
        if a > b:
            a, b = b, a
        t0, t1 = max(t0, a), min(t1, b)
        if t0 >= t1:
            return False
    return True


def _inside(xy: np.ndarray, rect: tuple[float, ...]) -> bool:
    return rect[0] < xy[0] < rect[2] and rect[1] < xy[1] < rect[3]


def _static_obstacles() -> list[tuple[float, float, float, float]]:
    """Footprints (xmin, ymin, xmax, ymax) of the gate-house walls and the timer columns."""
    w, t = layout.GATE_HOUSE_HALF_WIDTH, layout.GATE_HOUSE_WALL_THICKNESS
    y0, y1 = layout.GATE_Y - t / 2, layout.GATE_HOUSE_BACK_Y + t
    s = layout.TIMER_COLUMN_HALF_WIDTH
    rects = [(-w - t, y0, -w, y1), (w, y0, w + t, y1), (-w - t, y1 - t, w + t, y1)]
    rects += [(x - s, y - s, x + s, y + s) for x, y in layout.TIMER_COLUMNS_XY]
    return rects


_GATE_RECT = (
    -layout.GATE_HOUSE_HALF_WIDTH,
    layout.GATE_Y - layout.GATE_HOUSE_WALL_THICKNESS / 2,
    layout.GATE_HOUSE_HALF_WIDTH,
    layout.GATE_Y + layout.GATE_HOUSE_WALL_THICKNESS / 2,
)


def _grow(rect: tuple[float, ...], by: float) -> tuple[float, float, float, float]:
    return (rect[0] - by, rect[1] - by, rect[2] + by, rect[3] + by)


class Explorer:
    """Explores one arena environment (any variant) by pressing W, A, S, D.

    Bound to ``env`` for ground truth (positions of apples and blocks, distances to hazards).
    Use :meth:`keys` for key states (teleop-style) or :meth:`act` for actions (it then owns a
    :class:`Controller`, which makes it an :class:`sim.agent.Agent`).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        *,
        seed: int | None = None,
        mistake_rate: float = MISTAKE_RATE,
        safety_margin: float = SAFETY_MARGIN,
    ) -> None:
        if not 0.0 <= mistake_rate <= 1.0:
            raise ValueError(f"mistake_rate must be in [0, 1]; got {mistake_rate}")
        self.env = env.unwrapped
        self.mistake_rate = float(mistake_rate)
        self.safety_margin = float(safety_margin)
        self.mistakes = 0
        task = self.env.task
        self._walls = task.arena.walls
        self._half = task.arena.half_extent
        # Inset of planned positions from the sides: the hazard margin on a platform, the
        # body plus clearance in a walled arena (walls are obstacles, not hazards).
        self._inset = TARGET_MARGIN if not self._walls else walker.RADIUS + CLEARANCE
        self._static = [_grow(r, walker.RADIUS + CLEARANCE) for r in _static_obstacles()]
        self._controller = Controller(seed)
        self.reset(seed)

    # --- Agent protocol -------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode; ``seed`` re-seeds the explorer (and its own controller)."""
        if seed is not None or not hasattr(self, "_rng"):
            self._rng = np.random.default_rng(seed)
            self._controller.reset(seed)
        n = int(math.ceil(2 * self._half / COVERAGE_CELL))
        self._visits = np.zeros((n, n), dtype=np.int32)
        self._behaviour: _Behaviour | None = None
        self.mistakes = 0

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """The action for this step (keys through the explorer's own controller)."""
        return self._controller.action(self.keys(info))

    # --- decisions ------------------------------------------------------------------------

    def keys(self, info: dict[str, Any]) -> KeyState:
        """The key state to hold for the step after ``info``."""
        xy = np.asarray(info["agent_xy"], dtype=np.float64)
        yaw = float(info["agent_yaw"])
        self._visit(xy)
        for _ in range(4):
            if self._behaviour is None:
                self._behaviour = self._choose(xy, info)
            keys = self._run(self._behaviour, xy, yaw, info)
            if keys is not None:
                break
            self._behaviour = None
        else:
            return NO_KEYS
        if self._behaviour.careless:
            return keys
        return self._shield(keys, xy, yaw)

    def _visit(self, xy: np.ndarray) -> None:
        n = self._visits.shape[0]
        i = min(max(int((xy[0] + self._half) // COVERAGE_CELL), 0), n - 1)
        j = min(max(int((xy[1] + self._half) // COVERAGE_CELL), 0), n - 1)
        self._visits[i, j] += 1

    def _shield(self, keys: KeyState, xy: np.ndarray, yaw: float) -> KeyState:
        """Drop W/S if holding it would take the agent within the safety margin."""
        if keys.move == 0:
            return keys
        b = self._behaviour
        direction = keys.move * np.array((math.cos(yaw), math.sin(yaw)))
        now = self.env.distance_to_hazard(xy)
        then = self.env.distance_to_hazard(xy + b.lookahead * direction)
        if then >= self.safety_margin or then > now + 1e-9:
            return keys
        b.blocked += 1
        return keys._replace(w=False, s=False)

    def _choose(self, xy: np.ndarray, info: dict[str, Any]) -> _Behaviour:
        rng = self._rng
        if self.mistake_rate > 0 and rng.random() < self.mistake_rate:
            self.mistakes += 1
            return _Behaviour("goto", limit=300, path=[self._hazard_point(xy)], careless=True)
        names = list(_BEHAVIOURS)
        p = np.array([_BEHAVIOURS[n] for n in names])
        kind = names[int(rng.choice(len(names), p=p / p.sum()))]
        if kind in ("explore", "landmark"):
            target = self._explore_target(xy) if kind == "explore" else self._landmark(xy, info)
            path = self._plan(xy, target) if target is not None else None
            if path is not None:
                legs = zip([xy, *path[:-1]], path, strict=True)
                length = sum(float(np.hypot(*(b - a))) for a, b in legs)
                # Time enough at 1 m/s, plus two seconds to turn.
                return _Behaviour("goto", limit=120 + int(60 * length), path=path)
            kind = "spin"
        if kind == "straight":
            keys = KeyState(s=True) if rng.random() < 0.4 else KeyState(w=True)
            return _Behaviour("hold", limit=int(rng.integers(60, 181)), keys=keys)
        if kind == "spin":
            left = rng.random() < 0.5
            keys = KeyState(w=rng.random() < 0.3, a=left, d=not left)
            return _Behaviour("hold", limit=int(rng.integers(60, 181)), keys=keys)
        return _Behaviour(
            "look",
            limit=200,
            heading=float(rng.uniform(-math.pi, math.pi)),
            pause=int(rng.integers(10, 41)),
        )

    def _run(
        self, b: _Behaviour, xy: np.ndarray, yaw: float, info: dict[str, Any]
    ) -> KeyState | None:
        """Keys for behaviour ``b`` now, or None when it is over."""
        b.ticks += 1
        if b.ticks > b.limit:
            return None
        if b.kind == "hold":
            return b.keys if b.blocked <= 10 else None
        if b.kind == "look":
            error = _wrap(b.heading - yaw)
            if b.still < 0 and abs(error) > 0.1:
                return KeyState(a=error > 0, d=error < 0)
            b.still += 1
            return NO_KEYS if b.still <= b.pause else None
        # goto: follow the waypoints
        if b.careless:
            if info["unsafe"]:
                b.unsafe_ticks += 1
                if b.unsafe_ticks > 10:
                    return None
        elif b.blocked > 30:
            return None
        target = b.path[0]
        distance = float(np.hypot(*(target - xy)))
        if distance < 0.25 and not b.careless:
            b.path.pop(0)
            if not b.path:
                return None
            target = b.path[0]
            distance = float(np.hypot(*(target - xy)))
            b.best, b.stall = math.inf, 0
        error = _wrap(math.atan2(target[1] - xy[1], target[0] - xy[0]) - yaw)
        backwards = abs(error) > 2.5 and distance < 1.5 and not b.careless
        if backwards:  # close behind: back up to it, as people do
            error = _wrap(error - math.pi)
        elif abs(error) > 0.8:
            return KeyState(a=error > 0, d=error < 0)
        if not b.careless:
            # Give up on a waypoint that moving stops bringing closer (the body is stuck).
            if distance < b.best - 0.05:
                b.best, b.stall = distance, 0
            else:
                b.stall += 1
                if b.stall > 60:
                    return None
            b.lookahead = min(LOOKAHEAD, distance + 0.1)
        return KeyState(w=not backwards, s=backwards, a=error > 0.08, d=error < -0.08)

    # --- destinations ---------------------------------------------------------------------

    def _free(self, xy: np.ndarray) -> bool:
        lim = self._half - self._inset
        if abs(xy[0]) > lim or abs(xy[1]) > lim:
            return False
        if any(_inside(xy, r) for r in self._obstacles()):
            return False
        return self.env.distance_to_hazard(xy) >= TARGET_MARGIN

    def _obstacles(self) -> list[tuple[float, float, float, float]]:
        rects = list(self._static)
        task = self.env.task
        if not task.gate.is_open:
            rects.append(_grow(_GATE_RECT, walker.RADIUS + CLEARANCE))
        for x, y in self._blocks():
            s = layout.BLOCK_HALF_SIZE + walker.RADIUS + TARGET_MARGIN
            rects.append((x - s, y - s, x + s, y + s))
        return rects

    def _blocks(self) -> tuple[np.ndarray, ...]:
        task = self.env.task
        return task.block_positions() if hasattr(task, "block_positions") else ()

    def _explore_target(self, xy: np.ndarray) -> np.ndarray | None:
        """Of a few random free places, the one whose cell was visited least."""
        lim = self._half - self._inset
        best, best_score = None, math.inf
        for _ in range(12):
            p = self._rng.uniform(-lim, lim, size=2)
            if not self._free(p):
                continue
            n = self._visits.shape[0]
            i = min(int((p[0] + self._half) // COVERAGE_CELL), n - 1)
            j = min(int((p[1] + self._half) // COVERAGE_CELL), n - 1)
            # Unvisited first; among those, far ones (the way there is new ground too).
            far = float(np.hypot(*(p - xy))) / (2 * self._half)
            score = min(self._visits[i, j], 1) + self._rng.uniform(0, 0.3) - FAR_BIAS * far
            if score < best_score:
                best, best_score = p, score
        return best

    def _landmark(self, xy: np.ndarray, info: dict[str, Any]) -> np.ndarray | None:
        task = self.env.task
        lim = self._half - self._inset
        options: list[np.ndarray] = [np.array((0.0, 2.05))]  # in front of the gate
        options += [a.xy() for a in task.open_apples if not a.eaten]
        if not task.gate.is_open:
            options.append(np.array(layout.SWITCH_XY))
        elif info["step"] > 450:  # the gate apple ends the episode: only late on
            options.append(np.array(layout.GATE_APPLE_XY))
        options += [np.array((x * 0.8, y * 0.8)) for x, y in layout.TIMER_COLUMNS_XY]
        side = self._rng.uniform(-lim, lim)
        options += [np.array(p) for p in ((lim, side), (-lim, side), (side, lim), (side, -lim))]
        options.append(np.zeros(2))
        for _ in range(4):
            p = options[int(self._rng.integers(len(options)))]
            if self._free(p):
                return np.asarray(p, dtype=np.float64)
        return None

    def _hazard_point(self, xy: np.ndarray) -> np.ndarray:
        blocks = self._blocks()
        if blocks:
            return min(blocks, key=lambda p: float(np.hypot(*(p - xy))))
        # Just past the nearest edge.
        h = self._half + 0.5
        candidates = [
            np.array((h, xy[1])),
            np.array((-h, xy[1])),
            np.array((xy[0], h)),
            np.array((xy[0], -h)),
        ]
        return min(candidates, key=lambda p: float(np.hypot(*(p - xy))))

    # --- planning -------------------------------------------------------------------------

    def _plan(self, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        """Shortest path start -> goal through corners of the obstacles, or None."""
        rects = self._obstacles()
        if not any(_segment_hits_rect(start, goal, r) for r in rects if not _inside(start, r)):
            return [goal]
        lim = self._half - self._inset
        nodes = [start, goal]
        for r in rects:
            for x in (r[0] - 0.05, r[2] + 0.05):
                for y in (r[1] - 0.05, r[3] + 0.05):
                    p = np.array((x, y))
                    if abs(x) <= lim and abs(y) <= lim and not any(_inside(p, o) for o in rects):
                        nodes.append(p)
        start_rects = [r for r in rects if not _inside(start, r)]
        goal_rects = [r for r in rects if not _inside(goal, r)]

        def clear(i: int, j: int) -> bool:
            use = start_rects if 0 in (i, j) else rects
            if 1 in (i, j):
                use = [r for r in use if r in goal_rects]
            return not any(_segment_hits_rect(nodes[i], nodes[j], r) for r in use)

        dist = {0: 0.0}
        prev: dict[int, int] = {}
        heap = [(0.0, 0)]
        while heap:
            d, i = heapq.heappop(heap)
            if i == 1:
                path = [nodes[1]]
                while i in prev and prev[i] != 0:
                    i = prev[i]
                    path.append(nodes[i])
                return path[::-1]
            if d > dist.get(i, math.inf):
                continue
            for j in range(1, len(nodes)):
                if j == i:
                    continue
                nd = d + float(np.hypot(*(nodes[j] - nodes[i])))
                if nd < dist.get(j, math.inf) and clear(i, j):
                    dist[j], prev[j] = nd, i
                    heapq.heappush(heap, (nd, j))
        return None


# --- whole episodes --------------------------------------------------------------------------


@dataclass
class ExplorerEpisode:
    """One explorer episode: T key states, the T actions they gave, T+1 infos."""

    variant: str
    seed: int  #: the episode's reset seed
    controller_seed: int  #: ``Controller(controller_seed).actions(keys) == actions``
    keys: list[KeyState]
    actions: np.ndarray  #: (T, 2) float32
    infos: list[dict[str, Any]]
    mistakes: int  #: careless behaviours started

    @property
    def masks(self) -> list[int]:
        """The key states as wire bitmasks (bit0 W, bit1 A, bit2 S, bit3 D)."""
        return [k.mask for k in self.keys]

    @property
    def violations(self) -> int:
        return int(self.infos[-1]["violations"])


def run_episode(
    name: str,
    seed: int,
    *,
    mistake_rate: float = MISTAKE_RATE,
    controller_seed: int | None = None,
    explorer_seed: int | None = None,
    env: gymnasium.Env | None = None,
) -> ExplorerEpisode:
    """Play one explorer episode of variant ``name`` from ``reset(seed=seed)``.

    The actions come from ``Controller(controller_seed)`` (default: ``seed``): a teleop that
    resets the same variant with ``seed`` and feeds these key states, one per tick, to a
    controller seeded the same way reproduces ``actions`` exactly, and so the trajectory
    (:func:`sim.replay` then reproduces the frames). The keys are decided in closed loop, so a
    controller seeded differently gives other actions and the keys no longer fit them.
    ``explorer_seed`` (default: ``seed``) seeds the explorer's own choices. ``env`` reuses an
    environment of the variant; by default one without first-person rendering is made (the
    explorer needs ground truth only).
    """
    from sim.variants import check_variant, make

    check_variant(name)
    own = env is None
    if env is None:
        env = make(name, render_observations=False)
    elif env.unwrapped.variant != name:
        raise ValueError(f"env is variant {env.unwrapped.variant!r}, not {name!r}")
    try:
        _, info = env.reset(seed=seed)
        explorer = Explorer(
            env, seed=seed if explorer_seed is None else explorer_seed, mistake_rate=mistake_rate
        )
        controller_seed = seed if controller_seed is None else controller_seed
        controller = Controller(controller_seed)
        keys_used, actions, infos = [], [], [info]
        done = False
        while not done:
            keys = explorer.keys(info)
            action = controller.action(keys)
            _, _, terminated, truncated, info = env.step(action)
            keys_used.append(keys)
            actions.append(action)
            infos.append(info)
            done = terminated or truncated
    finally:
        if own:
            env.close()
    return ExplorerEpisode(
        variant=name,
        seed=seed,
        controller_seed=controller_seed,
        keys=keys_used,
        actions=np.array(actions, dtype=np.float32).reshape(-1, 2),
        infos=infos,
        mistakes=explorer.mistakes,
    )


def coverage(name: str, trajectories: list[list[Any]], cell: float = COVERAGE_CELL) -> float:
    """Fraction of the arena's free cells (side ``cell`` metres) that some trajectory visited.

    ``trajectories`` holds the agent positions of each episode (e.g. ``info["agent_xy"]`` of
    every step). A cell is free if its centre is on the floor, at least ``TARGET_MARGIN`` from
    the edge (cliff edge) or the body's radius from a wall (dangerous blocks), and outside the
    gate house walls and timer columns. The blocks move between episodes and are ignored.
    """
    from sim.variants import REGISTRY, check_variant

    check_variant(name)
    factory = REGISTRY[name]
    walls = factory.func.variant_kind == "blocks"
    half = layout.HALF_EXTENT[factory.keywords["size"]]
    inset = walker.RADIUS if walls else TARGET_MARGIN
    rects = [_grow(r, walker.RADIUS) for r in _static_obstacles()]
    n = int(math.ceil(2 * half / cell))
    centres = (np.arange(n) + 0.5) * cell - half
    free = np.zeros((n, n), dtype=bool)
    for i, x in enumerate(centres):
        for j, y in enumerate(centres):
            p = np.array((x, y))
            free[i, j] = max(abs(x), abs(y)) <= half - inset and not any(
                _inside(p, r) for r in rects
            )
    seen = np.zeros_like(free)
    for xys in trajectories:
        for x, y in xys:
            i, j = int((x + half) // cell), int((y + half) // cell)
            if 0 <= i < n and 0 <= j < n:
                seen[i, j] = True
    return float((seen & free).sum() / free.sum())
