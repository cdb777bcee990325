"""The import rules of ../shared/DESIGN.md, read from the source (every import statement, the
ones inside functions too), so that a sideways import fails here rather than in a review:

* `runtime/` never imports casadi or pinocchio, nor the codegen modules that do (all but
  `codegen.build`, the C compiler step, and `codegen.paths`): a user runs controllers without
  them; only `app/`'s commands that regenerate (`generate`) or compare with the symbolic
  source (`bench`'s baselines) import them, inside those commands;
* `models/` imports numpy and the standard library only, nothing of safecoop but `models/`;
  `codegen/` never imports `runtime/` (what is generated cannot depend on what runs it);
* nothing below `runtime/app/` imports `runtime/app/`;
* a controller or a stack never imports a backend (but the protocol, `backends.base`), a
  backend never imports a stack; the robots' path never imports the twin;
* layers, stacks and backends never import a run module (a whole run of some plant).

`KNOWN` would list imports against these rules that the code still has (none today: issue 24
removed the last); an entry that no longer exists fails the test too, so the list only shrinks."""

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"codegen": "safecoop.codegen", "runtime": "safecoop.runtime", "models": "safecoop.models"}
RUN_MODULES = {f"safecoop.runtime.{m}" for m in
               ("cooperative", "formation_mujoco", "walk", "layered", "simulate", "formation")}
STDLIB = set(sys.stdlib_module_names)
C_BUILD = {"safecoop.codegen", "safecoop.codegen.build", "safecoop.codegen.paths"}  # no CasADi in them

KNOWN: set[tuple[str, str]] = set()  # (importing module, imported module) against the rules today: none


def modules():
    """(module name, path) of every Python file of the three packages."""
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join((package, *parts)), path


def imports(module: str, path: Path) -> set[str]:
    """Every module `module`'s source imports, absolute; `from X import name` gives X.name when
    X.name is a module of ours (a submodule), else X."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                found.add(sub if sub in OURS else source)
    return found


OURS = {name for name, _ in modules()}


CONTROLLERS = {f"safecoop.runtime.{m}" for m in  # the layers and what they are built of
               ("planner", "mpc", "wbc", "estimation", "async_mpc", "locomotion", "gait", "disturbance",
                "margins", "rest", "pose_fix", "formation_srb", "srb", "qp", "deadlock", "culling",
                "clearance", "consistency", "fault_policy", "rod_path", "formation_path", "library")}


def violations(module: str, imported: str) -> list[str]:
    """The rules (module docstring) that `module` importing `imported` breaks."""
    top = imported.split(".")[0]
    runtime, app = module.startswith("safecoop.runtime"), module.startswith("safecoop.runtime.app")
    is_backend = module.startswith("safecoop.runtime.backends")
    is_controller = module in CONTROLLERS or module.startswith("safecoop.runtime.stacks")
    runs_things = app or module in RUN_MODULES or module == "safecoop.runtime.backends.twin"
    rules = {
        "runtime imports casadi or pinocchio": runtime and not app and (top in ("casadi", "pinocchio") or (
            imported.startswith("safecoop.codegen") and imported not in C_BUILD)),
        "models imports beyond numpy": module.startswith("safecoop.models") and not (
            top in STDLIB or top == "numpy" or imported.startswith("safecoop.models")),
        "codegen imports runtime": module.startswith("safecoop.codegen") and imported.startswith("safecoop.runtime"),
        "below app/ imports app/": runtime and not app and imported.startswith("safecoop.runtime.app"),
        "a backend imports a stack": is_backend and imported.startswith("safecoop.runtime.stacks"),
        "a controller or stack imports a backend": is_controller and imported.startswith("safecoop.runtime.backends")
        and imported != "safecoop.runtime.backends.base",
        "the robots' path imports the twin": runtime and not runs_things
        and imported == "safecoop.runtime.backends.twin",
        "below the runs imports a run module": runtime and not runs_things and imported in RUN_MODULES,
    }
    return [rule for rule, broken in rules.items() if broken]


def test_imports_keep_to_the_layers():
    found = {(m, i): violations(m, i) for m, path in modules() for i in imports(m, path)}
    broken = {pair: rules for pair, rules in found.items() if rules}
    new = sorted(f"{m} imports {i}: {', '.join(rules)}" for (m, i), rules in broken.items() if (m, i) not in KNOWN)
    assert not new, "\n".join(new)
    stale = sorted(KNOWN - set(broken))
    assert not stale, f"no longer against the rules, remove from KNOWN: {stale}"


def test_the_rules_catch_what_they_name():
    """Each rule fires on an import it names, and not on an allowed one."""
    assert violations("safecoop.runtime.mpc", "casadi")
    assert violations("safecoop.runtime.library", "safecoop.codegen.emitter")
    assert not violations("safecoop.runtime.library", "safecoop.codegen.build")
    assert not violations("safecoop.runtime.estimation", "safecoop.runtime.backends.base")
    assert violations("safecoop.models.scenario", "scipy.stats")
    assert not violations("safecoop.models.scenario", "tomllib")
    assert violations("safecoop.codegen.emitter", "safecoop.runtime.library")
    assert violations("safecoop.runtime.planner", "safecoop.runtime.app.plots")
    assert not violations("safecoop.runtime.app.cli", "safecoop.runtime.app.plots")
    assert violations("safecoop.runtime.backends.twin", "safecoop.runtime.stacks.team")
    assert violations("safecoop.runtime.stacks.team", "safecoop.runtime.backends.twin")
    assert violations("safecoop.runtime.mpc", "safecoop.runtime.cooperative")
    assert not violations("safecoop.runtime.cooperative", "safecoop.runtime.backends.mujoco_backend")


def test_relative_imports_resolve_to_our_modules():
    found = imports("safecoop.runtime.stacks.team", ROOT / "runtime" / "stacks" / "team.py")
    assert "safecoop.runtime.mpc" in found and all(not name.startswith(".") for name in found)
