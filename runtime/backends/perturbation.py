"""Plant perturbations: what real robots get wrong, applied to the simulated plant only.

A randomized safety campaign draws one `Perturbation` per run. The controllers keep their
nominal models (the URDF's masses, the nominal friction and motor constants, no delay); only the
MuJoCo plant changes, so a run measures how much model error the safety layers tolerate.
IMU biases and sensor-noise scales are not here: they are `mujoco_backend.SensorNoise`.

What each field does to the plant (defaults: no perturbation; a default `Perturbation` leaves
the compiled model and every backend output bit-identical):

- `payload_kg` [kg]: a small sphere (`PAYLOAD_RADIUS`, no collisions) welded to the rod of robots
  0 and 1 at `payload_offset` [-] along it: p = (1 − s) m₀ + s m₁ with m₀, m₁ the two mounts
  (0 = robot 0's mount, where the rod's ball joint is; 1 = robot 1's; 0.5 = the middle). Both
  robots carry it, split by the lever rule: (1 − s) of its weight on robot 0, s on robot 1.
- `mass_scale` [-] per robot: the trunk's mass and rotational inertia (about its COM) times the
  scale, m → s m, I → s I (a uniformly denser trunk: same shape, same principal axes).
- `com_offset` [m] per robot: added to the trunk's COM position, in the trunk frame (MuJoCo's
  `body_ipos`), inertia about the COM unchanged.
- `friction` [-]: the sliding friction coefficient μ of every contact with the ground. MuJoCo
  takes a contact's friction as the larger of its two geoms', so μ is set on the ground *and* on
  every robot geom that can touch it (feet, and the links that land on the ground in a fall);
  torsional and rolling friction keep the scene's values. None: the scene's own
  (`mujoco_scene.FOOT_FRICTION`).
- `motor_strength` [-] per robot: the torque each motor produces per commanded N·m (0.9 = 10 %
  weak). It is the actuator's gain (τ = k · ctrl, MuJoCo's `gainprm[0]`), applied *after* the
  backend's clamp to the URDF's limit and MuJoCo's own `ctrlrange` clamp, so a weak motor
  saturates lower (at k · τ_max) and a strong one higher. The joint's own limit on actuator
  force (`actuatorfrcrange`, which MuJoCo's URDF import sets to the effort limit, a third clamp)
  is scaled by k too: it is the motor's limit, and would otherwise cap a strong motor at the
  nominal τ_max. Why the gain and not a scaled `ctrl` in the backend: MuJoCo clamps `ctrl` to
  `ctrlrange` again, which would cap k > 1 the same way; the gain also holds for any code that
  writes `ctrl`.
- `latency_s` [s]: the commanded torques are delayed by L = round(latency / dt) whole physics
  ticks (half up) in the backend (`CommandDelay`): a torque written at tick k acts from tick
  k + L. Before the first command has come through, the motors apply the *first* command
  (the FIFO starts filled with it): the run starts as if the controller had been commanding
  since before t = 0, so the start is not a free fall of L ticks that would mix a start-up
  transient into what the latency does.

Wiring: `mujoco_scene.SceneSpec(..., perturbation=Perturbation(...))`; `mujoco_scene.build`
calls `apply` on the world spec before compiling (payload, mass, COM, friction, motor
strength), and `MujocoBackend.from_scene(scene, noise)` takes `latency_s` from
`scene.perturbation` (`MujocoBackend(model, noise, latency_s=…)` for a model built elsewhere).
MuJoCo 4.2 (installed) has native actuator delays (`actuator_delay`); the backend's FIFO is used instead
so the delay is in whole control ticks, `data.ctrl` is the command acting now, and the start-up
rule above is ours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from safecoop.models.errors import SafecoopError

PAYLOAD_RADIUS = 0.03  # [m] small next to the 1 m rod: a point mass, for the dynamics
PAYLOAD_BODY = "payload"  # its body's name in the compiled model
NEUTRAL_COM = (0.0, 0.0, 0.0)  # [m]


class PerturbationError(SafecoopError, ValueError):
    """A perturbation field out of range (its name, its value, what is allowed)."""


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise PerturbationError(f"Perturbation.{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise PerturbationError(f"Perturbation.{name} must be a finite number, got {value!r}")
    return x


def _positive(name: str, value) -> float:
    x = _finite(name, value)
    if x <= 0.0:
        raise PerturbationError(f"Perturbation.{name} must be > 0, got {value!r}")
    return x


def _per_robot(name: str, values, check) -> tuple:
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
        raise PerturbationError(f"Perturbation.{name} must be a tuple with one entry per robot, got {values!r}")
    return tuple(check(f"{name}[{r}]", v) for r, v in enumerate(values))


def _offset(name: str, value) -> tuple:
    if np.shape(value) != (3,):
        raise PerturbationError(f"Perturbation.{name} must be an (x, y, z) offset [m], got {value!r}")
    return tuple(_finite(f"{name}[{k}]", v) for k, v in enumerate(value))


def _latency(value) -> float:
    latency = _finite("latency_s", value)
    if latency < 0.0:
        raise PerturbationError(f"Perturbation.latency_s must be ≥ 0 [s], got {value!r}")
    return latency


def latency_ticks(latency_s: float, dt: float) -> int:
    """Whole physics ticks of a `latency_s` [s] delay at step `dt` [s]: round(latency / dt),
    a half rounding up (the division's last-bit error cannot flip a whole number of ticks)."""
    return int(math.floor(_latency(latency_s) / dt + 0.5))


@dataclass(frozen=True)
class Perturbation:
    """One run's plant errors (module docstring: what each does). Per-robot fields hold one
    entry per robot; a per-robot field left at its neutral default fits a scene of any size."""

    payload_kg: float = 0.0  # [kg] ≥ 0, on the rod of robots 0 and 1
    payload_offset: float = 0.5  # [-] 0 … 1 along that rod: 0 robot 0's mount, 1 robot 1's
    mass_scale: tuple = (1.0, 1.0)  # [-] > 0 per robot: trunk mass and inertia
    com_offset: tuple = (NEUTRAL_COM, NEUTRAL_COM)  # [m] per robot, trunk frame
    friction: float | None = None  # [-] > 0 ground sliding friction; None: the scene's
    motor_strength: tuple = (1.0, 1.0)  # [-] > 0 per robot: produced / commanded torque
    latency_s: float = 0.0  # [s] ≥ 0 delay of the commanded torques

    def __post_init__(self):
        # normalized to tuples of floats (hashable, like the SceneSpec that holds it)
        payload = _finite("payload_kg", self.payload_kg)
        if payload < 0.0:
            raise PerturbationError(f"Perturbation.payload_kg must be ≥ 0 [kg], got {self.payload_kg!r}")
        offset = _finite("payload_offset", self.payload_offset)
        if not 0.0 <= offset <= 1.0:
            raise PerturbationError(f"Perturbation.payload_offset must be in [0, 1] (0: robot 0's mount, "
                                    f"1: robot 1's), got {self.payload_offset!r}")
        normalized = {
            "payload_kg": payload, "payload_offset": offset,
            "mass_scale": _per_robot("mass_scale", self.mass_scale, _positive),
            "com_offset": _per_robot("com_offset", self.com_offset, _offset),
            "friction": None if self.friction is None else _positive("friction", self.friction),
            "motor_strength": _per_robot("motor_strength", self.motor_strength, _positive),
            "latency_s": _latency(self.latency_s),
        }
        for name, value in normalized.items():
            object.__setattr__(self, name, value)

    def per_robot(self, n_robots: int) -> list[tuple[float, tuple, float]]:
        """(mass scale, COM offset [m], motor strength) of each of `n_robots` robots. A field
        must have one entry per robot unless it is neutral throughout (then it fits any scene)."""
        out = []
        for f in ("mass_scale", "com_offset", "motor_strength"):
            values, neutral = getattr(self, f), NEUTRAL_COM if f == "com_offset" else 1.0
            if len(values) != n_robots:
                if any(v != neutral for v in values):
                    raise PerturbationError(f"Perturbation.{f} has {len(values)} entries (one per robot) "
                                            f"but the scene has {n_robots} robots: {values!r}")
                values = (neutral,) * n_robots
            out.append(values)
        return list(zip(*out))

    def apply(self, world: mujoco.MjSpec, prefixes: Sequence[str], rod: tuple[str, str] | None) -> None:
        """The model-side parts into a scene's spec before it compiles: robot r's bodies and
        actuators are named `prefixes[r]` + the robot's own names (its trunk body `trunk`);
        `rod` is the (body, far-end site) of the rod of robots 0 and 1, the body's frame at
        robot 0's mount (None: no such rod)."""
        for prefix, (scale, com, strength) in zip(prefixes, self.per_robot(len(prefixes))):
            trunk = world.body(f"{prefix}trunk")
            trunk.mass = trunk.mass * scale
            trunk.fullinertia = np.asarray(trunk.fullinertia) * scale  # (URDF: full inertia about the COM)
            trunk.inertia = np.asarray(trunk.inertia) * scale  # (unused when the full one is given)
            trunk.ipos = np.asarray(trunk.ipos) + com
            for actuator in world.actuators:
                if actuator.name.startswith(prefix):
                    actuator.gainprm[0] = actuator.gainprm[0] * strength  # τ = gain · ctrl
                    joint = world.joint(actuator.target)  # its limit moves with the motor
                    joint.actfrcrange = np.asarray(joint.actfrcrange) * strength
        if self.friction is not None:
            for geom in world.geoms:
                if geom.contype or geom.conaffinity:  # the ground and whatever can touch it
                    geom.friction[0] = self.friction
        if self.payload_kg > 0.0:
            if rod is None:
                raise PerturbationError(f"Perturbation.payload_kg = {self.payload_kg} kg needs a rod between "
                                        "robots 0 and 1, and this scene has none")
            body, end = rod
            along = self.payload_offset * np.asarray(world.site(end).pos)  # mount 0 → mount 1
            payload = world.body(body).add_body(name=PAYLOAD_BODY, pos=list(along))
            payload.add_geom(name=f"{PAYLOAD_BODY}_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                             size=[PAYLOAD_RADIUS, 0, 0], mass=self.payload_kg, contype=0, conaffinity=0,
                             rgba=[0.8, 0.3, 0.1, 1])


class CommandDelay:
    """A FIFO of whole-tick commands: the command pushed at tick k comes out at tick k + `ticks`.

    L + 1 rows in a ring; row `head` is this tick's command, the row after it the one of tick
    k − L (the oldest), which acts now. A later push in the same tick replaces the tick's command;
    a tick without a push holds the last command (a motor driver keeps its last setpoint). The
    first push fills every row (the start-up rule in the module docstring)."""

    def __init__(self, ticks: int, size: int):
        if ticks < 0:
            raise PerturbationError(f"CommandDelay: ticks must be ≥ 0, got {ticks}")
        self.ticks = ticks
        self._rows = np.zeros((ticks + 1, size))
        self._head = 0
        self._started = False

    def push(self, command: np.ndarray) -> np.ndarray:
        """This tick's command in; returns the command acting this tick (a view: copy to keep)."""
        self._rows[self._head] = command
        if not self._started:
            self._rows[:] = command
            self._started = True
        return self._rows[(self._head + 1) % len(self._rows)]

    def tick(self) -> np.ndarray | None:
        """On to the next tick; returns the command acting in it (None before the first push)."""
        last = self._rows[self._head]
        self._head = (self._head + 1) % len(self._rows)
        self._rows[self._head] = last
        return self._rows[(self._head + 1) % len(self._rows)] if self._started else None
