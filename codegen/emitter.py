"""Emit `generated/` from the symbolic models: CasADi C + jinja2 glue + manifest.json.

Each library (the planner's CBFs, the SRB dynamics, one full-order library per robot of
`GenerationOptions.robots`) goes through the same stages in
`render`: build its CasADi functions, emit them with `casadi.CodeGenerator`, render its glue
templates, describe it in the manifest. Output is a pure function of the model sources, the
templates, the generation-time options and the CasADi version (no dates), so regenerating
unchanged models gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import jinja2

from safecoop.models import robot as robots
from safecoop.models.world import GRAVITY

from . import planner_model, robot_model, robot_properties, srb_model
from .paths import GENERATED_DIR, TEMPLATE_DIR

GENERATOR_VERSION = 3
MANIFEST = "manifest.json"
PLANNER_GAINS = ["alpha_agent", "alpha_co", "alpha_hc", "psi", "eps", "dt", "w_max", "obstacle_margin", "rod_gap"]
MPC_HORIZON_MAX = 32  # the SRB glue linearizes at most this many steps per call
DEFAULT_ROBOTS = ("a1", "go1", "go2")


@dataclass(frozen=True)
class GenerationOptions:
    """Generation-time choices (everything else is a runtime parameter)."""

    eta: int = planner_model.DEFAULT_ETA  # interior rod points carrying a coordination CBF
    robots: tuple = DEFAULT_ROBOTS  # robots of models/robots/ with a full-order library

    def __post_init__(self):
        if not (isinstance(self.eta, int) and 0 <= self.eta <= 64):
            raise ValueError(f"eta must be an integer in 0..64, got {self.eta!r}")
        if not self.robots or any(not isinstance(r, str) for r in self.robots):
            raise ValueError(f"robots must be a non-empty list of names, got {self.robots!r}")
        object.__setattr__(self, "robots", tuple(sorted(set(self.robots))))
        for name in self.robots:
            robots.load(name)  # a clear error for an unknown robot

    def manifest(self) -> dict:
        return {"eta": self.eta, "robots": list(self.robots)}


@dataclass(frozen=True)
class Library:
    """One generated library: its model, CasADi source, glue templates and manifest extras."""

    name: str
    model: object  # the codegen module defining it (hashed)
    casadi_source: str
    build_functions: Callable[[GenerationOptions], list]
    context: Callable[[list, GenerationOptions], dict]  # template context and manifest layouts
    data: Callable[[], dict] | None = None  # model data (e.g. from the URDF): hashed, in manifest
    template_stem: str | None = None  # glue templates `<stem>.h.j2`, `<stem>.c.j2` (default: name)
    template_context: dict | None = None  # extra template variables (hashed)

    @property
    def templates(self) -> tuple[str, str]:
        stem = self.template_stem or self.name
        return (f"{stem}.h.j2", f"{stem}.c.j2")

    def output_name(self, template: str) -> str:
        """`safecoop_robot.c.j2` → `safecoop_go1.c` for the robot library `safecoop_go1`."""
        return template[:-3].replace(self.template_stem or self.name, self.name)


def _planner_context(functions, options):
    rows = {
        "obstacle_rows": ["h_agent1", "h_agent2"] + [f"h_co{c}" for c in range(1, options.eta + 1)],
        "rod_rows_plain": ["h_hc1", "h_hc2"],
        "rod_rows_sampled": ["h_hc1", "h_hc2_margin", "tangential_pos", "tangential_neg"],
    }
    layouts = {"phi": planner_model.PHI_LAYOUT, "obstacle": planner_model.OBSTACLE_LAYOUT,
               "rod": planner_model.ROD_LAYOUT, "sampled": planner_model.SAMPLED_LAYOUT,
               "gains": PLANNER_GAINS, **rows}
    template = {"eta": options.eta, "rows_per_obstacle": 2 + options.eta,
                "phi_layout": planner_model.PHI_LAYOUT,
                "obstacle_layout": planner_model.OBSTACLE_LAYOUT, "gains_layout": PLANNER_GAINS,
                "max_jac": max(f.sparsity_out(i).numel() for f in functions for i in range(f.n_out())),
                **rows}
    extra = {"options": {"eta": options.eta},
             "coordination_weights": planner_model.coordination_weights(options.eta)}
    return template, layouts, extra


def _srb_context(functions, options):
    by_name = {f.name(): f for f in functions}

    def segments(f, names):
        """Where each sparse output of `f` lands in one step's flat value block."""
        out, offset = [], 0
        for name in names:
            nnz = f.sparsity_out(name).nnz()
            out.append({"name": name, "index": f.index_out(name), "offset": offset, "nnz": nnz})
            offset += nnz
        return out, offset

    pair = by_name["srb_pair_discrete"]
    single = by_name["srb_single_discrete"]
    pair_vals, pair_step = segments(pair, ["A", "B", "C", "Lx", "Lf", "Llam"])
    pair_rhs, pair_rhs_step = segments(pair, ["e", "beta"])
    single_vals, single_step = segments(single, ["A", "B"])
    single_rhs, single_rhs_step = segments(single, ["e"])
    agent = srb_model.AGENT_STATE
    layouts = {
        "agent_state": agent,
        "pair_state": [f"a1.{s}" for s in agent] + [f"a2.{s}" for s in agent],
        "feet": [f"{leg}.{c}" for leg in srb_model.LEGS for c in "xyz"],
        "legs": srb_model.LEGS,
        "params": srb_model.PARAMS,
        "R_op": "per agent, 3x3 column-major (numpy order='F')",
        "pair_step_values": pair_vals, "pair_step_rhs": pair_rhs,
        "single_step_values": single_vals, "single_step_rhs": single_rhs,
    }
    template = {"pair_vals": pair_vals, "pair_step": pair_step, "pair_rhs": pair_rhs,
                "pair_rhs_step": pair_rhs_step, "single_vals": single_vals,
                "single_step": single_step, "single_rhs": single_rhs,
                "single_rhs_step": single_rhs_step, "horizon_max": MPC_HORIZON_MAX,
                "n_params": srb_model.N_PARAMS, "params_layout": srb_model.PARAMS,
                "pair_n_res": pair.n_out(), "single_n_res": single.n_out()}
    patterns = {}
    for f in functions:
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            patterns[f"{f.name()}.{f.name_out(i)}"] = {
                "shape": [sp.size1(), sp.size2()], "colind": list(sp.colind()), "row": list(sp.row())}

    def mpc_variant(kind, f, vals, step_values, rhs, step_rhs, n_agents):
        """The MPC tick's view of one step: dimensions, patterns and offsets of its outputs."""
        segments = {s["name"]: s for s in vals + rhs}
        offsets = [segments[name]["offset"] if name in segments else 0
                   for name in ("A", "B", "C", "Lx", "Lf", "Llam", "e", "beta")]
        return {"kind": kind, "nx": 12 * n_agents, "nf": 12 * n_agents, "nl": n_agents - 1,
                "legs": 4 * n_agents, "step_values": step_values, "step_rhs": step_rhs,
                "patterns": {name: patterns[f"{f.name()}.{name}"] for name in segments},
                "offsets": offsets}

    template["mpc_variants"] = [
        mpc_variant("pair", pair, pair_vals, pair_step, pair_rhs, pair_rhs_step, 2),
        mpc_variant("single", single, single_vals, single_step, single_rhs, single_rhs_step, 1)]
    return template, layouts, {"sparsity": patterns, "horizon_max": MPC_HORIZON_MAX}


def _robot_context(functions, options):
    layouts = {
        "q": ["base_x", "base_y", "base_z", "quat_x", "quat_y", "quat_z", "quat_w"]
             + [f"{leg}_{part}" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")],
        "v": ["base_vx", "base_vy", "base_vz", "base_wx", "base_wy", "base_wz"]
             + [f"{leg}_{part}" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")],
        "v_frame": "base linear and angular velocity in the base frame (Pinocchio's free flyer)",
        "feet": [f"{leg}.{c}" for leg in ("FL", "FR", "RL", "RR") for c in "xyz"],
    }
    return {}, layouts, {}


def _robot_library(name: str) -> Library:
    robot = robots.load(name)
    return Library(robot.library, robot_model, f"{name}_terms.c",
                   lambda o: robot_model.build_functions(robot), _robot_context,
                   lambda: robot_properties.srb_properties(robot), template_stem="safecoop_robot",
                   template_context={"robot": name, "robot_title": name.upper(), "gravity": repr(GRAVITY)})


def libraries(options: GenerationOptions) -> list[Library]:
    """Every library `generated/` holds under these options."""
    return [
        Library("safecoop_planner", planner_model, "planner_cbf.c",
                lambda o: planner_model.build_functions(o.eta), _planner_context),
        Library("safecoop_srb", srb_model, "srb_dynamics.c",
                lambda o: srb_model.build_functions(), _srb_context),
        *(_robot_library(name) for name in options.robots),
    ]


def model_hash(library: Library, options: GenerationOptions, data: dict | None = None) -> str:
    """sha256 over the model definition and data, the emitter, the templates, the options and
    the CasADi version."""
    digest = hashlib.sha256()
    if data is not None:
        digest.update(json.dumps(data, sort_keys=True).encode())
    if library.template_context:
        digest.update(json.dumps(library.template_context, sort_keys=True).encode())
    partials = sorted(TEMPLATE_DIR.glob("_*.j2"))  # shared pieces every library's glue includes
    sources = [Path(library.model.__file__), Path(__file__)] + [TEMPLATE_DIR / t for t in library.templates]
    for path in sources + partials:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    digest.update(json.dumps({"eta": options.eta, "casadi": ca.__version__,
                              "generator": GENERATOR_VERSION}, sort_keys=True).encode())
    return digest.hexdigest()


def _function_spec(f: ca.Function) -> dict:
    def shapes(n, name, sparsity):
        return [{"name": name(i), "shape": [sparsity(i).size1(), sparsity(i).size2()],
                 "nnz": sparsity(i).nnz()} for i in range(n)]

    return {
        "name": f.name(),
        "inputs": shapes(f.n_in(), f.name_in, f.sparsity_in),
        "outputs": shapes(f.n_out(), f.name_out, f.sparsity_out),
        "storage": "column-major nonzeros (dense where nnz = rows x cols)",
        "work": {"sz_arg": f.sz_arg(), "sz_res": f.sz_res(), "sz_iw": f.sz_iw(), "sz_w": f.sz_w()},
    }


def _emit_casadi(source: str, functions: list) -> dict:
    prefix = Path(source).stem + "_"
    cg = ca.CodeGenerator(source, {"with_header": True, "prefix": prefix})
    for f in functions:
        cg.add(f)
    with tempfile.TemporaryDirectory() as tmp:
        cg.generate(tmp + "/")
        return {p.name: p.read_text() for p in sorted(Path(tmp).iterdir())}


def _render_library(env: jinja2.Environment, library: Library, options: GenerationOptions):
    functions = library.build_functions(options)
    data = library.data() if library.data else None
    digest = model_hash(library, options, data)
    template_ctx, layouts, extra = library.context(functions, options)
    files = _emit_casadi(library.casadi_source, functions)
    context = {
        "library": library.name, "model_source": f"codegen/{Path(library.model.__file__).name}",
        "model_hash": digest, "casadi_source": library.casadi_source,
        "max_iw": max(1, *(f.sz_iw() for f in functions)),
        "max_w": max(1, *(f.sz_w() for f in functions)),
        "max_arg": max(f.sz_arg() for f in functions),
        "max_res": max(f.sz_res() for f in functions),
        **template_ctx,
        **(library.template_context or {}),
    }
    for template in library.templates:
        text = env.get_template(template).render(context)
        if "{{" in text or "{%" in text:
            raise RuntimeError(f"template {template} left unrendered jinja2 markup")
        files[library.output_name(template)] = text
    header, source = (library.output_name(t) for t in library.templates)
    entry = {
        "model_hash": digest,
        "model_source": context["model_source"],
        "layouts": layouts,
        "functions": [_function_spec(f) for f in functions],
        "glue": {"source": source, "header": header},
        "files": {name: hashlib.sha256(text.encode()).hexdigest() for name, text in sorted(files.items())},
        **extra,
    }
    if data is not None:
        entry["robot"] = data
    return files, entry


def render(options: GenerationOptions | None = None) -> dict[str, str]:
    """All files of `generated/`, name → text, without touching the disk."""
    options = options or GenerationOptions()
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATE_DIR),
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    files, entries = {}, {}
    for library in libraries(options):
        lib_files, entries[library.name] = _render_library(env, library, options)
        files.update(lib_files)
    manifest = {"generator_version": GENERATOR_VERSION, "casadi_version": ca.__version__,
                "options": options.manifest(), "libraries": entries}
    files[MANIFEST] = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    return files


def generate(out_dir: Path = GENERATED_DIR, options: GenerationOptions | None = None) -> list[str]:
    """Write `generated/`; returns the names of the files that changed (unchanged ones keep
    their bytes and mtimes)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    changed = []
    for name, text in render(options).items():
        path = out_dir / name
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            changed.append(name)
    return changed


def stale_files(out_dir: Path = GENERATED_DIR, options: GenerationOptions | None = None) -> list[str]:
    """Files of `out_dir` that differ from, are missing from, or are not in a fresh render."""
    files = render(options)
    stale = [name for name, text in files.items()
             if not (out_dir / name).exists() or (out_dir / name).read_text() != text]
    extra = [p.name for p in out_dir.glob("*") if p.is_file() and p.name not in files]
    return sorted(stale + extra)


def options_from_manifest(out_dir: Path = GENERATED_DIR) -> GenerationOptions:
    """The options `generated/` was made with, so `--check` compares like with like."""
    path = out_dir / MANIFEST
    if not path.exists():
        return GenerationOptions()
    options = json.loads(path.read_text())["options"]
    return GenerationOptions(eta=options["eta"], robots=tuple(options.get("robots", DEFAULT_ROBOTS)))
