"""Figures in the style of the paper's Fig. 8 (paths, rod at intervals) and Fig. 9 (rod length)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from safecoop.models import robot as robot_models  # noqa: E402

from ..simulate import Run, rod_safe_band  # noqa: E402

ROD_EVERY_S = 2.0  # draw the rod every this many seconds [s]


COLORS = ("tab:blue", "tab:red")


def draw_map(ax, scenario, t: np.ndarray, agents: np.ndarray, planned: np.ndarray | None = None,
             label: str = "agent", title: str | None = None, dashed: str = "planned") -> None:
    """Obstacles, the two agents' paths (agents: (T, 2, 2) xy), the rod every ROD_EVERY_S,
    and, if given, the planned paths dashed."""
    for ob in scenario.obstacles:
        ax.add_patch(plt.Circle(ob.center, ob.radius, color="0.6", alpha=0.6, lw=0))
    every = max(1, int(round(ROD_EVERY_S / (t[1] - t[0]))))
    for k in range(0, len(t), every):
        ax.plot(agents[k, :, 0], agents[k, :, 1], "k-", lw=0.8, alpha=0.7)
    for i, color in enumerate(COLORS):
        if planned is not None:
            ax.plot(planned[:, i, 0], planned[:, i, 1], "--", color=color, lw=1, label=f"agent {i + 1} {dashed}")
        ax.plot(agents[:, i, 0], agents[:, i, 1], "-", color=color, lw=1.5, alpha=0.8, label=f"{label} {i + 1}")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.set_title(title or scenario.name)


def draw_trajectory(ax, run: Run, title: str | None = None) -> None:
    s = run.scenario
    draw_map(ax, s, run.t, run.phi.reshape(-1, 2, 2), title=title)
    ax.plot(s.starts[[0, 2]], s.starts[[1, 3]], "ko", ms=4, label="start")
    ax.plot(s.goals[[0, 2]], s.goals[[1, 3]], "k*", ms=8, label="goal")


def draw_rod_length(ax, runs: list[tuple[str, Run]], title: str | None = None) -> None:
    lo, hi = rod_safe_band(runs[0][1].scenario)
    for label, run in runs:
        d = np.linalg.norm(run.phi[:, 0:2] - run.phi[:, 2:4], axis=1)
        ax.plot(run.t, d, lw=1.0, label=label)
    ax.axhline(lo, color="k", ls="--", lw=0.8, label="paper safe set")
    ax.axhline(hi, color="k", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖p₁ − p₂‖ [m]")
    ax.grid(alpha=0.3)
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_title(title or runs[0][1].scenario.name)


def _save(fig, path: Path, dpi: int) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def save_trajectory(path: Path, run: Run) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    draw_trajectory(ax, run)
    ax.legend(loc="best", fontsize=8)
    _save(fig, path, 130)


def save_rod_length(path: Path, runs: list[tuple[str, Run]]) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    draw_rod_length(ax, runs)
    ax.legend(loc="best", fontsize=8)
    _save(fig, path, 130)


def save_panels(path: Path, panels: list, draw, ncols: int | None = None) -> None:
    """One row of panels, `draw(ax, *panel_args)` each (the paper's (a), (b), (c) layout)."""
    n = len(panels)
    fig, axes = plt.subplots(1, ncols or n, figsize=(5.2 * n, 4), squeeze=False)
    for ax, args in zip(axes[0], panels):
        draw(ax, *args)
    axes[0][0].legend(loc="best", fontsize=7)
    _save(fig, path, 120)


def draw_com_tracking(ax, run, title: str | None = None) -> None:
    """Planned (dashed) and actual COM paths of a layered run, obstacles."""
    draw_map(ax, run.scenario, run.t, run.com[:, :, :2], run.com_ref[:, :, :2], "COM", title)


def save_mpc(out: Path, run) -> list[str]:
    """COM tracking, ground reaction forces and the rod multiplier of a layered run."""
    names = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    s = run.scenario
    draw_com_tracking(axes[0], run, "COM paths")
    axes[0].legend(fontsize=7)
    ax = axes[1]
    err = np.linalg.norm(run.com - run.com_ref, axis=2)
    for i in range(2):
        ax.plot(run.t, 100 * err[:, i], lw=1, label=f"agent {i + 1} |COM − planned|")
        ax.plot(run.t, 100 * run.rotation_error[:, i], lw=1, ls=":", label=f"agent {i + 1} orientation [crad]")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [cm] / [10⁻² rad]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(f"{s.name}: planner + MPC on the SRB plant")
    _save(fig, out / "com_tracking.png", 120)
    names.append("com_tracking.png")

    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    window = run.t <= min(run.t[-1], 2.0)
    legs = robot_models.LEGS
    for i, ax in enumerate(axes):
        for leg in range(4):
            ax.plot(run.t[window], run.f[window, 12 * i + 3 * leg + 2], lw=1, label=legs[leg])
        ax.set_ylabel(f"agent {i + 1} f_z [N]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[1].set_xlabel("t [s] (first 2 s)")
    fig.suptitle("vertical ground reaction forces (trot)")
    _save(fig, out / "grf.png", 120)
    names.append("grf.png")

    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    axes[0].plot(run.t, run.lam, lw=0.8)
    axes[0].set_ylabel("λ [N/m]")
    axes[0].grid(alpha=0.3)
    axes[1].plot(run.t, 1e6 * (run.rod_length - s.rod_length), lw=0.8)
    axes[1].set_ylabel("rod length error [µm]")
    axes[1].set_xlabel("t [s]")
    axes[1].grid(alpha=0.3)
    fig.suptitle("rod: Lagrange multiplier and constraint error")
    _save(fig, out / "lambda.png", 120)
    names.append("lambda.png")
    return names


def save_walk(out: Path, log) -> list[str]:
    """Base velocity against the command, joint torques, contact schedule of a walk run."""
    a = log.arrays()
    t = a["t"]
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    labels = ("v_x [m/s]", "v_y [m/s]", "ω_z [rad/s]")
    measured = (a["velocity"][:, 0], a["velocity"][:, 1], a["yaw_rate"])
    for i, ax in enumerate(axes):
        ax.plot(t, measured[i], lw=0.8, label="base (body frame)")
        ax.plot(t, a["command"][:, i], "k--", lw=1, label="command")
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    _save(fig, out / "velocity.png", 120)

    fig, ax = plt.subplots(figsize=(10, 4))
    names = [f"{leg}_{part}" for leg in robot_models.LEGS for part in ("hip", "thigh", "calf")]
    for j in range(12):
        ax.plot(t, a["tau"][:, j], lw=0.6, label=names[j])
    for limit in sorted(set(robot_models.load(log.robot).torque_limits)):  # the URDF's, per joint kind
        ax.axhline(limit, color="k", ls="--", lw=0.8)
        ax.axhline(-limit, color="k", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("τ [N m]")
    ax.legend(fontsize=6, ncol=6)
    ax.grid(alpha=0.3)
    _save(fig, out / "torques.png", 120)

    fig, ax = plt.subplots(figsize=(10, 2.5))
    window = t <= min(t[-1], t[0] + 2.0)
    for leg in range(4):
        ax.fill_between(t[window], leg - 0.4, leg + 0.4, where=a["contact"][window, leg] > 0, step="post",
                        color="tab:blue")
    ax.set_yticks(range(4), list(robot_models.LEGS))
    ax.set_xlabel("t [s] (first 2 s; filled: stance)")
    _save(fig, out / "contacts.png", 120)
    return ["velocity.png", "torques.png", "contacts.png"]


def draw_fig10(ax, log, scenario, title: str | None = None) -> None:
    """Fig. 10: the robots' true rod mounts in MuJoCo, the rod every ROD_EVERY_S; dashed, the
    mounts as the estimators saw them."""
    a = log.arrays()
    draw_map(ax, scenario, a["t"], a["mounts"][:, :, :2], a["est_mounts"][:, :, :2], "robot", title,
             dashed="estimated")
    ax.plot(*scenario.goals[0:2], "x", color=COLORS[0])
    ax.plot(*scenario.goals[2:4], "x", color=COLORS[1])


def draw_fig11(axes, log) -> None:
    """Fig. 11: the planner's safe velocities and the robots' actual mount velocities."""
    a = log.arrays()
    labels = ("ẋ₁", "ẏ₁", "ẋ₂", "ẏ₂")
    actual = a["mount_velocity"][:, :, :2].reshape(len(a["t"]), 4)
    for j, ax in enumerate(axes):
        ax.plot(a["t"], actual[:, j], lw=0.6, color="0.5", label="actual (MuJoCo)")
        ax.plot(a["t"], a["u"][:, j], lw=1.2, color=COLORS[j // 2], label="safe optimal (planner)")
        ax.set_ylabel(f"{labels[j]} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("t [s]")


def draw_fig12(axes, log, scenario) -> None:
    """Fig. 12: h per agent per obstacle over time (true mounts) and the whole rod's; h < 0 red."""
    a = log.arrays()
    t = a["t"]
    hp = a["h_points"]
    for i, ax in enumerate(axes[:2]):
        for k in range(hp.shape[1]):
            ax.plot(t, hp[:, k, i], lw=1, label=f"obstacle {k + 1}")
        ax.set_ylabel(f"h, agent {i + 1} [m]")
    axes[2].plot(t, a["h_rod"], lw=1)
    axes[2].set_ylabel("h, whole rod [m]")
    for ax in axes:
        lo = min(-0.12 * ax.get_ylim()[1], ax.get_ylim()[0])
        ax.axhspan(lo, 0.0, color="red", alpha=0.2, lw=0)
        ax.set_ylim(lo, None)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6, ncol=4)
    axes[-1].set_xlabel("t [s]")


def save_mujoco_figures(out: Path, log, scenario, prefix: str = "") -> list[str]:
    """fig10_trajectories.png, fig11_velocities.png, fig12_cbf.png of one MuJoCo pair run."""
    names = [f"{prefix}fig10_trajectories.png", f"{prefix}fig11_velocities.png", f"{prefix}fig12_cbf.png"]
    fig, ax = plt.subplots(figsize=(7, 4))
    draw_fig10(ax, log, scenario, f"{scenario.name}: {' + '.join(log.robots)} in MuJoCo (true mounts)")
    ax.legend(fontsize=7)
    _save(fig, out / names[0], 120)
    fig, axes = plt.subplots(4, 1, figsize=(9, 7), sharex=True)
    draw_fig11(axes, log)
    fig.suptitle(f"{scenario.name}: safe optimal vs actual velocities")
    _save(fig, out / names[1], 120)
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    draw_fig12(axes, log, scenario)
    fig.suptitle(f"{scenario.name}: obstacle CBFs of the true mounts (red: unsafe)")
    _save(fig, out / names[2], 120)
    return names


def save_mujoco_panels(out: Path, runs: list) -> list[str]:
    """The paper's Fig. 10 / 11 / 12 for several scenarios side by side: runs = [(name, log, scenario)]."""
    n = len(runs)
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.6))
    for ax, (name, log, s) in zip(np.atleast_1d(axes), runs):
        draw_fig10(ax, log, s, name)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    _save(fig, out / "fig10_trajectories.png", 120)
    fig, axes = plt.subplots(4, n, figsize=(5 * n, 7), sharex="col", squeeze=False)
    for c, (name, log, s) in enumerate(runs):
        draw_fig11(axes[:, c], log)
        axes[0, c].set_title(name)
    _save(fig, out / "fig11_velocities.png", 120)
    fig, axes = plt.subplots(3, n, figsize=(5 * n, 7), sharex="col", squeeze=False)
    for c, (name, log, s) in enumerate(runs):
        draw_fig12(axes[:, c], log, s)
        axes[0, c].set_title(name)
    _save(fig, out / "fig12_cbf.png", 120)
    return ["fig10_trajectories.png", "fig11_velocities.png", "fig12_cbf.png"]


def save_campaign(out: Path, rows: list, stats: dict, formulations) -> list[str]:
    """A campaign's figures: success rates with their 95 % intervals, and the distributions
    (ECDF) of min h and of time to goal, one line per formulation."""
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(formulations), 3.2))
    for k, f in enumerate(formulations):
        s = stats[f]
        low, high = s["ci95"]
        ax.bar(k, 100 * s["rate"], color=f"C{k}", width=0.6)
        ax.errorbar(k, 100 * s["rate"], yerr=[[100 * (s["rate"] - low)], [100 * (high - s["rate"])]],
                    color="k", capsize=6)
        ax.text(k, 2, f"{s['successes']}/{s['runs']}", ha="center", color="w")
    ax.set_xticks(range(len(formulations)), formulations)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success [%] (95 % Clopper–Pearson)")
    fig.tight_layout()
    fig.savefig(out / "success_rate.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for k, f in enumerate(formulations):
        rs = [r for r in rows if r["formulation"] == f]
        h = np.sort([min(r["min_agent_h_m"], r["min_whole_rod_h_m"]) for r in rs if r["min_agent_h_m"] is not None])
        t = np.sort([r["time_to_goal_s"] for r in rs if r["time_to_goal_s"] is not None])
        for ax, x in ((axes[0], h), (axes[1], t)):
            if x.size:
                ax.step(x, np.arange(1, x.size + 1) / len(rs), where="post", color=f"C{k}", label=f)
    axes[0].axvline(0.0, color="k", lw=0.8, ls="--")
    axes[0].set_xlabel("min h over the run (agents, whole rod) [m]")
    axes[1].set_xlabel("time to goal [s] (runs that arrived)")
    for ax in axes:
        ax.set_ylabel("fraction of runs")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "distributions.png", dpi=120)
    plt.close(fig)
    return ["success_rate.png", "distributions.png"]


def save_certificate(out: Path, rows: list) -> list[str]:
    """A randomized campaign's figures: the ECDF of each run's true minimum clearance beside the
    one the robots estimated, and each run's outcome against its largest push and its payload
    (and against friction: where safety ends)."""
    rs = [r for r in rows if r["min_agent_h_m"] is not None]
    fig, ax = plt.subplots(figsize=(5.6, 3.6))
    for key, label, color in (("true", "by truth", "C0"), ("est", "as estimated", "C1")):
        h = np.sort([min(r["min_agent_h_m"], r["min_whole_rod_h_m"]) if key == "true" else r["est_min_h_m"]
                     for r in rs if key == "true" or r["est_min_h_m"] is not None])
        if h.size:
            ax.step(h, np.arange(1, h.size + 1) / h.size, where="post", color=color, label=label)
    ax.axvline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("min clearance over the run (agents, whole rod) [m]")
    ax.set_ylabel("fraction of runs")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "clearance_ecdf.png", dpi=120)
    plt.close(fig)

    def outcome(r):
        return "violation" if r["violation"] else ("not at goal" if not r["reached_goal"] else "success")

    colors = {"success": "C2", "not at goal": "C1", "violation": "C3"}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, (x, xlabel) in zip(axes, (("push_max_n", "largest push [N]"), ("friction", "ground friction [-]"))):
        for name, color in colors.items():
            picked = [r for r in rows if r["error"] is None and outcome(r) == name and r[x] is not None]
            ax.scatter([r[x] for r in picked], [r["payload_kg"] or 0.0 for r in picked], s=12, color=color,
                       label=f"{name} ({len(picked)})", alpha=0.8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("payload on the rod [kg]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "outcomes.png", dpi=120)
    plt.close(fig)
    return ["clearance_ecdf.png", "outcomes.png"]


def _formation_paths(ax, f, t: np.ndarray, phi: np.ndarray, title: str) -> None:
    """Obstacles, each agent's path and every rod every ROD_EVERY_S, from φ (T, 2N) [m]."""
    for ob in f.obstacles:
        ax.add_patch(plt.Circle(ob.center, ob.radius, color="0.6", alpha=0.6, lw=0))
    xy = phi.reshape(len(t), f.n_agents, 2)
    every = max(1, int(round(ROD_EVERY_S / (t[1] - t[0]))))
    for k in range(0, len(t), every):
        for rod in f.rods:
            i, j = rod.agents
            ax.plot(xy[k, [i, j], 0], xy[k, [i, j], 1], "k-", lw=0.8, alpha=0.6)
    for i in range(f.n_agents):
        ax.plot(xy[:, i, 0], xy[:, i, 1], "-", color=f"C{i}", lw=1.5, label=f"agent {i + 1}")
    ax.plot(f.starts[:, 0], f.starts[:, 1], "ko", ms=4, label="start")
    ax.plot(f.goals[:, 0], f.goals[:, 1], "k*", ms=8, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title)


def save_formation(path: Path, run) -> None:
    """N agents on their rods: obstacles, each agent's path, every rod every ROD_EVERY_S (left);
    each rod's length against its band (right)."""
    f = run.formation
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.5, 1]})
    _formation_paths(ax, f, run.t, run.phi, f"{f.name}: {f.n_agents} agents, {len(f.rods)} rods ({f.topology})")
    eps = f.planner.epsilon
    for k, rod in enumerate(f.rods):
        pair = f.rod_pair(rod, run.phi)
        bx.plot(run.t, np.linalg.norm(pair[:, 0:2] - pair[:, 2:4], axis=1) - rod.length, lw=1,
                label=f"rod {k + 1} (agents {rod.agents[0] + 1}–{rod.agents[1] + 1})")
    lengths = {rod.length for rod in f.rods}
    for length in lengths:
        for sign in (-1, 1):
            bx.axhline(np.sqrt((1 + sign * eps) * length**2) - length, color="k", ls="--", lw=0.8)
    bx.set_xlabel("t [s]")
    bx.set_ylabel("rod length − L [m] (band dashed)")
    bx.ticklabel_format(axis="y", useOffset=False, style="sci", scilimits=(-3, 3))
    bx.grid(alpha=0.3)
    bx.legend(loc="best", fontsize=7)
    _save(fig, path, 120)


def save_team(path: Path, log) -> None:
    """N robots on rods in MuJoCo: the true mounts' paths and rods (left); each robot's true base
    height against its fall height (right)."""
    from safecoop.models import robot as robot_models

    f, a = log.formation, log.columns
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.5, 1]})
    _formation_paths(ax, f, a["t"], a["mounts"][:, :, :2].reshape(len(a["t"]), -1),
                     f"{f.name}: {' + '.join(log.robots)} in MuJoCo (true mounts)")
    for i, name in enumerate(log.robots):
        bx.plot(a["t"], a["base"][:, i, 2], color=f"C{i}", lw=1, label=f"robot {i + 1}")
        bx.axhline(robot_models.load(name).fall_height, color=f"C{i}", ls="--", lw=0.8)
    bx.set_xlabel("t [s]")
    bx.set_ylabel("true base height [m] (fall height dashed)")
    bx.grid(alpha=0.3)
    bx.legend(loc="best", fontsize=7)
    _save(fig, path, 120)
