"""Campaign files: many randomized runs of one field of obstacles, for safety statistics.

    [campaign]
    runs = 200
    seed = 1                     # per-run seeds: numpy SeedSequence(seed).spawn(runs)
    layers = "planner"           # or "planner,mpc" (SRB plant), "planner,mpc,wbc" (MuJoCo, slow)
    duration = 120.0             # [s] simulated
    settle = 5.0                 # optional (planner,mpc,wbc with a pair): a run ends once the pair has
                                 # stood at rest this long [s] with every push over (nothing moves after)
    compare = ["safecoop", "paper-plain"]   # optional (default ["safecoop"]): each run's field
                                            # under each planner formulation
    [field]
    base = "paper-4"             # a scenario (name or path): starts, goals, rod(s), planner; a
                                 # formation (chain-3, …) runs "planner" or "planner,mpc,wbc"
    obstacles = [4, 7]           # count range, inclusive
    radius = [0.2, 0.45]         # [m] uniform
    region = [[1.2, 3.8], [-1.4, 0.9]]      # [m] centres uniform in x ∈ [1.2, 3.8], y ∈ [-1.4, 0.9]
    clearance = 0.3              # [m] from the agents and the rod at the starts and goals
    ground_friction = 0.5        # optional (a pair): the floor's friction the controllers assume,
                                 # the base scenario's [ground] friction replaced (not the drawn one)
    ground_friction_min = 0.4    # optional (a pair, planner,mpc,wbc): the floor's lowest friction,
                                 # which the filters know ([ground] friction_min, `estimation.within_friction`)
    [disturbance]                # optional
    noise_db = -43               # input noise [dB] (layers = "planner" only)
    pushes = [0, 2]              # random pushes a run (planner,mpc,wbc only)
    [randomize]                  # optional, planner,mpc,wbc with a pair only: what real robots get
                                 # wrong, drawn per run, [low, high] uniform; the controllers keep
                                 # their nominal models (`draw_randomization`)
    payload_kg = [0.0, 3.0]      # a mass on the rod [kg] …
    payload_offset = [0.2, 0.8]  # … at this fraction of the rod from robot 1's mount [-]
    mass_scale = [0.9, 1.1]      # each trunk's mass and inertia [-]
    com_offset = [0.0, 0.02]     # each trunk's COM moved this far [m], horizontally, a random direction
    friction = [0.5, 1.0]        # the feet's ground friction [-]
    motor_strength = [0.9, 1.1]  # each robot's torque per commanded torque [-]
    latency = [0.0, 0.003]       # the torques applied this late [s]
    imu_bias = [0.0, 2.0]        # the IMU's constant biases, × SensorNoise's σ [-]
    sensor_noise = [0.5, 2.0]    # every white sensor noise, × SensorNoise's σ [-]
    pushes = [0, 2]              # count (integers) …
    push_force = [0.0, 60.0]     # … each of this horizontal magnitude [N], a random direction …
    push_duration = [0.1, 1.0]   # … for this long [s], at a time drawn in [2 s, duration − 2 s]

Every key of [randomize] is optional (absent: not drawn, nominal); its pushes replace
[disturbance]'s.

`draw(spec, index)` builds run `index`'s scenario from its own seed, the same on every machine:
the obstacle count, then each obstacle's radius and centre, redrawn (up to 1000 times) until it
clears every start and goal by `clearance`. Every problem is one `InputError` naming the file,
the field and what is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import formation as formations
from . import scenario as scenarios
from .errors import InputError

LAYERS = ("planner", "planner,mpc", "planner,mpc,wbc")
DRAW_ATTEMPTS = 1000  # redraws of one obstacle before the field is declared impossible
PUSH_FORCE_N = (20.0, 60.0)  # [N] horizontal push magnitude range (MuJoCo runs)
PUSH_DURATION_S = 0.2  # [s]


@dataclass(frozen=True)
class CampaignSpec:
    source: str
    runs: int
    seed: int
    layers: str
    duration: float  # [s]
    compare: tuple[str, ...]
    base: scenarios.Scenario | formations.Formation  # a formation ([[rods]]): planner or planner,mpc,wbc
    base_name: str
    obstacles: tuple[int, int]
    radius: tuple[float, float]  # [m]
    region: tuple[tuple[float, float], tuple[float, float]]  # [m] (x range, y range)
    clearance: float  # [m]
    noise_db: float | None = None
    pushes: tuple[int, int] = (0, 0)
    randomize: dict = field(default_factory=dict)  # key → (low, high), [randomize]'s (module doc)
    settle: float | None = None  # [s] (module doc)

    def run_seed(self, index: int) -> int:
        """Run `index`'s seed: the first word of the index-th child of SeedSequence(seed), i.e. of
        SeedSequence(seed, spawn_key=(index,)) — the same whatever `runs` is."""
        return int(np.random.SeedSequence(self.seed, spawn_key=(index,)).generate_state(1)[0])

    def as_dict(self) -> dict:
        """What a row's key hashes (with the run's seed, formulation and the code's commit). Not
        `runs`: a campaign given more runs keeps the rows it has."""
        return {"seed": self.seed, "layers": self.layers, "duration": self.duration,
                "base": to_toml(self.base), "obstacles": list(self.obstacles),
                "radius": list(self.radius), "region": [list(r) for r in self.region],
                "clearance": self.clearance, "noise_db": self.noise_db, "pushes": list(self.pushes),
                **({"randomize": {k: list(v) for k, v in sorted(self.randomize.items())}} if self.randomize else {}),
                **({"settle": self.settle} if self.settle is not None else {})}


def load(path: str | Path) -> CampaignSpec:
    return parse(*scenarios.read_toml(Path(path), missing="no such campaign file"))


def parse(data: dict, src: str = "<memory>") -> CampaignSpec:
    _known(data, {"campaign", "field", "disturbance", "randomize"}, src, "")
    c = _table(data, "campaign", src, required=True)
    _known(c, {"runs", "seed", "layers", "duration", "compare", "settle"}, src, "campaign.")
    runs = _integer(c, "runs", src, "campaign.", low=1)
    seed = _integer(c, "seed", src, "campaign.", low=0)
    layers = c.get("layers", "planner")
    if layers not in LAYERS:
        raise InputError(src, "campaign.layers", f"{layers!r} is not allowed: one of {', '.join(LAYERS)}")
    duration = _positive(c, "duration", src, "campaign.")
    compare = c.get("compare", ["safecoop"])
    if (not isinstance(compare, list) or not compare or not all(isinstance(f, str) for f in compare)
            or len(set(compare)) != len(compare) or any(f not in scenarios.FORMULATIONS for f in compare)):
        raise InputError(src, "campaign.compare", f"{compare!r} is not allowed: a list of distinct names "
                                                  f"from {', '.join(scenarios.FORMULATIONS)}")

    f = _table(data, "field", src, required=True)
    _known(f, {"base", "obstacles", "radius", "region", "clearance", "ground_friction", "ground_friction_min"},
           src, "field.")
    base_name = f.get("base")
    if not isinstance(base_name, str) or not base_name:
        raise InputError(src, "field.base", f"{base_name!r} is not allowed: a scenario name or path")
    where = str(path_beside(src, base_name))
    try:
        base = formations.load(where) if formations.is_formation(where) else scenarios.load(where)
    except InputError as exc:
        raise InputError(src, "field.base", f"{base_name!r}: {exc}") from None
    if isinstance(base, formations.Formation) and layers == "planner,mpc":
        raise InputError(src, "campaign.layers", f"{layers!r} is not allowed with the formation {base_name!r}: "
                                                 "planner or planner,mpc,wbc (an N-robot formation has no "
                                                 "SRB-plant run)")
    obstacles = _range(f, "obstacles", src, integer=True, low=0)
    radius = _range(f, "radius", src, low=0.0, strict=True)
    region = f.get("region")
    if not (isinstance(region, list) and len(region) == 2):
        raise InputError(src, "field.region", f"{region!r} is not allowed: [[x_min, x_max], [y_min, y_max]] [m]")
    region = tuple(_range({"region": r}, "region", src) for r in region)
    clearance = _positive(f, "clearance", src, "field.", allow_zero=True)
    # who reads each: the MPC and the whole-body QP plan with the friction, the filters take the lowest
    for key, needs, readers in (("ground_friction", ("planner,mpc", "planner,mpc,wbc"), "MPC and the whole-body QP"),
                                ("ground_friction_min", ("planner,mpc,wbc",), "filters")):
        if key in f and (isinstance(base, formations.Formation) or layers not in needs):
            raise InputError(src, f"field.{key}", f"{f[key]!r} is not allowed here: the floor's friction the {readers} "
                                                  f"of a pair assume (layers {' or '.join(needs)}, a pair scenario "
                                                  "as base)")
    if "ground_friction" in f:
        base = replace(base, ground_friction=scenarios.friction_coefficient(f, "ground_friction", src, "field."))
    if "ground_friction_min" in f:
        base = replace(base, ground_friction_min=scenarios.friction_minimum(
            f, "ground_friction_min", base.ground_friction, src, "field."))
    elif getattr(base, "ground_friction_min", None) is not None and base.ground_friction_min > base.ground_friction:
        raise InputError(src, "field.ground_friction", f"{base.ground_friction:g} is not allowed: below the base "
                                                       f"scenario's lowest friction ({base.ground_friction_min:g}); "
                                                       "set field.ground_friction_min too")

    d = _table(data, "disturbance", src, required=False)
    _known(d, {"noise_db", "pushes"}, src, "disturbance.")
    noise_db = None
    if "noise_db" in d:
        noise_db = d["noise_db"]
        if isinstance(noise_db, bool) or not isinstance(noise_db, (int, float)) or not math.isfinite(noise_db):
            raise InputError(src, "disturbance.noise_db", f"{noise_db!r} is not allowed: a finite number [dB]")
        noise_db = float(noise_db)
        if layers != "planner":
            raise InputError(src, "disturbance.noise_db", "is the planner plant's input noise: layers = \"planner\"")
    pushes = _range(d, "pushes", src, integer=True, low=0) if "pushes" in d else (0, 0)
    if pushes != (0, 0) and layers != "planner,mpc,wbc":
        raise InputError(src, "disturbance.pushes", "needs robots to push: layers = \"planner,mpc,wbc\"")
    settle = None
    if "settle" in c:
        settle = _positive(c, "settle", src, "campaign.")
        if layers != "planner,mpc,wbc" or isinstance(base, formations.Formation):
            raise InputError(src, "campaign.settle", "ends a run of the pair standing at rest: "
                                                     "layers = \"planner,mpc,wbc\" with a pair")
    randomize = _randomize(_table(data, "randomize", src, required=False), src, layers, base)
    if "pushes" in randomize:
        pushes = randomize["pushes"]
    return CampaignSpec(src, runs, seed, layers, duration, tuple(compare), base, base_name, obstacles, radius,
                        region, clearance, noise_db, pushes, randomize, settle)


# [randomize]: key → (lowest low, highest high, integer)
RANDOMIZE = {"payload_kg": (0.0, 50.0, False), "payload_offset": (0.0, 1.0, False),
             "mass_scale": (0.5, 2.0, False), "com_offset": (0.0, 0.1, False), "friction": (0.05, 2.0, False),
             "motor_strength": (0.3, 2.0, False), "latency": (0.0, 0.02, False), "imu_bias": (0.0, 10.0, False),
             "sensor_noise": (0.0, 10.0, False), "pushes": (0, 10, True), "push_force": (0.0, 500.0, False),
             "push_duration": (0.001, 5.0, False)}


def _randomize(table: dict, src: str, layers: str, base) -> dict:
    if not table:
        return {}
    _known(table, set(RANDOMIZE), src, "randomize.")
    if layers != "planner,mpc,wbc" or isinstance(base, formations.Formation):
        raise InputError(src, "randomize", "draws what robots get wrong: layers = \"planner,mpc,wbc\" with a pair")
    out = {}
    for key, value in table.items():
        low, high, integer = RANDOMIZE[key]
        kind = "integers" if integer else "numbers"
        ok = (isinstance(value, list) and len(value) == 2
              and all(not isinstance(v, bool) and isinstance(v, int if integer else (int, float)) and math.isfinite(v)
                      for v in value) and low <= value[0] <= value[1] <= high)
        if not ok:
            raise InputError(src, f"randomize.{key}", f"{value!r} is not allowed: [low, high] {kind} with "
                                                      f"{low:g} ≤ low ≤ high ≤ {high:g}")
        out[key] = (int(value[0]), int(value[1])) if integer else (float(value[0]), float(value[1]))
    return out


# what an absent [randomize] key leaves the plant at
NOMINAL = {"payload_kg": 0.0, "payload_offset": 0.5, "mass_scale": 1.0, "com_offset": 0.0, "friction": 1.0,
           "motor_strength": 1.0, "latency": 0.0, "imu_bias": 1.0, "sensor_noise": 1.0}


def draw_randomization(spec: CampaignSpec, index: int) -> dict:
    """Run `index`'s draw of [randomize] (module doc) from its own seed (a stream apart from the
    field's and the pushes'): payload_kg, payload_offset, per robot mass_scale, com_offset (x, y)
    [m] and motor_strength, friction, latency [s], imu_bias and sensor_noise (× SensorNoise);
    the nominal value for every key not in [randomize]."""
    rng = np.random.default_rng([spec.run_seed(index), 2])
    r = spec.randomize

    def one(key):
        return float(rng.uniform(*r[key])) if key in r else NOMINAL[key]

    out = {"payload_kg": one("payload_kg"), "payload_offset": one("payload_offset"),
           "mass_scale": [one("mass_scale"), one("mass_scale")], "com_offset": [], "friction": one("friction"),
           "motor_strength": [one("motor_strength"), one("motor_strength")], "latency": one("latency"),
           "imu_bias": one("imu_bias"), "sensor_noise": one("sensor_noise")}
    for _ in range(2):
        distance, angle = one("com_offset"), float(rng.uniform(0.0, 2 * np.pi))
        out["com_offset"].append([distance * math.cos(angle), distance * math.sin(angle)])
    return out


def path_beside(src: str, name: str) -> Path | str:
    """A base scenario named by a relative .toml path is found beside the campaign file."""
    if name.endswith(".toml") and not Path(name).is_absolute() and src != "<memory>":
        return Path(src).parent / name
    return name


def draw(spec: CampaignSpec, index: int) -> scenarios.Scenario:
    """Run `index`'s field: the base scenario with its own random obstacles (module doc)."""
    rng = np.random.default_rng(spec.run_seed(index))
    base = spec.base
    if isinstance(base, formations.Formation):  # every rod at the start and at the goal
        segments = [(points[rod.agents[0]], points[rod.agents[1]]) for points in (base.starts, base.goals)
                    for rod in base.rods]
    else:
        segments = [(phi[0:2], phi[2:4]) for phi in (base.starts, base.goals)]
    count = int(rng.integers(spec.obstacles[0], spec.obstacles[1] + 1))
    obstacles = []
    for k in range(count):
        for _ in range(DRAW_ATTEMPTS):
            r = float(rng.uniform(*spec.radius))
            c = np.array([rng.uniform(*spec.region[0]), rng.uniform(*spec.region[1])])
            if all(_segment_distance(c, a, b) >= r + spec.clearance for a, b in segments):
                obstacles.append(scenarios.Obstacle((round(float(c[0]), 6), round(float(c[1]), 6)), round(r, 6)))
                break
        else:
            raise InputError(spec.source, "field", f"run {index}: obstacle {k + 1} found no place {spec.clearance} m "
                                                   f"clear of the starts and goals in {DRAW_ATTEMPTS} draws: "
                                                   "widen field.region or lower field.clearance")
    return replace(base, name=f"{spec.base.name}-run{index}", obstacles=tuple(obstacles), source=spec.source)


def draw_pushes(spec: CampaignSpec, index: int) -> list[str]:
    """Run `index`'s pushes as the CLI spells them (`plan --push AGENT,T,DURATION,FX,FY`, AGENT
    1-based, [s], [N]), from its own seed (a stream apart from the field's)."""
    rng = np.random.default_rng([spec.run_seed(index), 1])
    n_agents = spec.base.n_agents if isinstance(spec.base, formations.Formation) else 2
    force = spec.randomize.get("push_force", PUSH_FORCE_N)
    duration = spec.randomize.get("push_duration")
    out = []
    for _ in range(int(rng.integers(spec.pushes[0], spec.pushes[1] + 1))):
        angle, magnitude = rng.uniform(0, 2 * np.pi), rng.uniform(*force)
        start = rng.uniform(2.0, max(2.0, spec.duration - 2.0))
        length = PUSH_DURATION_S if duration is None else float(rng.uniform(*duration))
        out.append(f"{int(rng.integers(1, n_agents + 1))},{start:.3f},{length:.6g},"
                   f"{magnitude * np.cos(angle):.2f},{magnitude * np.sin(angle):.2f}")
    return out


def to_toml(base) -> str:
    """A scenario's or a formation's file text."""
    return formations.to_toml(base) if isinstance(base, formations.Formation) else scenarios.to_toml(base)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def _known(table: dict, allowed: set, src: str, prefix: str) -> None:
    for key in table:
        if key not in allowed:
            raise InputError(src, f"{prefix}{key}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _table(data: dict, key: str, src: str, required: bool) -> dict:
    if key not in data:
        if required:
            raise InputError(src, key, "missing table")
        return {}
    if not isinstance(data[key], dict):
        raise InputError(src, key, f"must be a table, got {type(data[key]).__name__}")
    return data[key]


def _integer(table: dict, key: str, src: str, prefix: str, low: int) -> int:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: an integer ≥ {low}")
    return value


def _positive(table: dict, key: str, src: str, prefix: str, allow_zero: bool = False) -> float:
    value = table.get(key)
    ok = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
          and (value >= 0 if allow_zero else value > 0))
    if not ok:
        raise InputError(src, f"{prefix}{key}", f"{value!r} is not allowed: a number {'≥' if allow_zero else '>'} 0")
    return float(value)


def _range(table: dict, key: str, src: str, integer: bool = False, low: float | None = None,
           strict: bool = False) -> tuple:
    value = table.get(key)
    kind = "integers" if integer else "numbers"
    ok = (isinstance(value, list) and len(value) == 2
          and all(not isinstance(v, bool) and isinstance(v, int if integer else (int, float))
                  and math.isfinite(v) for v in value))
    ok = ok and value[0] <= value[1] and (low is None or (value[0] > low if strict else value[0] >= low))
    if not ok:
        bound = "" if low is None else f", {'>' if strict else '≥'} {low:g}"
        raise InputError(src, f"field.{key}" if key != "pushes" else "disturbance.pushes",
                         f"{value!r} is not allowed: [low, high] {kind}, low ≤ high{bound}")
    return (int(value[0]), int(value[1])) if integer else (float(value[0]), float(value[1]))
