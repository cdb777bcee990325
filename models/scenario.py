"""Scenario files: two agents on a rod, their goals, circular obstacles, planner overrides.

A scenario is a TOML file in `models/scenarios/` (referred to by name) or anywhere (by path):

    name = "paper-3"
    [rod]
    length = 1.0                      # [m]
    [[agents]]                        # exactly two; agent 1 first
    start = [0.0, 0.0]                # [m]
    goal = [4.0, 0.5]                 # [m]
    robot = "a1"                      # optional: a robot of models/robots/ (default a1)
    [[obstacles]]
    center = [1.5, 0.7]               # [m]
    radius = 0.3                      # [m]
    [ground]                          # optional
    friction = 0.7                    # μ the MPC and the whole-body QP assume, ≤ the floor's
                                      # (default models.world.GROUND_FRICTION), in (0, 2]
    [planner]                         # optional; keys and defaults: PlannerConfig
    alpha_agent = 0.1

Every problem is reported as one `InputError` naming the file, the field and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .robot import available as robot_names
from .world import FRICTION_MAX, GROUND_FRICTION

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
ROD_ROWS = ("sampled-data", "paper")
# The planner formulations compared in `reproduce` and campaigns: safecoop's (sampled-data rod
# rows, deadlock resolution) and the paper's as written (`plan --paper-plain`).
FORMULATIONS = {"safecoop": {}, "paper-plain": {"rod_rows": "paper", "deadlock_resolution": False,
                                                 "guard_whole_rod": False}}
NON_NEGATIVE = {"estimate_confidence"}  # planner numbers that may be 0
# Start/goal must satisfy | ||p1 - p2|| - L | <= this; the paper's band is ±ε/2·L ≈ 2.5e-5 m.
ROD_LENGTH_TOLERANCE = 1e-6  # [m]


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters; defaults are the paper's (Sec. V-A) unless noted."""

    rate_hz: float = 200.0  # planner rate [Hz]
    gain: float = 0.1  # k_d(φ) = gain·(goal − φ) [1/s]
    weight: float = 0.5  # P_s = weight·I₄ [-]
    alpha_agent: float = 0.1  # agent CBFs [1/s]
    alpha_co: float = 0.1  # coordination CBFs [1/s]
    # holonomic pair [1/s]; None → 0.001 (paper rows) or 40 (sampled-data rows, see below)
    alpha_hc: float | None = None
    epsilon: float = 5e-5  # ISSf relaxation ε [-]
    # "sampled-data" (default): the rod pair with the Δt²‖w‖² margin, exact under the planner's
    # zero-order hold; "paper": the continuous-time rows of the paper, which drift under Euler.
    rod_rows: str = "sampled-data"
    tangential_speed_max: float = 0.5  # |tᵀ(u₁−u₂)| bound of the sampled-data rows [m/s]
    solver: str = "generated"  # the C tick; "daqp" / "piqp" (direct) or any qpsolvers backend name
    deadlock_resolution: bool = True  # detect stalls, follow an SE(2) waypoint path out
    deadlock_window_s: float = 4.0  # stall detector window [s]
    deadlock_progress: float = 0.2  # stalled if moved < this fraction of the nominal [-]
    path_speed: float = 0.2  # nominal speed while following a waypoint path [m/s]
    path_clearance: float = 0.12  # preferred rod clearance of waypoint paths [m]
    # the obstacle rows guard every point of the rod, not only the paper's η + 2 points: each
    # radius r → √(r² + (s/2)²), s the points' spacing (safecoop; the paper's points only: false)
    guard_whole_rod: bool = True
    # k of the estimate margin δ = k·σ (runtime/margins.py) the obstacle rows keep on estimated
    # state: the true clearance stays ≥ 0 while the estimate's error is within k σ (0: none)
    estimate_confidence: float = 3.0

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def alpha_hc_value(self) -> float:
        if self.alpha_hc is not None:
            return self.alpha_hc
        return 40.0 if self.rod_rows == "sampled-data" else 0.001


@dataclass(frozen=True)
class Obstacle:
    center: tuple[float, float]  # [m]
    radius: float  # [m]


@dataclass(frozen=True)
class Scenario:
    name: str
    rod_length: float  # [m]
    starts: np.ndarray  # φ₀ = (x1, y1, x2, y2) [m]
    goals: np.ndarray  # (x1, y1, x2, y2) [m]
    obstacles: tuple[Obstacle, ...]
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    source: str = "<memory>"
    robots: tuple = ("a1", "a1")  # who carries the rod (MuJoCo runs), agent 1 first
    # [ground] friction: the μ the MPC and the whole-body QP assume, a lower bound of the floor's
    # (their friction pyramid, models.world.friction_pyramid) [-]
    ground_friction: float = GROUND_FRICTION
    # [ground] friction_min: the lowest friction the floor may have, ≤ ground_friction: a stance
    # foot pressed sideways beyond it may slip, and the filters do not take it as standing still
    # (`estimation.within_friction`); None: the floor has ground_friction everywhere [-]
    ground_friction_min: float | None = None

    @property
    def psi(self) -> float:
        """Squared rod length ψ [m²]."""
        return self.rod_length**2

    def obstacle_array(self) -> np.ndarray:
        """Obstacles as rows (qx, qy, r), the layout of the generated library."""
        return np.array([[*o.center, o.radius] for o in self.obstacles], dtype=float).reshape(-1, 3)

    def with_planner(self, **overrides) -> "Scenario":
        return replace(self, planner=replace(self.planner, **overrides))


def resolve(name_or_path: str) -> Path:
    """A scenario name (`paper-3`) or a path to a TOML file (a directory of that name, e.g. a
    run's output `paper-3/`, does not hide the bundled scenario)."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.is_file() or "/" in name_or_path:
        return path
    return SCENARIO_DIR / f"{name_or_path}.toml"


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load(name_or_path: str) -> Scenario:
    return parse(*read_toml(resolve(name_or_path)))


def read_toml(path: Path, missing: str | None = None) -> tuple[dict, str]:
    """(data, the path as errors name it) of a TOML file; one-line InputError if it is missing
    (`missing`: what to say, default the bundled scenarios' names) or not TOML."""
    src = str(path)
    if not path.is_file():
        raise InputError(src, None, missing or f"no such scenario file (known names: {', '.join(available())})")
    try:
        return tomllib.loads(path.read_text()), src
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(src, None, f"not valid TOML: {exc}") from None


def parse(data: dict, src: str = "<memory>") -> Scenario:
    """Validate a scenario's TOML data and build the `Scenario`."""
    _known(data, {"name", "description", "rod", "agents", "obstacles", "planner", "ground"}, src, "")
    name = _string(data, "name", src, "")
    rod = _table(data, "rod", src, "", required=True)
    _known(rod, {"length"}, src, "rod.")
    length = _number(rod, "length", src, "rod.", positive=True)

    agents = data.get("agents")
    if not isinstance(agents, list) or len(agents) != 2 or not all(isinstance(a, dict) for a in agents):
        raise InputError(src, "agents", "must be exactly two [[agents]] tables (agent 1, agent 2)")
    starts, goals, robots = read_agents(agents, src)
    obstacles = read_obstacles(data, src)
    planner = _planner(_table(data, "planner", src, "", required=False), src)
    ground = _table(data, "ground", src, "", required=False)
    _known(ground, {"friction", "friction_min"}, src, "ground.")
    friction = friction_coefficient(ground, "friction", src, "ground.") if "friction" in ground \
        else GROUND_FRICTION
    lowest = friction_minimum(ground, "friction_min", friction, src, "ground.")
    scenario = Scenario(name=name, rod_length=length, starts=np.array(starts[0] + starts[1]),
                        goals=np.array(goals[0] + goals[1]), obstacles=tuple(obstacles),
                        planner=planner, source=src, robots=tuple(robots), ground_friction=friction,
                        ground_friction_min=lowest)
    _check_geometry(scenario, src)
    return scenario


def to_toml(s: Scenario) -> str:
    """The scenario as a scenario file (`load` reads it back to an equal Scenario): name, rod,
    ground friction, agents, obstacles and the planner settings that differ from PlannerConfig's
    defaults."""
    # the floor's friction always: a written field keeps its meaning if the default changes
    lines = [f'name = "{s.name}"', "", "[rod]", f"length = {toml_number(s.rod_length)}",
             "", "[ground]", f"friction = {toml_number(s.ground_friction)}"]
    if s.ground_friction_min is not None:
        lines.append(f"friction_min = {toml_number(s.ground_friction_min)}")
    for k in range(2):
        start, goal = s.starts[2 * k:2 * k + 2], s.goals[2 * k:2 * k + 2]
        lines += ["", "[[agents]]", f"start = [{toml_number(start[0])}, {toml_number(start[1])}]",
                  f"goal = [{toml_number(goal[0])}, {toml_number(goal[1])}]", f'robot = "{s.robots[k]}"']
    return "\n".join(lines + toml_obstacles_and_planner(s.obstacles, s.planner)) + "\n"


def toml_number(x) -> str:
    return repr(float(x))  # every digit: the file reads back to the same float


def toml_obstacles_and_planner(obstacles, planner: PlannerConfig) -> list[str]:
    """Scenario-file lines of the obstacles and of the planner settings that differ from the defaults."""
    lines = []
    for ob in obstacles:
        lines += ["", "[[obstacles]]", f"center = [{toml_number(ob.center[0])}, {toml_number(ob.center[1])}]",
                  f"radius = {toml_number(ob.radius)}"]
    changed = {f.name: getattr(planner, f.name) for f in fields(PlannerConfig)
               if getattr(planner, f.name) != f.default}
    if changed:
        lines += ["", "[planner]"]
        for key, value in changed.items():
            text = ("true" if value else "false") if isinstance(value, bool) else \
                f'"{value}"' if isinstance(value, str) else toml_number(value)
            lines.append(f"{key} = {text}")
    return lines


def read_agents(agents: list, src: str) -> tuple[list, list, list]:
    """(starts, goals, robot names) of a list of [[agents]] tables, each checked."""
    starts, goals, robots = [], [], []
    known_robots = robot_names()
    for k, agent in enumerate(agents):
        prefix = f"agents[{k}]."
        _known(agent, {"start", "goal", "robot"}, src, prefix)
        starts.append(_point(agent, "start", src, prefix))
        goals.append(_point(agent, "goal", src, prefix))
        robot = agent.get("robot", "a1")
        if robot not in known_robots:
            raise InputError(src, f"{prefix}robot", f"{robot!r} is not allowed: one of {', '.join(known_robots)}")
        robots.append(robot)
    return starts, goals, robots


def read_obstacles(data: dict, src: str) -> list[Obstacle]:
    """The file's [[obstacles]] tables (none: []), each checked."""
    obstacles_data = data.get("obstacles", [])
    if not isinstance(obstacles_data, list) or not all(isinstance(o, dict) for o in obstacles_data):
        raise InputError(src, "obstacles", "must be a list of [[obstacles]] tables")
    obstacles = []
    for k, ob in enumerate(obstacles_data):
        prefix = f"obstacles[{k}]."
        _known(ob, {"center", "radius"}, src, prefix)
        obstacles.append(Obstacle(_point(ob, "center", src, prefix),
                                  _number(ob, "radius", src, prefix, positive=True)))
    return obstacles


def _planner(table: dict, src: str) -> PlannerConfig:
    allowed = {f.name: f for f in fields(PlannerConfig)}
    _known(table, set(allowed), src, "planner.")
    values = {}
    for key, value in table.items():
        where = f"planner.{key}"
        default = getattr(PlannerConfig, key)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise InputError(src, where, f"{value!r} is not allowed: expected true or false")
        elif isinstance(default, str):
            if key == "rod_rows" and value not in ROD_ROWS:
                raise InputError(src, where, f"{value!r} is not allowed: one of {', '.join(ROD_ROWS)}")
            if not isinstance(value, str) or not value:
                raise InputError(src, where, f"{value!r} is not allowed: expected a non-empty string")
        else:  # numbers, strictly positive but for NON_NEGATIVE
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(src, where, f"{value!r} is not allowed: expected a number")
            if key in NON_NEGATIVE and value < 0:
                raise InputError(src, where, f"{value!r} is not allowed: must be ≥ 0")
            if key not in NON_NEGATIVE and value <= 0:
                raise InputError(src, where, f"{value!r} is not allowed: must be > 0")
            value = float(value)
        values[key] = value
    config = PlannerConfig(**values)
    if config.epsilon >= 1:
        raise InputError(src, "planner.epsilon", f"{config.epsilon!r} is not allowed: must be in (0, 1)")
    if config.alpha_hc_value * config.dt > 1 or max(config.alpha_agent, config.alpha_co) * config.dt > 1:
        raise InputError(src, "planner", "every alpha·dt must be ≤ 1 (alpha [1/s], dt = 1/rate_hz [s])")
    return config


def _check_geometry(s: Scenario, src: str) -> None:
    for which, phi in (("start", s.starts), ("goal", s.goals)):
        d = float(np.linalg.norm(phi[0:2] - phi[2:4]))
        if abs(d - s.rod_length) > ROD_LENGTH_TOLERANCE:
            raise InputError(src, f"agents[*].{which}",
                             f"agents are {d:.6f} m apart but rod.length = {s.rod_length} m "
                             f"(must agree within {ROD_LENGTH_TOLERANCE} m)")
        for k, ob in enumerate(s.obstacles):
            for gamma in np.linspace(0.0, 1.0, 11):
                p = (1 - gamma) * phi[0:2] + gamma * phi[2:4]
                if np.linalg.norm(p - np.array(ob.center)) <= ob.radius:
                    what = {0.0: "agent 1", 1.0: "agent 2"}.get(float(gamma), "the rod")
                    raise InputError(src, f"obstacles[{k}]",
                                     f"{what} at the {which} is inside this obstacle "
                                     f"(center {list(ob.center)}, radius {ob.radius} m)")
    p = s.planner
    if p.rod_rows == "sampled-data":
        need = p.dt * p.tangential_speed_max**2
        have = p.alpha_hc_value * 2 * s.psi * p.epsilon
        if have < need:
            raise InputError(src, "planner.alpha_hc",
                             f"sampled-data rod rows infeasible: need alpha_hc·2ψε ≥ dt·W², i.e. "
                             f"alpha_hc ≥ {need / (2 * s.psi * p.epsilon):.3g} 1/s for W = "
                             f"{p.tangential_speed_max} m/s")


def _known(table: dict, allowed: set, src: str, prefix: str) -> None:
    for key in table:
        if key not in allowed:
            raise InputError(src, f"{prefix}{key}",
                             f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _table(data: dict, key: str, src: str, prefix: str, required: bool) -> dict:
    if key not in data:
        if required:
            raise InputError(src, f"{prefix}{key}", "missing table")
        return {}
    if not isinstance(data[key], dict):
        raise InputError(src, f"{prefix}{key}", f"must be a table, got {type(data[key]).__name__}")
    return data[key]


def _string(data: dict, key: str, src: str, prefix: str) -> str:
    value = data.get(key)
    if not isinstance(value, str) or not value:
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: expected a non-empty string")
    return value


def friction_coefficient(table: dict, key: str, src: str, prefix: str) -> float:
    """table[key] as a friction coefficient μ in (0, FRICTION_MAX] (a scenario's [ground]
    friction, a campaign's [field] ground_friction), else a one-line error."""
    value = table.get(key)
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            or not 0 < value <= FRICTION_MAX):
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: a friction coefficient in "
                                                f"(0, {FRICTION_MAX:g}]")
    return float(value)


def friction_minimum(table: dict, key: str, friction: float, src: str, prefix: str) -> float | None:
    """table[key], the floor's lowest friction, in (0, friction] (None if absent), else a
    one-line error."""
    if key not in table:
        return None
    value = friction_coefficient(table, key, src, prefix)
    if value > friction:
        raise InputError(src, f"{prefix}{key}", f"{table[key]!r} is not allowed: the floor's lowest friction, "
                                                f"at most the friction the controllers assume ({friction:g})")
    return value


def _number(data: dict, key: str, src: str, prefix: str, positive: bool = False) -> float:
    if key not in data:
        raise InputError(src, f"{prefix}{key}", "missing value")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: expected a finite number")
    if positive and value <= 0:
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: must be > 0")
    return float(value)


def _point(data: dict, key: str, src: str, prefix: str) -> tuple[float, float]:
    if key not in data:
        raise InputError(src, f"{prefix}{key}", "missing value")
    value = data[key]
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                  for v in value))
    if not ok:
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: expected [x, y] in meters")
    return (float(value[0]), float(value[1]))
