"""Emit `generated/` from the symbolic models: CasADi C + jinja2 glue + manifest.json.

`generate()` reads as its stages: build the CasADi functions, emit them with
`casadi.CodeGenerator`, render the glue templates, write the manifest. Output is a pure
function of the model sources, the templates, the generation-time options and the CasADi
version (no dates), so regenerating unchanged models gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import jinja2

from . import planner_model
from .paths import GENERATED_DIR, TEMPLATE_DIR

GENERATOR_VERSION = 1
CASADI_SOURCE = "planner_cbf.c"
GLUE_SOURCE = "safecoop_planner.c"
GLUE_HEADER = "safecoop_planner.h"
MANIFEST = "manifest.json"
GAINS_LAYOUT = ["alpha_agent", "alpha_co", "alpha_hc", "psi", "eps", "dt", "w_max"]


@dataclass(frozen=True)
class GenerationOptions:
    """Generation-time choices (everything else is a runtime parameter)."""

    eta: int = planner_model.DEFAULT_ETA  # interior rod points carrying a coordination CBF

    def __post_init__(self):
        if not (isinstance(self.eta, int) and 0 <= self.eta <= 64):
            raise ValueError(f"eta must be an integer in 0..64, got {self.eta!r}")


def model_hash(options: GenerationOptions) -> str:
    """sha256 over the model definition, the templates, the options and the CasADi version."""
    digest = hashlib.sha256()
    sources = [Path(planner_model.__file__), Path(__file__)] + sorted(TEMPLATE_DIR.glob("*.j2"))
    for path in sources:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    digest.update(json.dumps({"eta": options.eta, "casadi": ca.__version__,
                              "generator": GENERATOR_VERSION}, sort_keys=True).encode())
    return digest.hexdigest()


def _function_spec(f: ca.Function) -> dict:
    def shapes(n, name, sparsity):
        return [{"name": name(i), "shape": [sparsity(i).size1(), sparsity(i).size2()]}
                for i in range(n)]

    return {
        "name": f.name(),
        "inputs": shapes(f.n_in(), f.name_in, f.sparsity_in),
        "outputs": shapes(f.n_out(), f.name_out, f.sparsity_out),
        "storage": "column-major, dense",
        "work": {"sz_arg": f.sz_arg(), "sz_res": f.sz_res(), "sz_iw": f.sz_iw(), "sz_w": f.sz_w()},
    }


def _row_layouts(eta: int) -> dict:
    per_obstacle = ["h_agent1", "h_agent2"] + [f"h_co{c}" for c in range(1, eta + 1)]
    return {
        "obstacle_rows": per_obstacle,
        "rod_rows_plain": ["h_hc1", "h_hc2"],
        "rod_rows_sampled": ["h_hc1", "h_hc2_margin", "tangential_pos", "tangential_neg"],
    }


def _render_glue(functions: list[ca.Function], options: GenerationOptions, digest: str) -> dict:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATE_DIR),
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    rows = _row_layouts(options.eta)
    context = {
        "model_source": "codegen/planner_model.py",
        "model_hash": digest,
        "casadi_source": CASADI_SOURCE,
        "eta": options.eta,
        "rows_per_obstacle": 2 + options.eta,
        "phi_layout": planner_model.PHI_LAYOUT,
        "obstacle_layout": planner_model.OBSTACLE_LAYOUT,
        "gains_layout": GAINS_LAYOUT,
        "max_iw": max(1, *(f.sz_iw() for f in functions)),
        "max_w": max(1, *(f.sz_w() for f in functions)),
        "max_arg": max(f.sz_arg() for f in functions),
        "max_res": max(f.sz_res() for f in functions),
        "max_jac": max(f.sparsity_out(i).numel() for f in functions for i in range(f.n_out())),
        **rows,
    }
    out = {}
    for name in (GLUE_HEADER, GLUE_SOURCE):
        text = env.get_template(name + ".j2").render(context)
        if "{{" in text or "{%" in text:
            raise RuntimeError(f"template {name}.j2 left unrendered jinja2 markup")
        out[name] = text
    return out


def _emit_casadi(functions: list[ca.Function]) -> dict:
    cg = ca.CodeGenerator(CASADI_SOURCE, {"with_header": True, "prefix": "safecoop_"})
    for f in functions:
        cg.add(f)
    with tempfile.TemporaryDirectory() as tmp:
        cg.generate(tmp + "/")
        return {p.name: p.read_text() for p in sorted(Path(tmp).iterdir())}


def _manifest(functions, options: GenerationOptions, digest: str, files: dict) -> str:
    manifest = {
        "library": "safecoop_planner",
        "model_hash": digest,
        "generator_version": GENERATOR_VERSION,
        "casadi_version": ca.__version__,
        "options": {"eta": options.eta},
        "coordination_weights": planner_model.coordination_weights(options.eta),
        "layouts": {
            "phi": planner_model.PHI_LAYOUT,
            "obstacle": planner_model.OBSTACLE_LAYOUT,
            "rod": planner_model.ROD_LAYOUT,
            "sampled": planner_model.SAMPLED_LAYOUT,
            "gains": GAINS_LAYOUT,
            **_row_layouts(options.eta),
        },
        "functions": [_function_spec(f) for f in functions],
        "glue": {
            "source": GLUE_SOURCE,
            "header": GLUE_HEADER,
            "api": ["safecoop_planner_model_hash", "safecoop_planner_n_rows",
                    "safecoop_planner_rows"],
        },
        "files": {name: hashlib.sha256(text.encode()).hexdigest()
                  for name, text in sorted(files.items())},
    }
    return json.dumps(manifest, indent=2, sort_keys=True) + "\n"


def render(options: GenerationOptions | None = None) -> dict[str, str]:
    """All files of `generated/`, name → text, without touching the disk."""
    options = options or GenerationOptions()
    digest = model_hash(options)
    functions = planner_model.build_functions(options.eta)
    files = _emit_casadi(functions)
    files.update(_render_glue(functions, options, digest))
    files[MANIFEST] = _manifest(functions, options, digest, files)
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
    known = set(files) | {".gitignore", "README.md"}
    extra = [p.name for p in out_dir.glob("*") if p.is_file() and p.name not in known]
    return sorted(stale + extra)


def options_from_manifest(out_dir: Path = GENERATED_DIR) -> GenerationOptions:
    """The options `generated/` was made with, so `--check` compares like with like."""
    path = out_dir / MANIFEST
    if not path.exists():
        return GenerationOptions()
    return GenerationOptions(**json.loads(path.read_text())["options"])
