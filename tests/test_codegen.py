"""Generated C against its symbolic CasADi source; determinism; staleness detection; build."""

import ctypes
import hashlib
import json
import shutil

import casadi as ca
import numpy as np
import pytest

from safecoop.codegen import build, emitter, planner_model
from safecoop.codegen.paths import GENERATED_DIR
from safecoop.runtime.library import LibraryError, RowsCall, load_planner_library

REL_TOL = 1e-12


def _random_phi(rng):
    p2 = rng.uniform(-3, 3, 2)
    th = rng.uniform(-np.pi, np.pi)
    return np.concatenate([p2 + rng.uniform(0.5, 1.5) * np.array([np.cos(th), np.sin(th)]), p2])


def _call_generated(lib, f: ca.Function, inputs):
    """Call the CasADi-generated C function `f.name()` in the library through its raw API."""
    fn = getattr(lib.lib, f.name())
    fn.restype = ctypes.c_int
    args = [np.ascontiguousarray(np.asarray(x, dtype=float).ravel(order="F")) for x in inputs]
    outs = [np.zeros(f.sparsity_out(i).nnz()) for i in range(f.n_out())]
    arg = (ctypes.c_void_p * max(1, f.sz_arg()))(*[a.ctypes.data for a in args])
    res = (ctypes.c_void_p * max(1, f.sz_res()))(*[o.ctypes.data for o in outs])
    iw = (ctypes.c_longlong * max(1, f.sz_iw()))()
    w = (ctypes.c_double * max(1, f.sz_w()))()
    assert fn(arg, res, iw, w, 0) == 0
    return [o.reshape(f.size_out(i), order="F") for i, o in enumerate(outs)]


def _assert_close(actual, expected):
    scale = np.maximum(1.0, np.abs(expected))
    assert np.all(np.abs(actual - expected) <= REL_TOL * scale), np.max(np.abs(actual - expected) / scale)


def test_generated_functions_equal_casadi(library, rng):
    functions = planner_model.build_functions(library.eta)
    for f in functions:
        for _ in range(200):
            phi = _random_phi(rng)
            if f.name() == "cbf_obstacle":
                inputs = [phi, [*rng.uniform(-3, 3, 2), rng.uniform(0.05, 1.0)]]
            elif f.name() == "cbf_rod":
                inputs = [phi, [rng.uniform(0.2, 4.0), rng.uniform(1e-6, 1e-2)]]
            else:
                inputs = [phi, [rng.uniform(0.2, 4.0), rng.uniform(1e-6, 1e-2), rng.uniform(1, 100),
                                rng.uniform(1e-3, 1e-2), rng.uniform(0.1, 1.0)]]
            symbolic = [np.asarray(v) for v in f(*inputs)]
            generated = _call_generated(library, f, inputs)
            for got, want in zip(generated, symbolic):
                _assert_close(got, want)


@pytest.mark.parametrize("sampled", [False, True])
def test_glue_rows_equal_casadi_assembly(library, rng, sampled):
    """safecoop_planner_rows = the rows assembled in Python from the CasADi functions."""
    f_obs, f_rod, f_sampled = planner_model.build_functions(library.eta)
    for _ in range(50):
        n_obs = int(rng.integers(0, 6))
        obstacles = np.column_stack([rng.uniform(-3, 3, (n_obs, 2)), rng.uniform(0.1, 0.8, n_obs)])
        gains = np.array([rng.uniform(0.01, 1), rng.uniform(0.01, 1), rng.uniform(10, 100), 1.0,
                          5e-5, 0.005, rng.uniform(0.1, 1.0), rng.uniform(0.0, 0.1), rng.uniform(0.0, 0.1)])
        call = RowsCall(library, obstacles, gains, sampled)
        phi = _random_phi(rng)
        call(phi)
        G, b, h = [], [], []
        for ob in obstacles:
            # the rows guard R = √((r + margin)² + rod_gap²); h is reported for r
            guarded = [ob[0], ob[1], np.hypot(ob[2] + gains[7], gains[8])]
            hz, J = (np.asarray(v) for v in f_obs(phi, guarded))
            alpha = np.r_[gains[0], gains[0], np.full(library.eta, gains[1])]
            G.append(-J), b.append(alpha * hz.ravel()), h.append(np.asarray(f_obs(phi, ob)[0]).ravel())
        hr, Jr = (np.asarray(v) for v in f_rod(phi, gains[3:5]))
        h.append(hr.ravel())
        if sampled:
            Gs, bs = (np.asarray(v) for v in f_sampled(phi, [gains[3], gains[4], gains[2], gains[5], gains[6]]))
            G.append(Gs), b.append(bs.ravel())
        else:
            G.append(-Jr), b.append(gains[2] * hr.ravel())
        _assert_close(call.G, np.vstack(G))
        _assert_close(call.b, np.concatenate(b))
        _assert_close(call.h, np.concatenate(h))
        assert call.G.flags.f_contiguous


def test_render_is_deterministic_and_matches_committed_files():
    first, second = emitter.render(), emitter.render()
    assert first == second
    assert emitter.stale_files(GENERATED_DIR) == [], "generated/ is stale: run `safecoop generate`"
    for name, text in first.items():
        assert "{{" not in text and "{%" not in text, name


def test_manifest_describes_functions_layouts_and_hash():
    manifest = json.loads((GENERATED_DIR / "manifest.json").read_text())
    options = emitter.GenerationOptions(eta=manifest["options"]["eta"], robots=tuple(manifest["options"]["robots"]))
    libraries = emitter.libraries(options)
    assert set(manifest["libraries"]) == {lib.name for lib in libraries}
    assert {"safecoop_a1", "safecoop_go1", "safecoop_go2"} <= set(manifest["libraries"])
    for library in libraries:
        entry = manifest["libraries"][library.name]
        assert entry["model_hash"] == emitter.model_hash(library, options, entry.get("robot"))
        for name, digest in entry["files"].items():
            assert hashlib.sha256((GENERATED_DIR / name).read_bytes()).hexdigest() == digest, name
    planner = manifest["libraries"]["safecoop_planner"]
    assert [f["name"] for f in planner["functions"]] == ["cbf_obstacle", "cbf_rod", "rod_rows_sampled"]
    eta = manifest["options"]["eta"]
    assert planner["functions"][0]["outputs"][1]["shape"] == [2 + eta, 4]
    assert planner["layouts"]["phi"] == ["x1", "y1", "x2", "y2"]
    assert len(planner["layouts"]["obstacle_rows"]) == 2 + eta


def test_check_names_stale_and_foreign_files(tmp_path):
    out = tmp_path / "generated"
    emitter.generate(out)
    assert emitter.stale_files(out) == []
    assert emitter.generate(out) == []  # regenerating unchanged models changes nothing
    (out / "planner_cbf.c").write_text((out / "planner_cbf.c").read_text() + "/* edit */\n")
    (out / "manifest.json").unlink()
    (out / "stray.c").write_text("int x;\n")
    assert emitter.stale_files(out) == ["manifest.json", "planner_cbf.c", "stray.c"]


def test_eta_is_a_generation_time_option(tmp_path):
    out, build_dir = tmp_path / "generated", tmp_path / "build"
    emitter.generate(out, emitter.GenerationOptions(eta=2))
    lib = load_planner_library(out, build_dir)
    assert lib.eta == 2 and lib.rows_per_obstacle == 4
    assert lib.n_rows(3, False) == 3 * 4 + 2
    # every summary checks the rod points of the library the run used (η = 2 here, not 4)
    from safecoop.models import scenario as scenarios
    from safecoop.runtime import layered, simulate
    from safecoop.runtime.planner import Planner

    import reference as ref
    s = scenarios.load("paper-4")
    planar = simulate.summary(simulate.run(s, 20.0, planner=Planner(s, lib)))
    run = layered.run(s, 2.0, planner=Planner(s, lib))
    srb = layered.summary(run)
    phi = run.mounts[:, :, :2].reshape(len(run.t), 4)
    for eta, expect in ((2, True), (4, False)):
        h = ref.trajectory_obstacle_h(phi, s.obstacle_array(), eta)
        assert bool(srb["min_coordination_h_actual"] == pytest.approx(h[:, :, 2:].min(), abs=1e-12)) is expect
    assert run.eta == 2 and planar["min_coordination_h"] > 0
    with pytest.raises(ValueError):
        emitter.GenerationOptions(eta=-1)


def test_stale_library_is_rebuilt_or_reported(tmp_path):
    gen, build_dir = tmp_path / "generated", tmp_path / "build"
    shutil.copytree(GENERATED_DIR, gen)
    with pytest.raises(LibraryError, match="safecoop build"):
        load_planner_library(gen, build_dir, rebuild=False)
    lib = load_planner_library(gen, build_dir)  # builds on demand
    assert lib.path.exists()
    assert build.built_hash(lib.path) == lib.entry["model_hash"]
    # A manifest from another model makes the built library stale.
    manifest = json.loads((gen / "manifest.json").read_text())
    manifest["libraries"]["safecoop_planner"]["model_hash"] = "0" * 64
    (gen / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(LibraryError, match="safecoop build"):
        load_planner_library(gen, build_dir, rebuild=False)


def test_build_is_strict_about_warnings(tmp_path):
    assert {"-Wall", "-Wextra", "-Werror"} <= set(build.CFLAGS)
    gen = tmp_path / "generated"
    shutil.copytree(GENERATED_DIR, gen)
    glue = gen / "safecoop_planner.c"
    glue.write_text(glue.read_text() + "\nstatic int unused_helper(int a) { return a; }\n")
    with pytest.raises(build.BuildError, match="unused"):
        build.build(gen, tmp_path / "build")


def test_generation_options_choose_the_robot_libraries():
    only_a1 = emitter.GenerationOptions(robots=("a1",))
    assert [lib.name for lib in emitter.libraries(only_a1)] == ["safecoop_planner", "safecoop_srb", "safecoop_a1"]
    assert emitter.GenerationOptions(robots=("go2", "a1", "go2")).robots == ("a1", "go2")
    with pytest.raises(Exception, match="'spot' is not allowed"):
        emitter.GenerationOptions(robots=("spot",))
    manifest = json.loads((GENERATED_DIR / "manifest.json").read_text())
    assert manifest["options"]["robots"] == ["a1", "go1", "go2"]
    go2 = manifest["libraries"]["safecoop_go2"]
    assert go2["robot"]["mass"] == pytest.approx(16.085, abs=1e-6)
    assert [f["name"] for f in go2["functions"]] == ["go2_dynamics", "go2_feet", "go2_com", "go2_rnea", "go2_all_terms"]
