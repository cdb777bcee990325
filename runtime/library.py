"""Load the compiled libraries of `generated/` through ctypes (no CasADi, no Pinocchio).

The library is rebuilt when it is missing or was built from another `generated/manifest.json`
(its model-hash stamp differs; a stale library is never loaded); the build step (`safecoop.codegen.build`) is
stdlib-only, so loading never pulls in CasADi.
"""

from __future__ import annotations

import ctypes
import math
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safecoop.codegen import build as c_build
from safecoop.codegen.paths import BUILD_DIR, GENERATED_DIR
from safecoop.models.errors import SafecoopError



class LibraryError(SafecoopError):
    """The generated library cannot be built or loaded."""


@dataclass(frozen=True)
class GeneratedLibrary:
    """A compiled library of `generated/` and its manifest entry."""

    name: str
    lib: ctypes.CDLL
    entry: dict  # manifest["libraries"][name]
    manifest: dict
    path: Path

    @property
    def layouts(self) -> dict:
        return self.entry["layouts"]


@dataclass(frozen=True)
class PlannerLibrary(GeneratedLibrary):
    """The planner's generated C API."""

    @property
    def eta(self) -> int:
        return self.entry["options"]["eta"]

    @property
    def rows_per_obstacle(self) -> int:
        return 2 + self.eta

    def n_rows(self, n_obstacles: int, sampled_data: bool) -> int:
        return self.lib.safecoop_planner_n_rows(n_obstacles, int(sampled_data))

    def gains_layout(self) -> list[str]:
        return self.layouts["gains"]


class TickIO(ctypes.Structure):
    """`safecoop_planner_tick_io` of safecoop_planner.h (field order and types as there)."""

    _p = ctypes.c_void_p
    _fields_ = [("phi", _p), ("goal", _p), ("gain", ctypes.c_double), ("kd", _p), ("obstacles", _p),
                ("n_obstacles", ctypes.c_int), ("gains", _p), ("sampled_data", ctypes.c_int),
                ("weight", ctypes.c_double), ("tolerance", ctypes.c_double), ("G", _p), ("b", _p),
                ("h", _p), ("u", _p), ("lambda_", _p), ("iterations", ctypes.c_int),
                ("kept_obstacles", _p), ("n_kept", ctypes.c_int), ("u_prev", _p), ("cull_at", _p),
                ("cull_margin", ctypes.c_double), ("cull_alpha", ctypes.c_double),
                ("cull_speed_min", ctypes.c_double), ("cull_bound", ctypes.c_double),
                ("cull_dropped_gap", ctypes.c_double), ("cull_guard", ctypes.c_double),
                ("culled", ctypes.c_int), ("retries", ctypes.c_int)]


def _declare_planner(lib: ctypes.CDLL) -> None:
    lib.safecoop_planner_n_rows.restype = ctypes.c_int
    lib.safecoop_planner_n_rows.argtypes = [ctypes.c_int, ctypes.c_int]
    # Pointers go in as plain integers (ndarray.ctypes.data) captured once: no per-call conversion.
    lib.safecoop_planner_rows.restype = ctypes.c_int
    lib.safecoop_planner_rows.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                                          ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p,
                                          ctypes.c_void_p, ctypes.c_void_p]


    lib.safecoop_planner_tick.restype = ctypes.c_int
    lib.safecoop_planner_tick.argtypes = [ctypes.POINTER(TickIO)]


def _declare_srb(lib: ctypes.CDLL) -> None:
    p, d, i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    lib.safecoop_srb_pair_horizon.restype = i
    lib.safecoop_srb_pair_horizon.argtypes = [p, p, p, p, p, p, p, d, i, p, p]
    lib.safecoop_srb_single_horizon.restype = i
    lib.safecoop_srb_single_horizon.argtypes = [p, p, p, p, p, p, d, i, p, p]


def _read_manifest(generated_dir: Path) -> dict:
    path = generated_dir / "manifest.json"
    if not path.exists():
        raise LibraryError(f"{path} is missing: run `safecoop generate` to create generated/")
    manifest = json.loads(path.read_text())
    if "libraries" not in manifest:
        raise LibraryError(f"{path} is from an older safecoop: run `safecoop generate`")
    return manifest


def load_library(name: str, generated_dir: Path = GENERATED_DIR, build_dir: Path = BUILD_DIR,
                 rebuild: bool = True, kind=GeneratedLibrary) -> GeneratedLibrary:
    """Load (building first if needed) the library `name` matching `generated/`."""
    manifest = _read_manifest(generated_dir)
    if name not in manifest["libraries"]:
        raise LibraryError(f"generated/manifest.json has no library {name!r}: run `safecoop generate`")
    entry = manifest["libraries"][name]
    path = c_build.library_path(build_dir, name)
    if c_build.built_hash(path) != entry["model_hash"]:
        if not rebuild:
            raise LibraryError(f"{path} is missing or was built from another model than "
                               "generated/manifest.json: run `safecoop build`")
        try:
            c_build.build(generated_dir, build_dir, name)
        except c_build.BuildError as exc:
            raise LibraryError(str(exc)) from None
    lib = ctypes.CDLL(str(path))
    model_hash = getattr(lib, f"{name}_model_hash")
    model_hash.restype, model_hash.argtypes = ctypes.c_char_p, []
    embedded = model_hash().decode()
    if embedded != entry["model_hash"]:
        raise LibraryError(f"{path} embeds model hash {embedded[:12]}… but generated/manifest.json "
                           f"says {entry['model_hash'][:12]}…: run `safecoop build`")
    return kind(name, lib, entry, manifest, path)


def load_planner_library(generated_dir: Path = GENERATED_DIR, build_dir: Path = BUILD_DIR,
                         rebuild: bool = True) -> PlannerLibrary:
    library = load_library("safecoop_planner", generated_dir, build_dir, rebuild, PlannerLibrary)
    _declare_planner(library.lib)
    return library


def load_srb_library(generated_dir: Path = GENERATED_DIR, build_dir: Path = BUILD_DIR,
                     rebuild: bool = True) -> GeneratedLibrary:
    library = load_library("safecoop_srb", generated_dir, build_dir, rebuild)
    _declare_srb(library.lib)
    return library


class RowsCall:
    """One preallocated call of `safecoop_planner_rows` for a fixed obstacle set.

    G is Fortran-ordered (m × 4) so solvers that want column-major data take it without copy.
    """

    def __init__(self, library: PlannerLibrary, obstacles: np.ndarray, gains: np.ndarray,
                 sampled_data: bool):
        self.library = library
        self.obstacles = np.ascontiguousarray(obstacles, dtype=float).reshape(-1, 3).copy()
        self.n_obstacles = self.obstacles.shape[0]
        self.gains = np.ascontiguousarray(gains, dtype=float).copy()
        expected = len(library.gains_layout())
        if self.gains.shape != (expected,):
            raise ValueError(f"gains must have {expected} entries ({library.gains_layout()})")
        layout = library.gains_layout()
        self._margin_index, self._gap_index = layout.index("obstacle_margin"), layout.index("rod_gap")
        self._smallest_radius = float(self.obstacles[:, 2].min(initial=math.inf))
        self.guard_excess = 0.0  # max over the obstacles of R − r [m] (`guard`)
        self.sampled_data = int(sampled_data)
        self.m = library.n_rows(self.n_obstacles, sampled_data)
        self.phi = np.zeros(4)
        self.G = np.zeros((self.m, 4), order="F")
        self.b = np.zeros(self.m)
        self.h = np.zeros(self.n_obstacles * library.rows_per_obstacle + 2)
        self._fn = library.lib.safecoop_planner_rows
        self._args = (self.phi.ctypes.data, self.obstacles.ctypes.data, self.n_obstacles,
                      self.gains.ctypes.data, self.sampled_data, self.G.ctypes.data,
                      self.b.ctypes.data, self.h.ctypes.data)

    def __call__(self, phi: np.ndarray, count: int | None = None) -> None:
        """Evaluate at `phi`; results land in self.G, self.b, self.h (overwritten each call).

        With `count`, only the first `count` rows of `self.obstacles` (the caller arranges them)
        become rows: G and b then hold `rows(count)` (an m_k × 4 Fortran block at the start of
        the buffer, as the C function lays it out for that count)."""
        self.phi[:] = phi
        args = self._args if count is None else (*self._args[:2], count, *self._args[3:])
        status = self._fn(*args)
        if status != 0:
            raise LibraryError(f"safecoop_planner_rows failed with status {status}")

    def guard(self, margin: float, rod_gap: float) -> None:
        """Every obstacle row from now on guards R = √((r + margin)² + rod_gap²) instead of r
        (`safecoop_planner_rows`; h is still reported for r): `margin` μ [m] the estimate's
        uncertainty (`margins.py`), `rod_gap` g [m] half the spacing of the rod's CBF points, so
        the segment between two points ≥ R from q stays ≥ r + μ from it (0: the paper's points)."""
        if not (math.isfinite(margin) and margin >= 0.0 and math.isfinite(rod_gap) and rod_gap >= 0.0):
            raise ValueError(f"the obstacle margin and rod gap must be finite and ≥ 0 m, got {margin}, {rod_gap}")
        self.gains[self._margin_index], self.gains[self._gap_index] = margin, rod_gap
        r = self._smallest_radius  # R − r falls with r: the largest at the smallest obstacle
        self.guard_excess = math.sqrt((r + margin) ** 2 + rod_gap**2) - r if self.n_obstacles else 0.0

    def rows(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(G, b) views of a `count`-obstacle evaluation (see `__call__`)."""
        m = self.library.n_rows(count, self.sampled_data)
        G = self.G.reshape(-1, order="F")[:4 * m].reshape((m, 4), order="F")
        return G, self.b[:m]


class PlannerTick:
    """One preallocated call of `safecoop_planner_tick` (rows, nominal, QP and its acceptance in
    C) on a `RowsCall`'s buffers: afterwards `rows.G`, `rows.b`, `rows.h` hold the rows as
    `RowsCall.__call__` leaves them (only the kept obstacles' if `io.culled`), `u` the velocity,
    `kd` the nominal, `multipliers` one per row (of w‖u − k_d‖²).

    With `culling` (a `culling.ObstacleCulling`) the C tick decides from `u_prev` (the caller's
    last commanded velocity, read in place) whether the kept obstacles still hold; when it
    asks, they are chosen here (`ObstacleCulling.choose`) and the tick runs again."""

    STATUS = ("solved", "infeasible", "max_iter", "inaccurate", "rows failed", "choose")

    def __init__(self, rows: RowsCall, goal: np.ndarray, gain: float, weight: float, tolerance: float,
                 culling=None, u_prev: np.ndarray | None = None):
        self.rows = rows
        self.goal = np.array(goal, dtype=float)
        self.kd, self.u = np.zeros(4), np.zeros(4)
        self.multipliers = np.zeros(rows.m)
        self.kept_obstacles = np.zeros_like(rows.obstacles)
        self.cull_at = np.zeros(4)
        self.culling, self._u_prev = culling, (u_prev if u_prev is not None else np.zeros(4))
        self._all_obstacles = rows.obstacles.copy()
        self.io = TickIO(rows.phi.ctypes.data, self.goal.ctypes.data, gain, self.kd.ctypes.data,
                         rows.obstacles.ctypes.data, rows.n_obstacles, rows.gains.ctypes.data,
                         rows.sampled_data, weight, tolerance, rows.G.ctypes.data, rows.b.ctypes.data,
                         rows.h.ctypes.data, self.u.ctypes.data, self.multipliers.ctypes.data, 0,
                         self.kept_obstacles.ctypes.data, -1, self._u_prev.ctypes.data,
                         self.cull_at.ctypes.data, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
        if culling is not None:
            io = self.io
            io.n_kept, io.cull_margin, io.cull_alpha = 0, culling.margin, culling.alpha
            io.cull_speed_min, io.cull_bound = culling.speed, -1.0  # the first tick chooses
        self._io = ctypes.byref(self.io)
        self._goal = self.io.goal
        self._fn = rows.library.lib.safecoop_planner_tick

    @property
    def iterations(self) -> int:
        return self.io.iterations

    def __call__(self, phi: np.ndarray, nominal: np.ndarray | None = None) -> str:
        """Solve at `phi`; the nominal k_d = gain·(goal − φ) unless `nominal` is given.
        Returns the status ("solved", or why not)."""
        self.rows.phi[:] = phi
        io = self.io
        if nominal is None:
            io.goal = self._goal
        else:
            self.kd[:] = nominal
            io.goal = None
        io.cull_guard = self.rows.guard_excess
        status = self._fn(self._io)
        if status == 5:  # choose the kept obstacles at φ, then solve
            u = self._u_prev
            bound = self.culling.choose(phi, 2.0 * float(np.sqrt(u @ u)), self.rows.guard_excess)
            kept = self.culling.kept
            self.kept_obstacles[:len(kept)] = self._all_obstacles[kept]
            self.cull_at[:] = phi
            io.n_kept, io.cull_bound, io.cull_dropped_gap = len(kept), bound, self.culling.dropped_gap
            status = self._fn(self._io)
        return self.STATUS[status]


class FunctionCall:
    """A preallocated call of one CasADi-generated function by name (dense column-major I/O).

    `inputs[i]` and `outputs[i]` are numpy buffers in the manifest's shapes; write the inputs,
    call, read the outputs (overwritten each call). Sparse outputs are scattered to dense.
    """

    def __init__(self, library: GeneratedLibrary, name: str):
        spec = next((f for f in library.entry["functions"] if f["name"] == name), None)
        if spec is None:
            raise LibraryError(f"{library.name} has no generated function {name!r}")
        self._fn = getattr(library.lib, name)
        self._fn.restype = ctypes.c_int
        self.inputs = [np.zeros(io["shape"][0] * io["shape"][1]) for io in spec["inputs"]]
        self._out_nz = [np.zeros(io["nnz"]) for io in spec["outputs"]]
        self.outputs = [np.zeros(tuple(io["shape"]), order="F") for io in spec["outputs"]]
        self._dense = [io["nnz"] == io["shape"][0] * io["shape"][1] for io in spec["outputs"]]
        work = spec["work"]
        self._arg = (ctypes.c_void_p * max(1, work["sz_arg"]))(*[a.ctypes.data for a in self.inputs])
        res = [o.ctypes.data if dense else nz.ctypes.data
               for o, nz, dense in zip(self.outputs, self._out_nz, self._dense)]
        self._res = (ctypes.c_void_p * max(1, work["sz_res"]))(*res)
        self._iw = (ctypes.c_longlong * max(1, work["sz_iw"]))()
        self._w = (ctypes.c_double * max(1, work["sz_w"]))()
        self._scatter = []
        for k, (io, dense) in enumerate(zip(spec["outputs"], self._dense)):
            if not dense:
                sp = library.entry.get("sparsity", {}).get(f"{name}.{io['name']}")
                if sp is None:
                    raise LibraryError(f"manifest lacks the sparsity of {name}.{io['name']}")
                cols = np.repeat(np.arange(sp["shape"][1]), np.diff(sp["colind"]))
                self._scatter.append((k, np.ravel_multi_index((np.array(sp["row"], dtype=int), cols),
                                                              sp["shape"], order="F")))

    def __call__(self) -> list[np.ndarray]:
        if self._fn(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise LibraryError("a generated function reported an error")
        for k, flat in self._scatter:
            self.outputs[k].reshape(-1, order="F")[flat] = self._out_nz[k]
        return self.outputs


def load_robot_library(robot: str = "a1", generated_dir: Path = GENERATED_DIR,
                       build_dir: Path = BUILD_DIR, rebuild: bool = True) -> GeneratedLibrary:
    """The full-order library of `robot` (`safecoop_<robot>`; its manifest entry's `robot`
    holds the SRB properties Pinocchio computed from the URDF)."""
    name = f"safecoop_{robot}"
    if name not in _read_manifest(generated_dir)["libraries"]:
        raise LibraryError(f"generated/ has no library for robot {robot!r}: run "
                           f"`safecoop generate --robot {robot}`")
    library = load_library(name, generated_dir, build_dir, rebuild)
    for suffix, n_args in (("terms", 11), ("dynamics", 4)):
        fn = getattr(library.lib, f"{name}_{suffix}")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_void_p] * n_args
    return library


class RobotTerms:
    """One call of `safecoop_<robot>_terms` with preallocated outputs (column-major numpy views)."""

    def __init__(self, library: GeneratedLibrary):
        self.q, self.v = np.zeros(19), np.zeros(18)
        self.D = np.zeros((18, 18), order="F")
        self.H = np.zeros(18)
        self.p_feet = np.zeros(12)
        self.J_feet = np.zeros((12, 18), order="F")
        self.Jdot_v_feet = np.zeros(12)
        self.c = np.zeros(3)
        self.J_c = np.zeros((3, 18), order="F")
        self.Jdot_v_c = np.zeros(3)
        self.R = np.zeros((3, 3), order="F")
        self._fn = getattr(library.lib, f"{library.name}_terms")
        self._dyn = getattr(library.lib, f"{library.name}_dynamics")
        self._dyn_args = (self.q.ctypes.data, self.v.ctypes.data, self.D.ctypes.data, self.H.ctypes.data)
        self._args = tuple(a.ctypes.data for a in (self.q, self.v, self.D, self.H, self.p_feet,
                                                    self.J_feet, self.Jdot_v_feet, self.c, self.J_c,
                                                    self.Jdot_v_c, self.R))
        self._name = library.name
        self.library = library

    def __call__(self, q: np.ndarray, v: np.ndarray) -> "RobotTerms":
        self.q[:] = q
        self.v[:] = v
        if self._fn(*self._args) != 0:
            raise LibraryError(f"{self._name}_terms failed")
        return self

    def dynamics(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """D(q), H(q, v) only (into self.D, self.H)."""
        self.q[:] = q
        self.v[:] = v
        if self._dyn(*self._dyn_args) != 0:
            raise LibraryError(f"{self._name}_dynamics failed")
        return self.D, self.H
