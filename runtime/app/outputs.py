"""What `safecoop plan` and `safecoop reproduce` write: summary.json, trajectory.csv, figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from safecoop.models import robot as robot_models
from safecoop.models import scenario as scenarios
from safecoop.models.errors import SafecoopError
from safecoop.models.world import BASE_RATE_HZ

from .. import simulate
from . import plots

PAPER_NOISE_DB = -43.0
PAPER_SCENARIOS = ("paper-2", "paper-3", "paper-4")


def write_trajectory_csv(path: Path, t: np.ndarray, phi: np.ndarray) -> None:
    """The planner's agents (T, 4) [m] at times t (T,) [s]: trajectory.csv, `t,x1,y1,x2,y2`."""
    np.savetxt(path, np.column_stack([t, phi]), delimiter=",", fmt="%.9g",
               header="t,x1,y1,x2,y2", comments="")


def _rod_band(run: simulate.Run) -> dict:
    d = np.linalg.norm(run.phi[:, 0:2] - run.phi[:, 2:4], axis=1)
    return {"noise_db": run.noise_db, "distance_min_m": float(d.min()),
            "distance_max_m": float(d.max())}


def plan(s: scenarios.Scenario, out: Path, duration: float, noise_db: float | None,
         seed: int) -> dict:
    """Run the scenario as asked, plus its noise counterpart for the rod-length figure."""
    main = simulate.run(s, duration, noise_db=noise_db, seed=seed)
    other_db = PAPER_NOISE_DB if noise_db is None else None
    other = simulate.run(s, duration, noise_db=other_db, seed=seed)
    summary = simulate.summary(main)
    summary["seed"] = seed
    summary["rod_length_comparison"] = _rod_band(other)
    write_trajectory_csv(out / "trajectory.csv", main.t, main.phi)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plots.save_trajectory(out / "trajectory.png", main)
    noisy, clean = (main, other) if noise_db is not None else (other, main)
    plots.save_rod_length(out / "rod_length.png",
                          [(f"input noise {noisy.noise_db:g} dB", noisy), ("noise-free", clean)])
    return summary


def write_mpc_csv(path: Path, run) -> None:
    cols, header = [run.t], ["t"]
    for i in range(2):
        a = f"a{i + 1}"
        cols += [run.com[:, i, :], run.com_ref[:, i, :], run.rotation_error[:, i:i + 1]]
        header += [f"{a}_{c}" for c in ("x", "y", "z")] + [f"{a}_{c}_ref" for c in ("x", "y", "z")]
        header += [f"{a}_rot_err"]
    legs = robot_models.LEGS
    cols += [run.f, run.lam[:, None], run.rod_length[:, None], run.contact, run.mpc_us[:, None]]
    header += [f"a{i + 1}_{leg}_f{c}" for i in range(2) for leg in legs for c in "xyz"]
    header += ["lambda", "rod_length"] + [f"a{i + 1}_{leg}_contact" for i in range(2) for leg in legs]
    header += ["mpc_us"]
    np.savetxt(path, np.column_stack([np.atleast_2d(c.T).T if c.ndim == 1 else c for c in cols]),
               delimiter=",", fmt="%.9g", header=",".join(header), comments="")


def plan_layered(s: scenarios.Scenario, out: Path, duration: float, progress=None) -> dict:
    """Planner + MPC on the SRB plant: trajectory.csv (the planner's agents at the MPC's ticks),
    mpc.csv, com_tracking.png, grf.png, lambda.png."""
    from .. import layered

    run = layered.run(s, duration, progress=progress)
    write_trajectory_csv(out / "trajectory.csv", run.t, run.planned)
    write_mpc_csv(out / "mpc.csv", run)
    plots.save_mpc(out, run)
    return layered.summary(run)


VIDEO_FPS = 25.0  # [frames/s]


def plan_mujoco(s: scenarios.Scenario, out: Path, duration: float, progress=None, estimator: str = "kf",
                pushes: tuple = (), open_loop: bool = False, video: bool = False, prefix: str = "",
                backend: str = "mujoco", faults=None, addresses=None, link_options=None,
                async_mpc: bool = False, mocap: dict | None = None, pose_feed: tuple | None = None,
                **plant) -> dict:
    """Two robots (the scenario's; A1s by default) on the rod in MuJoCo under all three layers,
    one run: mujoco.csv, Fig. 10/11/12, and with `video` pair.mp4 and snapshots.png; returns the summary's `mujoco` section.
    `plant`: `cooperative.run`'s `noise` and `perturbation` (a campaign's draw)."""
    from .. import cooperative

    every = int(round(BASE_RATE_HZ / VIDEO_FPS)) if video else 0
    log = cooperative.run(s, duration, progress=progress, estimator=estimator, pushes=pushes,
                          open_loop=open_loop, record_every=every, backend=backend, faults=faults,
                          addresses=addresses, link_options=link_options, async_mpc=async_mpc,
                          mocap=mocap, pose_feed=pose_feed, **plant)
    if len(log.arrays().get("t", ())) < 2:  # latched before it controlled (e.g. standing up)
        return {**cooperative.summary(log, s), "files": []}
    cooperative.write_csv(out / f"{prefix}mujoco.csv", log, s)
    written = [f"{prefix}mujoco.csv", *plots.save_mujoco_figures(out, log, s, prefix)]
    if video:
        from . import video as vid

        path = vid.write_video(log.model, log.qpos, out / f"{prefix}pair.mp4", VIDEO_FPS, pair=True)
        picks = np.linspace(0, len(log.qpos) - 1, 5).astype(int)
        vid.save_snapshots(log.model, [log.qpos[k] for k in picks], [k / VIDEO_FPS for k in picks],
                           out / f"{prefix}snapshots.png", f"{s.name}: {' + '.join(log.robots)} in MuJoCo")
        written += [path.name, f"{prefix}snapshots.png"]
    summary = cooperative.summary(log, s)
    summary["pushes"] = [{"agent": p.robot + 1, "t_s": p.start, "duration_s": p.duration,
                          "force_N": list(p.force[:2])} for p in pushes]
    summary["files"] = written
    return summary


def one_line_mpc(m: dict) -> str:
    return (f"reached_goal={m['reached_goal']} COM RMS={100 * m['com_tracking_rms_m']:.2f} cm "
            f"orientation max={m['orientation_error_max_rad']:.4f} rad rod error max="
            f"{m['rod_length_error_max_m']:.1e} m MPC failures={m['mpc_failures']} median/p99="
            f"{m['mpc_time_us']['median']:.0f}/{m['mpc_time_us']['p99']:.0f} µs")


def one_line_mujoco(m: dict) -> str:
    if not m.get("ran", True):
        return "the controller never ran"
    e = m["estimator_error"]
    judged, named = ("truth", "truth") if m.get("judged_on", "truth") == "truth" else ("estimate", "estimated")
    estimator = "judged on the estimate" if e is None else f"estimator({m['estimator']}) max {100 * e['position_max_m']:.1f} cm"
    return (f"reached_goal={m['reached_goal']} goal_error={m['goal_error_m']:.3f} m fell={m['fell']} "
            f"clear_by_{judged}={m[f'clear_by_{judged}']} (min h agent/rod {m[f'{named}_min_agent_h_m']:.3f}/"
            f"{m[f'{named}_min_whole_rod_h_m']:.3f} m) velocity RMS {m['velocity_tracking_rms_m_per_s']:.3f} m/s "
            f"{estimator}; planner relaxed "
            f"{m['planner_relaxed_ticks']}/{m['planner_ticks']}; WBC {100 * m['wbc_success_rate']:.2f} % "
            f"solved; real-time factor {m['real_time_factor']:.2f}"
            + (f"; estimate margin max {100 * m['estimate_margin_m']['max']:.1f} cm"
               if m.get("estimate_margin_m") else "")
            + (f"; pose fixes used {m['pose_fixes']['used']}, rejected {m['pose_fixes']['rejected_total']}"
               if m.get("pose_fixes") else ""))


def one_line(summary: dict) -> str:
    return (f"{summary['scenario']}: reached_goal={summary['reached_goal']} "
            f"goal_error={summary['goal_error_m']:.4f} m  min h agent/co="
            f"{summary['min_agent_h']:.4f}/{summary['min_coordination_h']:.4f} m  rod "
            f"[{summary['distance_min_m']:.7f}, {summary['distance_max_m']:.7f}] m  "
            f"qp_failures={summary['qp_failures']} deadlocks={summary['deadlocks_resolved']}/"
            f"{summary['deadlocks_detected']}  tick median/p99="
            f"{summary['solve_time_us']['median']:.1f}/{summary['solve_time_us']['p99']:.1f} µs")


def reproduce(out: Path, duration: float, seed: int, log=print) -> dict:
    """The paper's Sec. V-A: each scenario noise-free and at −43 dB, safecoop's planner and
    the paper's plain formulation; Fig. 8, Fig. 9 and a comparison of the rod rows."""
    results: dict = {}
    runs: dict = {}
    for name in PAPER_SCENARIOS:
        for variant, overrides in scenarios.FORMULATIONS.items():
            s = scenarios.load(name).with_planner(**overrides)
            for noise in (None, PAPER_NOISE_DB):
                run = simulate.run(s, duration, noise_db=noise, seed=seed)
                summary = simulate.summary(run)
                key = f"{name}/{variant}/{'noise-free' if noise is None else f'{noise:g}dB'}"
                results[key], runs[key] = summary, run
                log(f"[{len(results):2d}/12] {key:34s} {one_line(summary)}")
    (out / "summary.json").write_text(json.dumps(results, indent=2) + "\n")
    plots.save_panels(out / "fig8_trajectories.png",
                      [(runs[f"{n}/safecoop/noise-free"], f"({chr(97 + k)}) {n}")
                       for k, n in enumerate(PAPER_SCENARIOS)], plots.draw_trajectory)
    plots.save_panels(out / "fig9_rod_length.png",
                      [([("−43 dB input noise", runs[f"{n}/safecoop/-43dB"]),
                         ("noise-free", runs[f"{n}/safecoop/noise-free"])], f"({chr(97 + k)}) {n}")
                       for k, n in enumerate(PAPER_SCENARIOS)], plots.draw_rod_length)
    plots.save_panels(out / "rod_length_paper_vs_sampled.png",
                      [([("paper rows", runs[f"{n}/paper-plain/noise-free"]),
                         ("sampled-data rows", runs[f"{n}/safecoop/noise-free"])], n)
                       for n in PAPER_SCENARIOS], plots.draw_rod_length)
    layered_results = _reproduce_layered(out, duration=min(duration, 60.0), log=log)
    mujoco_results = _reproduce_mujoco(out, duration=min(duration, 60.0), log=log)
    everything = {**results, **layered_results, **mujoco_results}
    (out / "summary.json").write_text(json.dumps(everything, indent=2) + "\n")
    (out / "summary.md").write_text(_markdown(results) + _markdown_layered(layered_results)
                                    + _markdown_mujoco(mujoco_results))
    return everything


def _reproduce_mujoco(out: Path, duration: float, log, progress=None) -> dict:
    """Paper Sec. V-B: both A1s in MuJoCo on paper-2/3/4 (Fig. 10/11/12, snapshots of paper-4)."""
    from .. import cooperative

    results, runs = {}, []
    for name in PAPER_SCENARIOS:
        s = scenarios.load(name)
        run = cooperative.run(s, duration, progress=progress, record_every=int(BASE_RATE_HZ / VIDEO_FPS))
        m = cooperative.summary(run, s)
        cooperative.write_csv(out / f"{name}_mujoco.csv", run, s)
        results[f"{name}/mujoco"] = m
        runs.append((name, run, s))
        log(f"[mujoco] {name}: {one_line_mujoco(m)}")
    plots.save_mujoco_panels(out, runs)
    try:
        from . import video

        name, run, s = runs[-1]
        picks = np.linspace(0, len(run.qpos) - 1, 5).astype(int)
        video.save_snapshots(run.model, [run.qpos[k] for k in picks], [k / VIDEO_FPS for k in picks],
                             out / "fig7_snapshots.png", f"{name}: both A1s in MuJoCo")
    except SafecoopError as exc:  # figures without a GL provider; say so, do not fail the rest
        log(f"[mujoco] no snapshots: {exc}")
    return results


def _markdown_mujoco(results: dict) -> str:
    lines = ["", "## Both A1s on the rod in MuJoCo: estimators + planner + pair MPC + two WBCs (Sec. V-B)", "",
             "Every clearance is computed from the simulator's true rod mounts; the controllers see "
             "only the Kalman filters' estimates.", "",
             "| run | goal | goal error [m] | fell | min h agent / whole rod [m] | velocity RMS [m/s] | "
             "estimator max error [cm] | planner relaxed ticks | WBC solved | real-time factor |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, m in results.items():
        lines.append(
            f"| {key} | {'yes' if m['reached_goal'] else 'no'} | {m['goal_error_m']:.3f} | "
            f"{'yes' if m['fell'] else 'no'} | {m['truth_min_agent_h_m']:.3f} / {m['truth_min_whole_rod_h_m']:.3f} | "
            f"{m['velocity_tracking_rms_m_per_s']:.3f} | {100 * m['estimator_error']['position_max_m']:.1f} | "
            f"{m['planner_relaxed_ticks']} | {100 * m['wbc_success_rate']:.2f} % | {m['real_time_factor']:.2f} |")
    return "\n".join(lines) + "\n"


def _reproduce_layered(out: Path, duration: float, log) -> dict:
    """Planner + MPC on the nonlinear SRB plant (paper Sec. III-B) for each scenario."""
    from .. import layered

    results, runs = {}, {}
    for name in PAPER_SCENARIOS:
        run = layered.run(scenarios.load(name), duration)
        key = f"{name}/planner+mpc"
        results[key], runs[name] = layered.summary(run), run
        m = results[key]
        log(f"[mpc] {key:22s} {one_line_mpc(m)}")
    plots.save_panels(out / "mpc_com_tracking.png",
                      [(runs[n], f"({chr(97 + k)}) {n}: planner + MPC") for k, n in enumerate(PAPER_SCENARIOS)],
                      plots.draw_com_tracking)
    return results


def _markdown_layered(results: dict) -> str:
    lines = ["## Planner + MPC on the nonlinear interconnected SRB plant (Sec. III-B)", "",
             "| run | goal | COM RMS [cm] | COM max [cm] | orientation max [rad] | rod error max [m] | "
             "friction violation [N] | min h agent [m] | MPC failures | MPC median/p99 [µs] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, m in results.items():
        lines.append(
            f"| {key} | {'yes' if m['reached_goal'] else 'no'} | {100 * m['com_tracking_rms_m']:.2f} | "
            f"{100 * m['com_tracking_max_m']:.2f} | {m['orientation_error_max_rad']:.4f} | "
            f"{m['rod_length_error_max_m']:.1e} | {m['friction_cone_violation_max_N']:.1e} | "
            f"{m['min_agent_h_actual']:.3f} | {m['mpc_failures']} | "
            f"{m['mpc_time_us']['median']:.0f}/{m['mpc_time_us']['p99']:.0f} |")
    return "\n".join(lines) + "\n"


def _markdown(results: dict) -> str:
    lines = ["# safecoop: the paper's planner scenarios (Sec. V-A)", "",
             "| run | goal | goal error [m] | t to goal [s] | min h agent [m] | min h co [m] | "
             "rod min [m] | rod max [m] | in paper band | QP failures | deadlocks resolved/detected |"
             " tick median/p99 [µs] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in results.items():
        ttg = "—" if s["time_to_goal_s"] is None else f"{s['time_to_goal_s']:.1f}"
        lines.append(
            f"| {key} | {'yes' if s['reached_goal'] else 'no'} | {s['goal_error_m']:.4f} | {ttg} | "
            f"{s['min_agent_h']:.4f} | {s['min_coordination_h']:.4f} | {s['distance_min_m']:.7f} | "
            f"{s['distance_max_m']:.7f} | {'yes' if s['rod_in_safe_set'] else 'no'} | "
            f"{s['qp_failures']} | {s['deadlocks_resolved']}/{s['deadlocks_detected']} | "
            f"{s['solve_time_us']['median']:.1f}/{s['solve_time_us']['p99']:.1f} |")
    lo, hi = next(iter(results.values()))["rod_safe_set_m"]
    lines += ["", f"Paper safe set for the rod length: [{lo:.7f}, {hi:.7f}] m "
                  "(ε = 5·10⁻⁵, ψ = 1 m²).", ""]
    return "\n".join(lines)
