"""Monte-Carlo safety campaigns on Dask distributed: many randomized runs, one row each.

A campaign (`models/campaign.py`) is `runs` random fields, each run under every formulation of
`compare`. Each (run, formulation) is one task on a Dask cluster: a `LocalCluster` of K worker
processes (one thread each) by default, or an existing scheduler. A worker keeps the compiled
planner library it loaded for every later task (`_planner_library`).

Rows are keyed by a hash of (the spec's content, the run's seed, the formulation, the commit), and
`runs.csv` gets each row as it completes: an interrupted campaign resumes where it stopped, and a
finished one reruns nothing but the rows that raised (an error may be the machine's). `runs` is
not in the key: raising it adds runs and keeps the rows there are. A row is judged on its sampled trajectory (the planar plant's, the
SRB plant's COM-based mounts, or MuJoCo's true mounts):

    success = at the goal  ∧  min h > 0 for the agents and for the whole rod  ∧  rod length in
              its band (planner runs)  ∧  nobody fell (MuJoCo runs)  ∧  the run did not raise

The rod's band [√((1−ε)ψ), √((1+ε)ψ)] is judged to the accuracy the planner's QP is accepted at:
a primal residual of 1e-7 in the rod rows' units (m², h = (1±ε)ψ − ‖p₁ − p₂‖²) is δ‖p₁ − p₂‖ =
1e-7 / (2L) = 5e-8 m at L = 1 m (`band_tolerance`). A rod resting on its band's edge reads up to
1e-12 m outside it (measured), which is arithmetic, not a violation; `rod_band_excess_m` keeps
how far outside the band each run went, whatever the verdict.

The report gives the success rate with its exact (Clopper–Pearson) 95 % interval,
    [B(α/2; k, n − k + 1), B(1 − α/2; k + 1, n − k)]   (B⁻¹ of the beta distribution, α = 0.05),
the distributions of min h and time to goal, and every failure with a command that reproduces it
(its field is written to `failures/run-NNNN.toml`).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from safecoop.models import campaign as campaigns
from safecoop.models import scenario as scenarios
from safecoop.models.errors import SafecoopError
from safecoop.models.world import GOAL_TOLERANCE, ROBOT_GOAL_TOLERANCE

FIELDS = ("key", "index", "seed", "formulation", "layers", "obstacles", "success", "violation", "reached_goal",
          "goal_error_m", "time_to_goal_s", "min_agent_h_m", "min_whole_rod_h_m", "min_coordination_h_m",
          "est_min_h_m", "rod_in_band", "rod_band_excess_m", "fell", "qp_failures", "deadlocks_detected",
          "deadlocks_resolved", "margin_max_m", "nees_mean", "nees_at", "within_3sigma", "push_max_n", "payload_kg",
          "friction", "draw", "wall_s", "error", "commit")
ROWS = "runs.csv"


def commit() -> str:
    """The checkout's commit, with "+" and a hash of `git diff HEAD` when there are uncommitted
    changes (two different edits are two different codes), or "unknown" outside git. With
    `--scheduler` it is the client's checkout: the workers must run the same one."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        diff = subprocess.run(["git", "-C", str(root), "diff", "HEAD"], capture_output=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + (f"+{hashlib.sha256(diff).hexdigest()[:12]}" if diff else "")


def row_key(spec: campaigns.CampaignSpec, index: int, formulation: str, code: str) -> str:
    blob = json.dumps([spec.as_dict(), spec.run_seed(index), formulation, code], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@functools.cache
def _planner_library():
    from ..library import load_planner_library

    return load_planner_library()


def run_row(spec: campaigns.CampaignSpec, index: int, formulation: str, code: str) -> dict:
    """One (run, formulation): draw its field, run it, judge it (module doc). Never raises: an
    exception becomes the row's `error` (and a failure)."""
    start = time.perf_counter()
    row = _blank_row(spec, index, formulation, code)
    seed = row["seed"]
    try:
        scenario = campaigns.draw(spec, index).with_planner(**scenarios.FORMULATIONS[formulation])
        row["obstacles"] = len(scenario.obstacles)
        row.update(_judged(spec, scenario, index, seed))
        row["violation"] = bool(not (row["min_agent_h_m"] > 0 and row["min_whole_rod_h_m"] > 0)  # NaN: a violation
                                or row["rod_in_band"] is False or row["fell"])
        row["success"] = bool(row["reached_goal"] and not row["violation"])
    except Exception as exc:  # noqa: BLE001 — one broken run must not end the campaign
        row.update(success=False, error=f"{type(exc).__name__}: {exc}"[:300])
    row["wall_s"] = time.perf_counter() - start
    return row


def failed_row(spec, index: int, formulation: str, code: str, error: str) -> dict:
    """The row of a task that did not return one."""
    return {**_blank_row(spec, index, formulation, code), "success": False, "error": error[:300]}


def _blank_row(spec, index: int, formulation: str, code: str) -> dict:
    """A row with its identity filled in and every result None."""
    row = {name: None for name in FIELDS}
    row.update(key=row_key(spec, index, formulation, code), index=index, seed=spec.run_seed(index),
               formulation=formulation, layers=spec.layers, commit=code)
    return row


def _judged(spec, scenario, index: int, seed: int) -> dict:
    """The layers' run and what the row records of it, judged on the sampled trajectory."""
    from safecoop.models.formation import Formation

    from .. import clearance
    from ..planner import Planner

    if isinstance(scenario, Formation):
        return _judged_formation(spec, scenario, index, seed)

    planner = Planner(scenario, library=_planner_library())
    obstacles, eta = scenario.obstacle_array(), planner.library.eta
    if spec.layers == "planner":
        from .. import simulate

        run = simulate.run(scenario, spec.duration, noise_db=spec.noise_db, seed=seed % 2**32, planner=planner)
        s = simulate.summary(run)
        h = clearance.minima(run.phi, obstacles, eta)
        low, high = s["rod_safe_set_m"]
        excess = max(low - s["distance_min_m"], s["distance_max_m"] - high, 0.0)
        return {"reached_goal": s["reached_goal"], "goal_error_m": s["goal_error_m"],
                "time_to_goal_s": s["time_to_goal_s"], "rod_band_excess_m": excess,
                "rod_in_band": bool(excess <= band_tolerance(scenario.rod_length)), "fell": False,
                **_h(h), **_planner_counts(planner)}
    if spec.layers == "planner,mpc":
        from .. import layered

        run = layered.run(scenario, spec.duration, planner=planner)
        s = layered.summary(run)
        return {"reached_goal": s["reached_goal"], "goal_error_m": s["goal_error_m"], "time_to_goal_s": None,
                "rod_in_band": None, "fell": False, "min_agent_h_m": s["min_agent_h_actual"],
                "min_whole_rod_h_m": s["min_whole_rod_h_actual"],
                "min_coordination_h_m": s["min_coordination_h_actual"], **_planner_counts(planner)}
    from .. import cooperative
    from ..simulate import time_to_goal

    texts, pushes, drawn, plant = _disturbed(spec, index)
    log = cooperative.run(scenario, spec.duration, pushes=pushes, planner=planner, settle_s=spec.settle, **plant)
    s = cooperative.summary(log, scenario)
    a = log.arrays()
    mounts = a["mounts"][:, :, :2].reshape(-1, 4)
    estimated = a["est_mounts"][:, :, :2].reshape(-1, 4)
    e = s["estimator_error"] or {}
    return {"reached_goal": s["reached_goal"], "goal_error_m": s["goal_error_m"],
            "time_to_goal_s": time_to_goal(a["t"], _goal_error(mounts, scenario.goals), ROBOT_GOAL_TOLERANCE),
            "rod_in_band": None, "fell": s["fell"], **_h(clearance.minima(mounts, obstacles, eta)),
            "est_min_h_m": min(clearance.minima(estimated, obstacles, eta).values()),
            "margin_max_m": s["estimate_margin_m"]["max"], "nees_mean": e.get("position_nees_mean"),
            "within_3sigma": e.get("within_k_sigma", {}).get("fraction"),
            "nees_at": json.dumps(_nees_at(a)),
            "push_max_n": max((float(np.hypot(p.force[0], p.force[1])) for p in pushes), default=0.0),
            "payload_kg": None if drawn is None else drawn["payload_kg"],
            "friction": None if drawn is None else drawn["friction"],
            "draw": json.dumps({"pushes": texts, **(drawn or {})}, separators=(",", ":")),
            **_planner_counts(planner)}


NEES_TIMES_S = (15.0, 30.0, 45.0)  # one NEES sample per run and time: independent across runs


def _nees_at(a: dict) -> dict:
    """Robot 1's horizontal NEES at each of NEES_TIMES_S the run reached (`consistency`)."""
    from ..consistency import nees

    out = {}
    for t in NEES_TIMES_S:
        k = int(np.searchsorted(a["t"], t))
        if k < len(a["t"]):
            out[f"{t:g}"] = float(nees((a["base"][k, 0] - a["est_base"][k, 0])[:2], a["est_cov"][k, 0]))
    return out


def _disturbed(spec, index: int) -> tuple:
    """Run `index`'s pushes (as text and as `Push`es), its [randomize] draw (None without one)
    and the plant it makes: `cooperative.run`'s `noise` and `perturbation`."""
    from ..loop import Push

    texts = campaigns.draw_pushes(spec, index)
    drawn = campaigns.draw_randomization(spec, index) if spec.randomize else None
    plant = {} if drawn is None else {"noise": sensor_noise(drawn, spec.run_seed(index)),
                                      "perturbation": perturbation(drawn)}
    return texts, tuple(Push.parse(text, 2) for text in texts), drawn, plant


def perturbation(drawn: dict):
    """The plant's `Perturbation` of a [randomize] draw (`campaign.draw_randomization`)."""
    from ..backends.perturbation import Perturbation

    return Perturbation(payload_kg=drawn["payload_kg"], payload_offset=drawn["payload_offset"],
                        mass_scale=tuple(drawn["mass_scale"]),
                        com_offset=tuple((x, y, 0.0) for x, y in drawn["com_offset"]),
                        friction=drawn["friction"], motor_strength=tuple(drawn["motor_strength"]),
                        latency_s=drawn["latency"])


def sensor_noise(drawn: dict, seed: int):
    """The sensors of a [randomize] draw: SensorNoise's biases × imu_bias, its white noises ×
    sensor_noise, drawn from the run's seed."""
    from ..backends.mujoco_backend import SensorNoise

    n, b, w = SensorNoise(), drawn["imu_bias"], drawn["sensor_noise"]
    return SensorNoise(gyro=w * n.gyro, gyro_bias=b * n.gyro_bias, accelerometer=w * n.accelerometer,
                       accelerometer_bias=b * n.accelerometer_bias, orientation=w * n.orientation,
                       joint_q=w * n.joint_q, joint_v=w * n.joint_v, foot_force=w * n.foot_force, seed=seed % 2**32)


def _judged_formation(spec, f, index: int, seed: int) -> dict:
    """A formation's planner run (`runtime/formation.py`): every rod's band and clearance; or its
    robots in MuJoCo (`runtime/formation_mujoco.py`), judged on their true mounts and bases."""
    from .. import formation, formation_planner

    if spec.layers == "planner,mpc,wbc":
        from .. import formation_mujoco
        from ..loop import Push
        from ..simulate import time_to_goal

        pushes = tuple(Push.parse(text, f.n_agents) for text in campaigns.draw_pushes(spec, index))
        log = formation_mujoco.run(f, spec.duration, pushes=pushes,
                                   planner=formation_planner.FormationPlanner(f, library=_planner_library()))
        s = formation_mujoco.summary(log)
        xy = log.columns["mounts"][:, :, :2]
        error = np.linalg.norm(xy - f.goals, axis=2).max(axis=1)
        return {"reached_goal": s["reached_goal"], "goal_error_m": s["goal_error_m"],
                "time_to_goal_s": time_to_goal(log.columns["t"], error, ROBOT_GOAL_TOLERANCE),
                "rod_in_band": None, "fell": s["fell"], "min_agent_h_m": s["min_agent_h"],
                "min_whole_rod_h_m": s["min_whole_rod_h"], "min_coordination_h_m": s["min_coordination_h"],
                "qp_failures": s["qp_failures"], "deadlocks_detected": s["deadlocks_detected"],
                "deadlocks_resolved": s["deadlocks_resolved"]}
    run = formation.run(f, spec.duration, noise_db=spec.noise_db, seed=seed % 2**32,
                        planner=formation_planner.FormationPlanner(f, library=_planner_library()))
    s = formation.summary(run)
    excess = [max(r["band_m"][0] - r["distance_min_m"], r["distance_max_m"] - r["band_m"][1], 0.0) for r in s["rods"]]
    in_band = all(e <= band_tolerance(rod.length) for e, rod in zip(excess, f.rods))  # each rod to its own
    return {"reached_goal": s["reached_goal"], "goal_error_m": s["goal_error_m"],
            "time_to_goal_s": s["time_to_goal_s"], "rod_band_excess_m": float(max(excess)),
            "rod_in_band": bool(in_band), "fell": False,
            "min_agent_h_m": s["min_agent_h"], "min_whole_rod_h_m": s["min_whole_rod_h"],
            "min_coordination_h_m": s["min_coordination_h"], "qp_failures": s["qp_failures"],
            "deadlocks_detected": None, "deadlocks_resolved": None}


def band_tolerance(rod_length: float) -> float:
    """[m] the rod length's accuracy at the planner QP's accepted residual (module doc)."""
    from ..qp import PRIMAL_TOLERANCE

    return PRIMAL_TOLERANCE / (2.0 * rod_length)


def _goal_error(phi: np.ndarray, goals: np.ndarray) -> np.ndarray:
    err = phi - goals
    return np.maximum(np.hypot(err[:, 0], err[:, 1]), np.hypot(err[:, 2], err[:, 3]))


def _h(h: dict) -> dict:
    return {"min_agent_h_m": h["min_agent_h"], "min_whole_rod_h_m": h["min_whole_rod_h"],
            "min_coordination_h_m": h["min_coordination_h"]}


def _planner_counts(planner) -> dict:
    st = planner.stats
    return {"qp_failures": st.qp_failures, "deadlocks_detected": st.deadlocks_detected,
            "deadlocks_resolved": st.deadlocks_resolved}


# -- the rows file -----------------------------------------------------------------------------

def read_rows(path: Path) -> list[dict]:
    """The rows of a runs.csv (typed), [] if there is none; SafecoopError if it is not ours."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != FIELDS:
            raise SafecoopError(f"{path}: its columns are not this safecoop's campaign rows; "
                                "choose another --out")
        return [_typed(r) for r in reader]


def _typed(r: dict) -> dict:
    out = {}
    for k, v in r.items():
        if v == "":
            out[k] = None
        elif k in ("index", "seed", "obstacles", "qp_failures", "deadlocks_detected", "deadlocks_resolved"):
            out[k] = int(v)
        elif k in ("success", "violation", "reached_goal", "rod_in_band", "fell"):
            out[k] = v == "True"
        elif k in ("goal_error_m", "time_to_goal_s", "min_agent_h_m", "min_whole_rod_h_m",
                   "min_coordination_h_m", "est_min_h_m", "rod_band_excess_m", "margin_max_m", "nees_mean",
                   "within_3sigma", "push_max_n", "payload_kg", "friction", "wall_s"):
            out[k] = float(v)
        else:
            out[k] = v
    return out


class RowWriter:
    """Appends rows to runs.csv as they come (flushed, so an interrupted campaign keeps them)."""

    def __init__(self, path: Path):
        new = not path.exists()
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=FIELDS)
        if new:
            self._writer.writeheader()
            self._file.flush()

    def write(self, row: dict) -> None:
        self._writer.writerow({k: "" if row[k] is None else row[k] for k in FIELDS})
        self._file.flush()

    def close(self) -> None:
        self._file.close()


# -- running --------------------------------------------------------------------------------------

def run(spec: campaigns.CampaignSpec, out: Path, workers: int = 2, scheduler: str | None = None,
        progress=None, log=print) -> dict:
    """Every (run, formulation) of `spec` not yet in out/runs.csv, on Dask; then the report.
    Returns {"rows": all of this spec's rows, "ran": how many ran now, "wall_s": …}."""
    code = commit()
    keys = {row_key(spec, i, f, code): (i, f) for i in range(spec.runs) for f in spec.compare}
    # a row that raised is tried again: its error may have been the machine's (a killed worker)
    done = {r["key"]: r for r in read_rows(out / ROWS) if r["key"] in keys and r["error"] is None}
    todo = [task for key, task in keys.items() if key not in done]
    # the longest first, so that no worker is left with a long run at the end: a run costs more
    # the more obstacles it has (0.64 s with 4, 1.12 s with 7, measured)
    size = {i: len(campaigns.draw(spec, i).obstacles) for i in {i for i, _ in todo}}
    todo.sort(key=lambda task: -size[task[0]])
    log(f"campaign: {len(keys)} rows ({spec.runs} runs × {', '.join(spec.compare)}), "
        f"{len(done)} done before, {len(todo)} to run")
    start = time.perf_counter()
    if todo:
        writer = RowWriter(out / ROWS)
        try:
            for row in _on_dask(spec, todo, code, workers, scheduler, progress):
                writer.write(row)
                done[row["key"]] = row
        finally:
            writer.close()
    wall = time.perf_counter() - start
    rows = sorted(done.values(), key=lambda r: (r["index"], spec.compare.index(r["formulation"])))
    return {"rows": rows, "ran": len(todo), "wall_s": wall, "commit": code}


def _on_dask(spec, todo, code, workers, scheduler, progress):
    """Yield each task's row as it completes."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread a worker: K workers use K cores
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SafecoopError(f"--scheduler {scheduler}: no Dask scheduler answers there ({exc})") from None
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=40)
            client = Client(cluster)
        with client:
            futures = {client.submit(run_row, spec, i, f, code, pure=False): (i, f) for i, f in todo}
            for n, future in enumerate(as_completed(list(futures)), start=1):
                try:
                    yield future.result()
                except Exception as exc:  # noqa: BLE001 — a lost worker: an error row, tried again next time
                    yield failed_row(spec, *futures[future], code, f"{type(exc).__name__} on the cluster: {exc}")
                if progress is not None:
                    progress(n, len(futures))
    finally:
        if cluster is not None:
            cluster.close()


# -- statistics and the report ----------------------------------------------------------------------

def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The exact binomial interval of k successes in n trials (module doc)."""
    from scipy.stats import beta

    a = 1.0 - confidence
    low = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    high = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return low, high


def upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """The exact one-sided (Clopper–Pearson) upper bound of a rate with k events in n trials:
    B⁻¹(confidence; k + 1, n − k); 0 in 1000 → 0.30 %."""
    from scipy.stats import beta

    return 1.0 if k == n else float(beta.ppf(confidence, k + 1, n - k))


def certificate(rows: list[dict]) -> dict:
    """Safety (by truth: an agent or the whole rod inside an obstacle, the rod out of its band,
    a fall, or a run that raised) apart from liveness (not at the goal in time), with the
    violation rate's 95 % upper bound, and the filters' consistency over the campaign: at each
    of NEES_TIMES_S, the mean over the runs of robot 1's NEES (one sample per run: independent)
    against the χ²(2R)/R band of R runs, and the share of samples inside the 3σ disc."""
    from ..consistency import nees_band

    n = len(rows)
    violations = [r for r in rows if r["violation"] or r["error"] is not None]
    live = [r for r in rows if r["error"] is None and not r["violation"]]
    within = [r["within_3sigma"] for r in rows if r["within_3sigma"] is not None]
    samples = {}  # time → robot 1's NEES in every run that reached it
    for r in rows:
        for t, value in json.loads(r["nees_at"] or "{}").items():
            samples.setdefault(t, []).append(value)
    nees_at = {t: {"runs": len(v), "mean": float(np.mean(v)), "band_95": list(nees_band(len(v))),
                   "inside": bool(nees_band(len(v))[0] <= np.mean(v) <= nees_band(len(v))[1])}
               for t, v in sorted(samples.items(), key=lambda item: float(item[0]))}
    return {"runs": n, "violations": len(violations), "violation_rate_upper_95": upper_bound(len(violations), n),
            "at_goal": sum(bool(r["reached_goal"]) for r in live), "not_at_goal": sum(not r["reached_goal"] for r in live),
            "nees_at": nees_at,
            "within_3sigma_mean": float(np.mean(within)) if within else None,
            "within_3sigma_worst_run": float(np.min(within)) if within else None,
            "margin_max_m": max((r["margin_max_m"] for r in rows if r["margin_max_m"] is not None), default=None)}


def statistics(rows: list[dict], formulations) -> dict:
    """Per formulation: runs, successes, rate and its 95 % interval, min h and time to goal."""
    out = {}
    for f in formulations:
        rs = [r for r in rows if r["formulation"] == f]
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        h = np.array([min(r["min_agent_h_m"], r["min_whole_rod_h_m"]) for r in rs if r["min_agent_h_m"] is not None])
        ttg = np.array([r["time_to_goal_s"] for r in rs if r["time_to_goal_s"] is not None])
        low, high = clopper_pearson(k, n) if n else (float("nan"), float("nan"))
        out[f] = {"runs": n, "successes": k, "rate": k / n if n else float("nan"), "ci95": [low, high],
                  "collisions": int(np.sum(h <= 0)), "errors": sum(r["error"] is not None for r in rs),
                  "rod_out_of_band": sum(r["rod_in_band"] is False for r in rs),
                  "not_at_goal": sum(not r["reached_goal"] for r in rs if r["error"] is None),
                  "fell": sum(bool(r["fell"]) for r in rs),
                  "min_h_m": {"min": float(h.min()) if h.size else None,
                              "p05": float(np.percentile(h, 5)) if h.size else None,
                              "median": float(np.median(h)) if h.size else None},
                  "time_to_goal_s": {"median": float(np.median(ttg)) if ttg.size else None,
                                     "p95": float(np.percentile(ttg, 95)) if ttg.size else None}}
    return out


def rerun(spec: campaigns.CampaignSpec, index: int, out: Path, formulation: str = "safecoop", progress=None) -> dict:
    """Run `index` of a randomized campaign again, alone, with everything a single run writes
    (mujoco.csv, the figures, summary.json): its field, its pushes and its plant's draw."""
    from . import outputs

    scenario = campaigns.draw(spec, index).with_planner(**scenarios.FORMULATIONS[formulation])
    texts, pushes, drawn, plant = _disturbed(spec, index)
    (out / f"run-{index:04d}.toml").write_text(campaigns.to_toml(scenario))
    summary = outputs.plan_mujoco(scenario, out, spec.duration, progress=progress, pushes=pushes,
                                  settle_s=spec.settle, **plant)
    return {"scenario": scenario.name, "index": index, "draw": {"pushes": texts, **(drawn or {})}, "mujoco": summary}


def why_failed(r: dict) -> str:
    if r["error"]:
        return f"raised {r['error']}"
    reasons = []
    if r["min_agent_h_m"] is not None and min(r["min_agent_h_m"], r["min_whole_rod_h_m"]) <= 0:
        reasons.append(f"collision (min h {min(r['min_agent_h_m'], r['min_whole_rod_h_m']):.3f} m)")
    if r["rod_in_band"] is False:
        reasons.append(f"rod length left its band by {r['rod_band_excess_m']:.1e} m")
    if r["fell"]:
        reasons.append("a robot fell")
    if not r["reached_goal"]:
        reasons.append(f"not at the goal ({r['goal_error_m']:.2f} m off)")
    return "; ".join(reasons) or "?"


MAP_BINS = {"push_max_n": ("largest push [N]", (0, 30, 60, 90, 120, 1e9)),
            "payload_kg": ("payload [kg]", (0, 1.5, 3, 4.5, 1e9)),
            "friction": ("ground friction", (0, 0.5, 0.7, 0.85, 1e9))}


def outcome_map(rows: list[dict]) -> list[str]:
    """Markdown tables: per bin of the largest push, the payload and the friction, the runs,
    their violations (with the rate's 95 % upper bound) and how many were not at the goal."""
    lines = []
    for key, (label, edges) in MAP_BINS.items():
        lines += [f"| {label} | runs | violations | violation rate < (95 %) | not at goal |", "|---|---|---|---|---|"]
        for low, high in zip(edges[:-1], edges[1:]):
            rs = [r for r in rows if r[key] is not None and low <= r[key] < high]
            if not rs:
                continue
            bad = sum(bool(r["violation"] or r["error"]) for r in rs)
            late = sum(not r["reached_goal"] for r in rs if not (r["violation"] or r["error"]))
            span = f"≥ {low:g}" if high >= 1e9 else f"{low:g}–{high:g}"
            lines.append(f"| {span} | {len(rs)} | {bad} | {100 * upper_bound(bad, len(rs)):.1f} % | {late} |")
        lines.append("")
    return lines


def _drawn(text: str) -> str:
    """A row's draw in a few words (its runs.csv `draw` has all of it)."""
    from ..loop import Push

    d = json.loads(text)
    pushes = ", ".join(f"{math.hypot(*p.force[:2]):.0f} N for {p.duration:.2f} s at {p.start:.1f} s"
                       for p in (Push.parse(t, 2) for t in d["pushes"])) or "none"
    return (f"payload {d['payload_kg']:.2f} kg, friction {d['friction']:.2f}, latency {1000 * d['latency']:.1f} ms, "
            f"mass ×{d['mass_scale'][0]:.2f}/×{d['mass_scale'][1]:.2f}, pushes: {pushes}")


def _fmt(x, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def reproduce_command(spec, r: dict, toml: Path) -> str:
    """The `safecoop plan` command that reruns row r's field, formulation and disturbance."""
    parts = ["safecoop plan", str(toml), "--duration", f"{spec.duration:g}", "--out", f"out/run-{r['index']:04d}"]
    if spec.layers != "planner":
        parts += ["--layers", spec.layers]
    if spec.layers == "planner" and spec.noise_db is not None:
        parts += ["--noise-db", f"{spec.noise_db:g}", "--seed", str(r["seed"] % 2**32)]
    if spec.randomize:  # the draw of the plant is the campaign's: rerun it there
        return (f"safecoop campaign {spec.source} --run {r['index']} --out out/run-{r['index']:04d}"
                + (" --paper-plain" if r["formulation"] == "paper-plain" else ""))
    if r["formulation"] == "paper-plain":
        parts.append("--paper-plain")
    parts += [f"--push {p}" for p in (campaigns.draw_pushes(spec, r["index"]) if spec.layers.endswith("wbc") else [])]
    return " ".join(parts)


def write_report(spec, out: Path, result: dict) -> list[str]:
    """report.md, summary.json and the figures; the failing fields under failures/."""
    from . import plots

    rows = result["rows"]
    stats = statistics(rows, spec.compare)
    failures = [r for r in rows if not r["success"]]
    if failures:
        (out / "failures").mkdir(exist_ok=True)
    commands = {}
    for r in failures:
        toml = out / "failures" / f"run-{r['index']:04d}.toml"  # this spec's field, whatever was there
        toml.write_text(campaigns.to_toml(campaigns.draw(spec, r["index"])))
        commands[(r["index"], r["formulation"])] = reproduce_command(spec, r, toml)
    figures = plots.save_campaign(out, rows, stats, spec.compare)
    certified = {f: certificate([r for r in rows if r["formulation"] == f]) for f in spec.compare} \
        if spec.randomize else {}
    if spec.randomize:
        figures += plots.save_certificate(out, rows)
    (out / "summary.json").write_text(json.dumps({"spec": spec.source, "commit": result["commit"],
                                                  "layers": spec.layers, "duration_s": spec.duration,
                                                  "statistics": stats, "certificate": certified,
                                                  "wall_s": result["wall_s"]}, indent=2) + "\n")
    tolerance = GOAL_TOLERANCE if spec.layers == "planner" else ROBOT_GOAL_TOLERANCE
    shortest = min(rod.length for rod in spec.base.rods) if hasattr(spec.base, "rods") else spec.base.rod_length
    lines = [f"# Campaign {Path(spec.source).name}", "",
             f"{spec.runs} runs of `{spec.base_name}` with {spec.obstacles[0]}–{spec.obstacles[1]} random obstacles "
             f"(radius {spec.radius[0]:g}–{spec.radius[1]:g} m), layers `{spec.layers}`, {spec.duration:g} s each"
             + (f", input noise {spec.noise_db:g} dB" if spec.noise_db is not None else "")
             + (f", {spec.pushes[0]}–{spec.pushes[1]} pushes" if spec.pushes != (0, 0) else "")
             + f"; seed {spec.seed}, commit `{result['commit'][:12]}`.", "",
             f"Success: at the goal (within {tolerance:g} m), min h > 0 for the agents and the whole rod on the "
             "sampled trajectory, the rod in its band (planner runs), nobody fell (MuJoCo runs).", "",
             f"The rod's band is judged to {band_tolerance(shortest):.0e} m, the accuracy of the "
             "planner's accepted QP residual.", "",
             "| formulation | runs | successes | rate | 95 % interval (Clopper–Pearson) | collisions | rod out of "
             "band | not at goal | min h: min / 5 % / median [m] | time to goal: median / 95 % [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for f, s in stats.items():
        h, t = s["min_h_m"], s["time_to_goal_s"]
        fmt = lambda x, d=3: "–" if x is None else f"{x:.{d}f}"  # noqa: E731
        lines.append(f"| {f} | {s['runs']} | {s['successes']} | {100 * s['rate']:.1f} % | "
                     f"[{100 * s['ci95'][0]:.1f} %, {100 * s['ci95'][1]:.1f} %] | {s['collisions']} | "
                     f"{s['rod_out_of_band']} | {s['not_at_goal']} | "
                     f"{fmt(h['min'])} / {fmt(h['p05'])} / {fmt(h['median'])} | {fmt(t['median'], 1)} / {fmt(t['p95'], 1)} |")
    for f, c in certified.items():
        lines += ["", f"## Safety and liveness ({f})", "",
                  f"- **Safety, by truth** (an agent or the whole rod inside an obstacle, a fall, a run that "
                  f"raised): {c['violations']} violations in {c['runs']} runs: rate < "
                  f"{100 * c['violation_rate_upper_95']:.2f} % (exact one-sided 95 % upper bound).",
                  f"- **Liveness**: {c['at_goal']} of the {c['runs'] - c['violations']} safe runs at the goal "
                  f"within {spec.duration:g} s ({c['not_at_goal']} not).",
                  "- **The filters' consistency** (robot 1's horizontal NEES, one sample per run): "
                  + "; ".join(f"at {t} s {_fmt(v['mean'])} over {v['runs']} runs, 95 % band "
                              f"[{_fmt(v['band_95'][0])}, {_fmt(v['band_95'][1])}] "
                              f"({'inside' if v['inside'] else 'outside'})" for t, v in c["nees_at"].items())
                  + f"; the true error inside the 3σ disc in {_fmt(100 * (c['within_3sigma_mean'] or 0), 2)} % of the "
                  f"samples (worst run {_fmt(100 * (c['within_3sigma_worst_run'] or 0), 2)} %); the planner's "
                  f"margin reached {_fmt(100 * (c['margin_max_m'] or 0), 1)} cm."]
    if spec.randomize:
        lines += ["", "## Where safety ends", "", *outcome_map(rows)]
    lines += ["", *[f"![{name}]({name})" for name in figures], ""]
    lines += [f"## Failures ({len(failures)})", ""]
    if not failures:
        lines.append("None.")
    for r in failures:
        lines += [f"- run {r['index']} ({r['formulation']}, {r['obstacles']} obstacles): {why_failed(r)}"
                  + (f"; drawn: {_drawn(r['draw'])}" if r.get("draw") and spec.randomize else ""),
                  f"  `{commands[(r['index'], r['formulation'])]}`"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return ["runs.csv", "report.md", "summary.json", *figures] + (["failures/"] if failures else [])
