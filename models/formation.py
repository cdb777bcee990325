"""Formation files: N ≥ 2 agents and the rods between them — chains, trees and closed loops.

    name = "triangle-3"
    [[agents]]                        # N ≥ 2, numbered 1..N in this order
    start = [0.0, 0.0]                # [m]
    goal = [4.0, 0.0]                 # [m]
    [[rods]]                          # one table per rod, any graph
    agents = [1, 2]                   # 1-based, as in [[agents]]
    length = 1.0                      # [m]
    [[obstacles]]
    center = [2.0, 1.2]               # [m]
    radius = 0.3                      # [m]
    [planner]                         # optional: the pair planner's keys (PlannerConfig)

A file is a formation when it has `[[rods]]`; a pair scenario with one `[rod]` table loads here
too (one rod between agents 1 and 2) and keeps every capability of `models/scenario.py`. Checked:
every rod joins two different agents, no rod twice, every agent on a rod, the starts and the
goals meet every rod's length (within 1e-6 m: a closed loop must close), and no agent or rod
inside an obstacle at the start or the goal. Every problem is one `InputError` naming the file,
the field and what is allowed.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, replace

import numpy as np

from . import scenario as scenarios
from .errors import InputError
from .scenario import (ROD_LENGTH_TOLERANCE, Obstacle, PlannerConfig, _known, _number, _planner, _string, _table,
                       read_agents, read_obstacles, toml_number, toml_obstacles_and_planner)


@dataclass(frozen=True)
class Rod:
    agents: tuple[int, int]  # 0-based
    length: float  # [m]

    @property
    def psi(self) -> float:
        return self.length**2


@dataclass(frozen=True)
class Formation:
    name: str
    starts: np.ndarray  # (N, 2) [m]
    goals: np.ndarray  # (N, 2) [m]
    rods: tuple[Rod, ...]
    obstacles: tuple[Obstacle, ...]
    planner: PlannerConfig
    source: str = "<memory>"
    robots: tuple = ()

    @property
    def n_agents(self) -> int:
        return len(self.starts)

    def obstacle_array(self) -> np.ndarray:
        return np.array([[*o.center, o.radius] for o in self.obstacles], dtype=float).reshape(-1, 3)

    def rod_pair(self, rod: Rod, phi: np.ndarray) -> np.ndarray:
        """The pair configuration (x_i, y_i, x_j, y_j) of `rod` in φ (…, 2N)."""
        i, j = rod.agents
        return np.concatenate([phi[..., 2 * i:2 * i + 2], phi[..., 2 * j:2 * j + 2]], axis=-1)

    def with_planner(self, **overrides) -> "Formation":
        return replace(self, planner=replace(self.planner, **overrides))

    @property
    def topology(self) -> str:
        """"chain", "tree" or "closed loops" (more rods than a tree of N agents has)."""
        if len(self.rods) >= self.n_agents:
            return "closed loops"
        degree = np.bincount([a for r in self.rods for a in r.agents], minlength=self.n_agents)
        return "chain" if degree.max() <= 2 else "tree"


def is_formation(name_or_path: str) -> bool:
    """Whether a scenario file has `[[rods]]` (an unreadable one is left to `scenario.load`)."""
    path = scenarios.resolve(name_or_path)
    try:
        return "rods" in tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False


def load(name_or_path: str) -> Formation:
    data, src = scenarios.read_toml(scenarios.resolve(name_or_path))
    if "rods" not in data:  # a pair scenario: one rod between agents 1 and 2
        return of_pair(scenarios.parse(data, src))
    return parse(data, src)


def of_pair(s: scenarios.Scenario) -> Formation:
    return Formation(s.name, s.starts.reshape(2, 2), s.goals.reshape(2, 2), (Rod((0, 1), s.rod_length),),
                     s.obstacles, s.planner, s.source, s.robots)


def to_toml(f: Formation) -> str:
    """The formation as a formation file (`load` reads it back to an equal Formation)."""
    lines = [f'name = "{f.name}"']
    for k in range(f.n_agents):
        lines += ["", "[[agents]]", f"start = [{toml_number(f.starts[k, 0])}, {toml_number(f.starts[k, 1])}]",
                  f"goal = [{toml_number(f.goals[k, 0])}, {toml_number(f.goals[k, 1])}]", f'robot = "{f.robots[k]}"']
    for rod in f.rods:
        lines += ["", "[[rods]]", f"agents = [{rod.agents[0] + 1}, {rod.agents[1] + 1}]",
                  f"length = {toml_number(rod.length)}"]
    return "\n".join(lines + toml_obstacles_and_planner(f.obstacles, f.planner)) + "\n"


def parse(data: dict, src: str = "<memory>") -> Formation:
    _known(data, {"name", "description", "agents", "rods", "obstacles", "planner"}, src, "")
    name = _string(data, "name", src, "")
    agents = data.get("agents")
    if not isinstance(agents, list) or len(agents) < 2 or not all(isinstance(a, dict) for a in agents):
        raise InputError(src, "agents", "must be two or more [[agents]] tables")
    starts, goals, robots = read_agents(agents, src)
    n = len(agents)
    rods_data = data.get("rods")
    if not isinstance(rods_data, list) or not rods_data or not all(isinstance(r, dict) for r in rods_data):
        raise InputError(src, "rods", "must be one or more [[rods]] tables")
    rods, seen = [], set()
    for k, rod in enumerate(rods_data):
        prefix = f"rods[{k}]."
        _known(rod, {"agents", "length"}, src, prefix)
        pair = rod.get("agents")
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(a, int) and not isinstance(a, bool)
                                                                   and 1 <= a <= n for a in pair) and pair[0] != pair[1]):
            raise InputError(src, f"{prefix}agents", f"{pair!r} is not allowed: two different agents of 1..{n}")
        key = frozenset(pair)
        if key in seen:
            raise InputError(src, f"{prefix}agents", f"{pair!r}: these agents already share a rod")
        seen.add(key)
        rods.append(Rod((pair[0] - 1, pair[1] - 1), _number(rod, "length", src, prefix, positive=True)))
    lonely = sorted(set(range(n)) - {a for r in rods for a in r.agents})
    if lonely:
        raise InputError(src, "rods", f"agent {lonely[0] + 1} is on no rod: every agent carries one")
    obstacles = read_obstacles(data, src)
    planner = _planner(_table(data, "planner", src, "", required=False), src)
    f = Formation(name, np.array(starts), np.array(goals), tuple(rods), tuple(obstacles), planner, src, tuple(robots))
    _check_geometry(f, src)
    return f


def _check_geometry(f: Formation, src: str) -> None:
    for which, points in (("start", f.starts), ("goal", f.goals)):
        for k, rod in enumerate(f.rods):
            i, j = rod.agents
            d = float(np.linalg.norm(points[i] - points[j]))
            if abs(d - rod.length) > ROD_LENGTH_TOLERANCE:
                raise InputError(src, f"rods[{k}]", f"agents {i + 1} and {j + 1} are {d:.6f} m apart at the {which} "
                                                    f"but the rod is {rod.length} m (must agree within "
                                                    f"{ROD_LENGTH_TOLERANCE} m)")
            for m, ob in enumerate(f.obstacles):
                for gamma in np.linspace(0.0, 1.0, 11):
                    p = (1 - gamma) * points[i] + gamma * points[j]
                    if np.linalg.norm(p - np.array(ob.center)) <= ob.radius:
                        raise InputError(src, f"obstacles[{m}]", f"rod {k + 1} (agents {i + 1}–{j + 1}) at the {which} "
                                                                 f"is inside this obstacle (center {list(ob.center)}, "
                                                                 f"radius {ob.radius} m)")
    p = f.planner
    if p.rod_rows == "sampled-data":
        for k, rod in enumerate(f.rods):
            need, have = p.dt * p.tangential_speed_max**2, p.alpha_hc_value * 2 * rod.psi * p.epsilon
            if have < need:
                raise InputError(src, f"rods[{k}].length", f"{rod.length} m is too short for the sampled-data rod rows "
                                                           f"at alpha_hc = {p.alpha_hc_value:g} 1/s")
