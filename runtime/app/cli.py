"""`safecoop` command line: generate, build, plan, reproduce, walk, bench, scenarios.

Only `generate` and the benchmarks' baselines import CasADi or Pinocchio, lazily; running the
controllers needs the compiled libraries, numpy, a QP solver and MuJoCo.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

from safecoop.models import robot as robot_models
from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError, SafecoopError
from safecoop.models.world import BASE_RATE_HZ

OUTPUT_MARKER = ".safecoop-output"


def _prepare_out(path: Path, force: bool) -> Path:
    """Create DIR; refuse to write into a non-empty directory safecoop did not make."""
    if path.exists() and not path.is_dir():
        raise InputError(str(path), "--out", "exists and is not a directory")
    if path.exists() and any(path.iterdir()) and not (path / OUTPUT_MARKER).exists() and not force:
        raise InputError(str(path), "--out", "is a non-empty directory safecoop did not create; "
                                             "choose another --out or pass --force")
    path.mkdir(parents=True, exist_ok=True)
    (path / OUTPUT_MARKER).write_text("written by safecoop; files here are overwritten by reruns\n")
    return path


def _positive(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return value
    return parse


def _finite(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _seed(text):
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"seed must be a non-negative integer, got {text!r}")
    return int(text)


def _load_scenario(args) -> scenarios.Scenario:
    s = scenarios.load(args.scenario)
    overrides = {}
    if getattr(args, "paper_plain", False):
        overrides.update(scenarios.FORMULATIONS["paper-plain"])
    if getattr(args, "solver", None):
        overrides["solver"] = args.solver
    s = s.with_planner(**overrides) if overrides else s
    if getattr(args, "robots", None):
        s = dataclasses.replace(s, robots=_robot_names(args, 2))
    return s


def _robot_names(args, n: int) -> tuple:
    """--robots: one robot of models/robots/ per agent, agent 1 first."""
    names = [name.strip() for name in args.robots.split(",")]
    known = robot_models.available()
    if len(names) != n or any(name not in known for name in names):
        count, example = ("two", "a1,go2") if n == 2 else (str(n), ",".join(["a1"] * n))
        raise InputError("--robots", None, f"{args.robots!r} is not allowed: {count} of {', '.join(known)}, "
                         f"agent 1 first (e.g. {example})")
    return tuple(names)


def _robot(name: str) -> str:
    robot_models.load(name)  # a one-line error naming the known robots
    return name


# -- commands ------------------------------------------------------------------------------
def cmd_generate(args) -> int:
    from safecoop.codegen import emitter  # CasADi lives here

    if args.eta is not None and not 0 <= args.eta <= 64:
        raise InputError("--eta", None, f"{args.eta} is not allowed: an integer in 0..64")
    current = emitter.options_from_manifest()
    robots = tuple(current.robots) + tuple(_robot(name) for name in args.robot or ())
    options = emitter.GenerationOptions(eta=current.eta if args.eta is None else args.eta, robots=robots)
    if args.check:
        stale = emitter.stale_files(options=options)
        if stale:
            print(f"generated/ is stale: {', '.join(stale)} differ from the models; "
                  "run `safecoop generate`", file=sys.stderr)
            return 1
        print("generated/ matches the models")
        return 0
    changed = emitter.generate(options=options)
    print(f"generated/: {len(changed)} file(s) changed" + (f": {', '.join(changed)}" if changed else ""))
    return cmd_build(args)


def cmd_build(args) -> int:
    from safecoop.codegen import build

    try:
        paths = build.build_all()
    except build.BuildError as exc:
        raise SafecoopError(str(exc)) from None
    print("built " + ", ".join(str(p) for p in paths))
    return 0


def _pushes(args, n_robots: int = 2) -> tuple:
    from ..loop import Push

    return tuple(Push.parse(text, n_robots) for text in (args.push or []))


def cmd_plan_formation(args) -> int:
    """`plan` of a formation file (N agents, `[[rods]]`): the planner on its planar plant, or
    with `--layers planner,mpc,wbc` the N robots in MuJoCo."""
    from safecoop.models import formation as formations

    from .. import formation
    from . import plots

    layers = args.layers.replace(" ", "")
    if layers not in ("planner", "planner,mpc,wbc"):
        raise InputError("--layers", None, f"{args.layers!r} is not allowed for {args.scenario}: planner, or "
                                           "planner,mpc,wbc (an N-robot formation has no SRB-plant run)")
    robots_only = (("--push", args.push), ("--robots", args.robots))
    unsupported = (("--open-loop-planner", args.open_loop_planner), ("--video", args.video),
                   ("--backend", args.backend != "mujoco"), ("--faults", args.faults), ("--link", args.link),
                   ("--power-budget", args.power_budget), ("--state-timeout", args.state_timeout),
                   ("--estimator", args.estimator != "kf"),
                   ("--async-mpc", args.async_mpc))
    for flag, given in robots_only + unsupported if layers == "planner" else unsupported:
        if given:
            raise InputError(flag, None, "needs robots: use --layers planner,mpc,wbc" if layers == "planner"
                             else "is for the pair: an N-robot formation runs in MuJoCo in process, "
                                  "with Kalman filters and its planner fed by them")
    f = formations.load(args.scenario)
    overrides = dict(scenarios.FORMULATIONS["paper-plain"]) if args.paper_plain else {}
    if args.solver:
        overrides["solver"] = args.solver
    f = f.with_planner(**overrides)
    if layers == "planner,mpc,wbc":
        return _plan_formation_mujoco(args, f)
    out = _prepare_out(Path(args.out), args.force)
    run = formation.run(f, args.duration, noise_db=args.noise_db, seed=args.seed,
                        progress=_progress_bar(f.name))
    summary = formation.summary(run)
    summary["noise_db"], summary["seed"] = args.noise_db, args.seed
    formation.write_csv(out / "trajectory.csv", run)
    plots.save_formation(out / "trajectory.png", run)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(formation.one_line(summary))
    print(f"wrote {out}/summary.json, trajectory.csv, trajectory.png")
    return 0


def _plan_formation_mujoco(args, f) -> int:
    from .. import formation_mujoco
    from . import plots

    robots = _robot_names(args, f.n_agents) if args.robots else None
    pushes = _pushes(args, f.n_agents)
    out = _prepare_out(Path(args.out), args.force)
    log = formation_mujoco.run(f, args.duration, progress=_progress_bar(f"MuJoCo {f.name}"), robots=robots,
                               pushes=pushes)
    summary = {"scenario": f.name, "layers": "planner,mpc,wbc", "mujoco": formation_mujoco.summary(log)}
    formation_mujoco.write_csv(out / "mujoco.csv", log)
    plots.save_team(out / "trajectory.png", log)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(formation_mujoco.one_line(summary["mujoco"]))
    print(f"wrote {out}/summary.json, mujoco.csv, trajectory.png")
    return 0


def cmd_plan(args) -> int:
    from safecoop.models import formation as formations

    if formations.is_formation(args.scenario):
        return cmd_plan_formation(args)
    layers = [layer.strip() for layer in args.layers.split(",")]
    if layers not in (["planner"], ["planner", "mpc"], ["planner", "mpc", "wbc"]):
        raise InputError("--layers", None,
                         f"{args.layers!r} is not allowed: planner, planner,mpc or planner,mpc,wbc")
    for flag, given in (("--push", args.push), ("--video", args.video), ("--robots", args.robots),
                        ("--backend", args.backend != "mujoco"), ("--faults", args.faults), ("--link", args.link),
                        ("--power-budget", args.power_budget), ("--state-timeout", args.state_timeout),
                        ("--async-mpc", args.async_mpc)):
        if given and "wbc" not in layers:
            raise InputError(flag, None, "needs the robots: use --layers planner,mpc,wbc")
    pushes = _pushes(args)
    faults = _faults(args)
    addresses = _addresses(args, 2) if "wbc" in layers else None
    link_options = _link_options(args)
    if args.async_mpc and args.backend == "mujoco":
        raise InputError("--async-mpc", None, "needs --backend twin or a1 (in process, time is the simulator's)")
    if args.video and args.backend == "mujoco":
        from . import video

        video.prepare_offscreen()  # before MuJoCo is imported
    from . import outputs

    s = _load_scenario(args)
    if "wbc" in layers:
        from ..backends.twin import check_backend

        for robot in s.robots:
            check_backend(args.backend, robot, args.estimator, video=args.video)
    fixes = _pose_fix_options(args)  # checked before anything is written
    out = _prepare_out(Path(args.out), args.force)
    if layers == ["planner"]:
        summary = outputs.plan(s, out, duration=args.duration, noise_db=args.noise_db, seed=args.seed)
        print(outputs.one_line(summary))
        written = ["summary.json", "trajectory.csv", "trajectory.png", "rod_length.png"]
    elif layers == ["planner", "mpc"]:
        summary = {"scenario": s.name, "layers": "planner,mpc",
                   "mpc": outputs.plan_layered(s, out, args.duration, progress=_progress_bar("planner,mpc"))}
        print(f"{s.name} mpc: {outputs.one_line_mpc(summary['mpc'])}")
        written = ["summary.json", "trajectory.csv", "mpc.csv", "com_tracking.png", "grf.png", "lambda.png"]
    else:
        summary = {"scenario": s.name, "layers": "planner,mpc,wbc",
                   "mujoco": outputs.plan_mujoco(s, out, args.duration, progress=_progress_bar("MuJoCo pair"),
                                                 estimator=args.estimator, pushes=pushes,
                                                 open_loop=args.open_loop_planner, video=args.video,
                                                 backend=args.backend, faults=faults, addresses=addresses,
                                                 link_options=link_options, async_mpc=args.async_mpc,
                                                 **fixes)}
        print(f"{s.name} mujoco: {outputs.one_line_mujoco(summary['mujoco'])}")
        written = ["summary.json", *summary["mujoco"]["files"]]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out}/{', '.join(written)}")
    return _latched_exit(summary.get("mujoco", summary))


def _pose_fix_options(args) -> dict:
    """--mocap / --pose-feed as `cooperative.run`'s keywords, checked (MuJoCo pair, filters)."""
    from ..pose_fix import parse_feed, parse_mocap

    given = [name for name, value in (("--mocap", args.mocap), ("--pose-feed", args.pose_feed)) if value is not None]
    if not given:
        return {}
    if len(given) == 2:
        raise InputError("--mocap", None, "--mocap and --pose-feed are two sources of pose fixes: choose one")
    if [layer.strip() for layer in args.layers.split(",")] != ["planner", "mpc", "wbc"] or args.estimator != "kf":
        raise InputError(given[0], None, "pose fixes are fused into the robots' Kalman filters: "
                                         "--layers planner,mpc,wbc --estimator kf")
    if args.mocap is not None and args.backend != "mujoco":
        raise InputError("--mocap", None, "emulates motion capture from the simulator's truth: --backend mujoco")
    if args.pose_feed is not None and args.backend == "mujoco":
        raise InputError("--pose-feed", None, "needs a run in real time (--backend twin or a1): the in-process "
                                              "simulation runs ahead of the wall clock the fixes are stamped in")
    try:
        return {"mocap": parse_mocap(args.mocap)} if args.mocap is not None else {"pose_feed": parse_feed(args.pose_feed)}
    except ValueError as exc:
        raise InputError(given[0], None, str(exc)) from None


LATCHED_EXIT = 3  # a real-time run whose link latched (the robots were damped)
STATE_TIMEOUT_MAX_MS = 100.0  # --state-timeout's ceiling: a lost link must still latch in time


def _addresses(args, n_robots: int):
    """--link (real A1s' addresses), checked: one per robot with --backend a1, none otherwise."""
    if args.backend != "a1":
        if args.link:
            raise InputError("--link", None, f"{args.link[0]!r} needs --backend a1 (real robots)")
        return None
    if not args.link:
        raise InputError("--link", None, f"--backend a1 needs one --link per robot ({n_robots}), e.g. "
                                         "--link 1=192.168.123.10:8007@8080")
    if args.push:
        raise InputError("--push", None, "is not allowed with --backend a1: a real robot is pushed by hand")
    from ..backends.a1_pair import parse_robot_specs

    return parse_robot_specs(args.link, n_robots)


def _link_options(args) -> dict:
    """The link's limits from the command line (--power-budget, --state-timeout), for twin and a1 runs."""
    given = {"power_budget": args.power_budget,
             "timeout": None if args.state_timeout is None else args.state_timeout * 1e-3}
    for flag, value in (("--power-budget", args.power_budget), ("--state-timeout", args.state_timeout)):
        if value is not None and args.backend == "mujoco":
            raise InputError(flag, None, "needs --backend twin or a1 (the link's limit)")
    if args.state_timeout is not None and args.state_timeout > STATE_TIMEOUT_MAX_MS:
        raise InputError("--state-timeout", None, f"{args.state_timeout:g} ms is not allowed: at most "
                                                  f"{STATE_TIMEOUT_MAX_MS:g} ms (a robot falls in less without commands)")
    return {name: value for name, value in given.items() if value is not None}


def _faults(args):
    """--faults (the twin's), checked; None without it."""
    if args.faults is None:
        return None
    if args.backend != "twin":
        raise InputError("--faults", None, f"{args.faults!r} needs --backend twin")
    from ..backends.twin import TwinFaults

    return TwinFaults.parse(args.faults)


def _latched_exit(summary: dict) -> int:
    """3 if the link latched (the robots were damped); 1 if the controller never ran for another
    reason (a stand-up that did not reach the pose); else 0."""
    safety = summary.get("safety")
    if safety and safety["latched"]:
        print(f"safecoop: the link latched: {safety['reason']} (the robots were damped)", file=sys.stderr)
        return LATCHED_EXIT
    if not summary.get("ran", True):
        why = (summary.get("link") or {}).get("posture", {}).get("stopped") or summary.get("controller_error")
        print(f"safecoop: the controller never ran: {why}", file=sys.stderr)
        return 1
    return 0


def cmd_reproduce(args) -> int:
    from . import video

    try:
        video.prepare_offscreen()  # snapshots if a GL provider is there
    except SafecoopError as exc:
        print(f"safecoop: note: {exc}; reproduce continues without snapshots", file=sys.stderr)
    from . import outputs

    out = _prepare_out(Path(args.out), args.force)
    started = time.time()
    outputs.reproduce(out, duration=args.duration, seed=args.seed, log=print)
    written = sorted(p.name for p in out.iterdir()  # what this run wrote, snapshots or not
                     if not p.name.startswith(".") and p.stat().st_mtime >= started - 1.0)
    print(f"wrote {out}/" + ", ".join(written))
    return 0


WALK_LIMITS = {"vx": 0.6, "vy": 0.4, "wz": 1.0}  # commands the controller is tested for


def cmd_walk(args) -> int:
    robot = _robot(args.robot)
    for name, limit in WALK_LIMITS.items():
        value = getattr(args, name)
        if abs(value) > limit:
            raise InputError(f"--{name}", None, f"{value} is not allowed: |{name}| ≤ {limit}")
    pushes = _pushes(args, n_robots=1)
    if args.viewer and not os.environ.get("DISPLAY"):
        raise SafecoopError("--viewer needs a display and DISPLAY is not set; "
                            "use --video for an offscreen MP4 instead")
    if args.video and args.backend == "mujoco":
        from . import video

        video.prepare_offscreen()  # before MuJoCo is imported
    from .. import walk
    from ..backends.twin import check_backend
    from . import plots

    check_backend(args.backend, robot, args.estimator, video=args.video or args.viewer)
    faults = _faults(args)
    addresses = _addresses(args, 1)
    link_options = _link_options(args)
    out = _prepare_out(Path(args.out), args.force)
    open_viewer = None
    if args.viewer:
        import mujoco.viewer

        open_viewer = mujoco.viewer.launch_passive
    fps = 25.0
    log = walk.run(walk.Command(args.vx, args.vy, args.wz), args.duration, pushes=pushes,
                   progress=_progress_bar("walk"), record_every=int(BASE_RATE_HZ / fps) if args.video else 0,
                   open_viewer=open_viewer, estimator=args.estimator, robot=robot, backend=args.backend,
                   faults=faults, addresses=addresses, link_options=link_options)
    summary = walk.summary(log)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not summary["ran"]:
        print(f"walk: the controller never ran; wrote {out}/summary.json")
        return _latched_exit(summary)
    walk.write_csv(out / "walk.csv", log)
    written = ["summary.json", "walk.csv", *plots.save_walk(out, log)]
    e = summary["velocity_rms_error_m_per_s"]
    est = summary["estimator_error"]
    estimator = ("judged on the estimate (no truth on a real robot)" if est is None else
                 f"estimator ({summary['estimator']}): velocity RMS {max(est['velocity_rms_m_per_s']):.3f} m/s, "
                 f"drift {est['horizontal_drift_m']:.3f} m, height max {100 * est['height_max_m']:.2f} cm")
    print(f"walk: RMS velocity error vx {e['vx']:.3f} vy {e['vy']:.3f} m/s, yaw rate "
          f"{summary['yaw_rate_rms_error_rad_per_s']:.3f} rad/s; fell={summary['fell']}; WBC "
          f"{100 * summary['wbc_success_rate']:.2f} % solved; |τ| ≤ {summary['torque_max_N_m']:.1f} N m; "
          f"{estimator}; real-time factor {summary['real_time_factor']:.2f}")
    if "deadlines" in summary:
        d, link = summary["deadlines"], summary["link"]
        period = {k: "n/a" if v is None else f"{v:.3f} ms" for k, v in d["control_period_ms"].items()}
        packets = d["packet_interval_ms"]
        print(f"{args.backend}: control period median {period['median_ms']}, p99 {period['p99_ms']}, max "
              f"{period['max_ms']} (packets p99 {packets['p99_ms'] or float('nan'):.3f} ms); "
              f"{d['missed_deadlines']} missed deadlines; controller "
              f"{d['controller_latency_us']['median']:.0f} µs median; latched: "
              f"{link['latch_reason'] if link['latched'] else 'no'}")
    if args.video:
        from . import video

        path = video.write_video(log.model, log.qpos, out / "walk.mp4", fps)
        written.append(path.name)
    print(f"wrote {out}/{', '.join(written)}")
    return _latched_exit(summary)


def _progress_bar(label: str, unit: str = "tick"):
    """A tqdm bar over simulated ticks (or `unit`s, on stderr); call as progress(k, n)."""
    from tqdm import tqdm

    state = {"bar": None}

    def update(k: int, n: int) -> None:
        if state["bar"] is None:
            state["bar"] = tqdm(total=n, desc=label, unit=unit, unit_scale=unit == "tick", leave=False,
                                file=sys.stderr, mininterval=0.5)
        bar = state["bar"]
        bar.update(k - bar.n)
        if k >= n:
            bar.close()
    return update


def cmd_bench(args) -> int:
    from safecoop.models import formation as formations

    from . import bench

    if formations.is_formation(args.scenario):
        raise InputError("--scenario", None, f"{args.scenario!r} is a formation (N agents): the benchmarks "
                                             "run pair scenarios (paper-2, paper-3, paper-4, …)")

    if args.target == "loop":
        if args.ticks is not None:
            raise InputError("--ticks", None, "is not used by bench loop: give --duration SECONDS")
        low, high = bench.LOOP_DURATION_RANGE
        duration = 5.0 if args.duration is None else args.duration
        if not low <= duration <= high:  # also NaN
            raise InputError("--duration", None, f"{args.duration:g} is not allowed: {low:g} … {high:g} s "
                                                 "for bench loop")
        result = bench.pair_loop(duration=duration, scenario_name=args.scenario)
        print(json.dumps(result, indent=2) if args.json else bench.format_loop_table(result))
        return 0
    if args.duration is not None:
        raise InputError("--duration", None, f"is only for bench loop; bench {args.target} takes --ticks N")
    minimum = {"planner": 2000, "mpc": 500, "wbc": 2000}[args.target]
    if args.ticks is not None and args.ticks < minimum:
        raise InputError("--ticks", None, f"{args.ticks} is not allowed: ≥ {minimum} for bench {args.target}")
    if args.target == "planner":
        result = bench.planner(ticks=args.ticks or 4000, scenario_name=args.scenario)
        table = bench.format_table
    elif args.target == "mpc":
        result = bench.mpc(ticks=args.ticks or 1000, scenario_name=args.scenario)
        table = bench.format_mpc_table
    else:
        result = bench.wbc(ticks=args.ticks or 3000)
        table = bench.format_wbc_table
    print(json.dumps(result, indent=2) if args.json else table(result))
    return 0


def cmd_twin(args) -> int:
    """Serve the UDP twin on fixed ports until Ctrl-C (or --duration): for a controller in another
    process or on another machine, as it would talk to A1s."""
    import signal
    import threading

    from ..backends import mujoco_scene
    from ..backends.mujoco_backend import standing_state
    from ..backends.twin import TwinSpec, serve

    if args.robots not in (1, 2):
        raise InputError("--robots", None, f"{args.robots} is not allowed: 1, or 2 (on a 1 m rod)")
    if not 1 <= args.port <= 65535 - args.robots + 1:
        raise InputError("--port", None, f"{args.port} is not allowed: 1..{65535 - args.robots + 1}")
    faults = None
    if args.faults is not None:
        from ..backends.twin import TwinFaults

        faults = TwinFaults.parse(args.faults)
    if args.truth is not None and Path(args.truth).exists() and not args.force:
        raise InputError("--truth", None, f"{args.truth} exists: not overwritten without --force")
    if args.truth is not None and not Path(args.truth).resolve().parent.is_dir():
        raise InputError("--truth", None, f"{args.truth}: its directory does not exist")
    starts = [(0.0, -float(i)) for i in range(args.robots)]
    scene = mujoco_scene.SceneSpec(bases=tuple((*xy, 0.27) for xy in starts),
                                   rod_length=1.0 if args.robots == 2 else None)
    spec = TwinSpec(scene=scene, states=tuple(standing_state(xy) for xy in starts),
                    ports=tuple(args.port + i for i in range(args.robots)), host=args.host,
                    **({"faults": faults} if faults else {}), truth_path=args.truth, lying=args.lying)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def ready(ports):
        for i, port in enumerate(ports):
            print(f"twin: robot {i + 1} (A1) at {args.host}:{port}", flush=True)
        print("twin: serving at 1 kHz; Ctrl-C stops", flush=True)

    try:
        summary = serve(spec, ready, stop, duration=args.duration)
    except OSError as exc:
        raise SafecoopError(f"the twin cannot listen on {args.host}:{args.port}…: {exc.strerror or exc}") from None
    print(f"twin: {summary['steps']} physics steps, {summary['sent']} states sent, "
          f"{summary['bad_commands']} bad commands" + (f"; truth in {args.truth}" if args.truth else ""))
    return 0


def cmd_campaign(args) -> int:
    """Randomized runs on Dask (runtime/app/campaign.py): runs.csv, report.md, figures."""
    from safecoop.models import campaign as campaigns

    from . import campaign
    from . import outputs

    spec = campaigns.load(args.spec)
    if args.scheduler is not None and args.workers is not None:
        raise InputError("--workers", None, "is the local cluster's size: not used with --scheduler")
    workers = 2 if args.workers is None else args.workers
    if workers < 1:
        raise InputError("--workers", None, f"{workers} is not allowed: ≥ 1")
    campaigns.draw(spec, 0)  # an impossible field fails here, before anything runs
    if args.paper_plain and args.run is None:
        raise InputError("--paper-plain", None, "chooses the formulation of one --run N (a campaign's "
                                                "formulations are its [campaign] compare)")
    out = _prepare_out(Path(args.out), args.force)
    if args.run is not None:
        if not 0 <= args.run < spec.runs or spec.layers != "planner,mpc,wbc" or hasattr(spec.base, "rods"):
            raise InputError("--run", None, f"{args.run} is not allowed: a run 0..{spec.runs - 1} of a campaign "
                                            "of the pair in MuJoCo (layers = \"planner,mpc,wbc\")")
        summary = campaign.rerun(spec, args.run, out, "paper-plain" if args.paper_plain else "safecoop",
                                 progress=_progress_bar(f"run {args.run}"))
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"{summary['scenario']} mujoco: {outputs.one_line_mujoco(summary['mujoco'])}")
        print(f"wrote {out}/summary.json, run-{args.run:04d}.toml, {', '.join(summary['mujoco']['files'])}")
        return 0
    result = campaign.run(spec, out, workers=workers, scheduler=args.scheduler,
                          progress=_progress_bar("campaign", unit="run"), log=print)
    written = campaign.write_report(spec, out, result)
    for name, s in campaign.statistics(result["rows"], spec.compare).items():
        low, high = s["ci95"]
        print(f"{name}: {s['successes']}/{s['runs']} succeeded ({100 * s['rate']:.1f} %, 95 % interval "
              f"[{100 * low:.1f} %, {100 * high:.1f} %]), {s['collisions']} collisions, {s['errors']} errors")
    print(f"ran {result['ran']} rows in {result['wall_s']:.1f} s; wrote {out}/{', '.join(written)}")
    return 0


def cmd_scenarios(args) -> int:
    from safecoop.models import formation as formations

    for name in scenarios.available():
        if formations.is_formation(name):
            f = formations.load(name)
            print(f"{name:12s} {len(f.obstacles)} obstacles, {f.n_agents} agents on {len(f.rods)} rods "
                  f"({f.topology})  ({f.source})")
            continue
        s = scenarios.load(name)
        print(f"{name:12s} {len(s.obstacles)} obstacles, rod {s.rod_length} m  ({s.source})")
    return 0


def _robot_options(p, video: bool = True) -> None:
    p.add_argument("--estimator", choices=["kf", "truth"], default="kf",
                   help="base state: kf (Kalman filter on IMU + leg kinematics, default) or truth (debug)")
    p.add_argument("--push", action="append", metavar="AGENT,T,DURATION,FX,FY",
                   help="world-frame force [N] on that trunk from T for DURATION [s] (repeatable)")
    if video:
        p.add_argument("--video", action="store_true", help="render pair.mp4 and snapshots.png offscreen")


def _backend_options(p) -> None:
    p.add_argument("--backend", choices=["mujoco", "twin", "a1"], default="mujoco",
                   help="mujoco: the physics in this process (default); twin: the UDP twin (MuJoCo in "
                        "its own process behind the A1's wire protocol, in real time; A1s only); a1: real "
                        "A1s at --link addresses (stand up, run, sit down). A run whose link latches "
                        f"exits with {LATCHED_EXIT}")
    p.add_argument("--faults", default=None, metavar="NAME=VALUE,...",
                   help="twin only: loss=P, latency=S, reorder=P, duplicate=P, nan_at=T, silence_at=T, seed=N")
    p.add_argument("--power-budget", type=_positive("--power-budget"), default=None, metavar="W",
                   help="twin and a1: latch when Σ|τ·q̇| stays above W watts for 10 ms (default 1000, the "
                        "SDK's highest PowerProtect; 100–300 for a first bring-up)")
    p.add_argument("--state-timeout", type=_positive("--state-timeout"), default=None, metavar="MS",
                   help="twin and a1: latch when no fresh state arrived for MS milliseconds (default 15, "
                        "at most 100; a rehearsal against the twin on a shared machine may need 50)")
    p.add_argument("--link", action="append", default=None, metavar="N=IP:PORT@LOCALPORT[%%IFACE]",
                   help="a1 only, one per robot: robot N's low-level endpoint and this machine's UDP port "
                        "for it, e.g. 1=192.168.123.10:8007@8080 (%%eth1: bind to that interface)")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safecoop", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="regenerate generated/ from the CasADi models, then build")
    g.add_argument("--check", action="store_true", help="exit 1 and name stale files instead of writing")
    g.add_argument("--eta", type=int, default=None, help="rod points with a coordination CBF (default: as in manifest, else 4)")
    g.add_argument("--robot", action="append", metavar="NAME",
                   help="also generate this robot's full-order library (a file of models/robots/; "
                        "repeatable; the manifest keeps the list)")
    g.set_defaults(fn=cmd_generate)

    b = sub.add_parser("build", help="compile generated/ into .build/")
    b.set_defaults(fn=cmd_build)

    pl = sub.add_parser("plan", help="run the planner on a scenario and write summary, CSV and plots")
    pl.add_argument("scenario", help=f"a name ({', '.join(scenarios.available())}) or a .toml path")
    pl.add_argument("--out", required=True, help="output directory")
    pl.add_argument("--duration", type=_positive("--duration"), default=120.0, help="simulated seconds (default 120)")
    pl.add_argument("--noise-db", type=_finite, default=None, help="input noise power in dB, e.g. -43")
    pl.add_argument("--seed", type=_seed, default=0, help="noise seed (default 0)")
    pl.add_argument("--paper-plain", action="store_true",
                    help="the paper's continuous-time rod rows and no deadlock resolution")
    pl.add_argument("--solver", default=None, help="generated (the C tick, default), daqp, piqp or any qpsolvers backend")
    pl.add_argument("--layers", default="planner",
                    help="planner (default); planner,mpc (MPC on the nonlinear SRB plant, mpc.csv); "
                         "planner,mpc,wbc (two robots on the rod in MuJoCo, mujoco.csv, Fig. 10-12)")
    _robot_options(pl)
    pl.add_argument("--robots", default=None, metavar="R1,R2",
                    help="who carries the rod in MuJoCo, agent 1 first (default: the scenario's "
                         f"agents' robot, else a1; known: {', '.join(robot_models.available())})")
    _backend_options(pl)
    pl.add_argument("--async-mpc", action="store_true",
                    help="twin and a1: the MPC on its own thread, the 1 kHz loop never waits for it (on this "
                         "2-core machine with the twin it is worse; README, \"The UDP twin\")")
    pl.add_argument("--mocap", nargs="?", const="", default=None, metavar="rate=HZ,noise=M,latency=S,dropout=P",
                    help="MuJoCo pair: motion capture emulated from the truth, fused into the filters "
                         "(defaults rate=100,noise=0.002,latency=0.01,dropout=0.05; any subset, e.g. --mocap rate=50)")
    pl.add_argument("--pose-feed", default=None, metavar="udp:HOST:PORT",
                    help="twin and a1: pose fixes from UDP datagrams stamped in the wall clock (the layout: "
                         "runtime/pose_fix.py, README \"Pose fixes\"), fused into the filters")
    pl.add_argument("--open-loop-planner", action="store_true",
                    help="the planner integrates its own plan instead of reading the robots (MuJoCo runs)")
    pl.add_argument("--force", action="store_true", help="write into a non-empty foreign --out")
    pl.set_defaults(fn=cmd_plan)

    r = sub.add_parser("reproduce", help="the paper's scenarios: planner (with/without noise, Sec. V-A), "
                                         "planner + MPC on the SRB plant, both A1s in MuJoCo (Sec. V-B); "
                                         "figures and summary")
    r.add_argument("--out", default="results", help="output directory (default results/)")
    r.add_argument("--duration", type=_positive("--duration"), default=120.0)
    r.add_argument("--seed", type=_seed, default=0)
    r.add_argument("--force", action="store_true")
    r.set_defaults(fn=cmd_reproduce)

    be = sub.add_parser("bench", help="benchmarks (median/p99 against a baseline in the same run, "
                                      "one JSON shape)")
    be.add_argument("target", choices=["planner", "mpc", "wbc", "loop"],
                    help="one layer's tick, or loop: the MuJoCo pair with all three layers against "
                         "its physics alone")
    be.add_argument("--json", action="store_true")
    be.add_argument("--ticks", type=int, default=None,
                    help="recorded ticks to time (planner: ≥ 2000, default 4000; mpc: ≥ 500, "
                         "default 1000; wbc: ≥ 2000, default 3000)")
    be.add_argument("--duration", type=float, default=None,
                    help="bench loop only: simulated seconds, 0.5 … 600 (default 5)")
    be.add_argument("--scenario", default="paper-4")
    be.set_defaults(fn=cmd_bench)

    w = sub.add_parser("walk", help="one robot in MuJoCo: MPC + whole-body QP following a velocity command")
    w.add_argument("--robot", default="a1", help=f"one of {', '.join(robot_models.available())} (default a1)")
    w.add_argument("--vx", type=_finite, default=0.0, help="forward velocity, body frame [m/s]")
    w.add_argument("--vy", type=_finite, default=0.0, help="sideways velocity, body frame [m/s]")
    w.add_argument("--wz", type=_finite, default=0.0, help="yaw rate [rad/s]")
    w.add_argument("--duration", type=_positive("--duration"), default=10.0, help="seconds after 0.5 s settling")
    w.add_argument("--out", required=True)
    w.add_argument("--viewer", action="store_true", help="open MuJoCo's viewer (needs a display)")
    w.add_argument("--video", action="store_true", help="render walk.mp4 offscreen (MUJOCO_GL=osmesa)")
    _backend_options(w)
    _robot_options(w, video=False)
    w.add_argument("--force", action="store_true")
    w.set_defaults(fn=cmd_walk)

    tw = sub.add_parser("twin", help="serve the UDP twin (MuJoCo behind the A1's wire protocol) on fixed ports")
    tw.add_argument("--robots", type=int, default=1, help="1, or 2 on a 1 m rod (default 1)")
    tw.add_argument("--port", type=int, default=8007, help="robot 1's UDP port; robot i at PORT + i - 1")
    tw.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    tw.add_argument("--faults", default=None, metavar="NAME=VALUE,...",
                    help="loss=P, latency=S, reorder=P, duplicate=P, nan_at=T, silence_at=T, seed=N")
    tw.add_argument("--truth", default=None, help="write the truth CSV here when it stops")
    tw.add_argument("--lying", action="store_true",
                    help="start the robots lying on the ground, as A1s are switched on (rehearse "
                         "--backend a1's stand-up and sit-down against it)")
    tw.add_argument("--duration", type=_positive("--duration"), default=None,
                    help="stop after this many seconds (default: at Ctrl-C)")
    tw.add_argument("--force", action="store_true", help="overwrite --truth")
    tw.set_defaults(fn=cmd_twin)

    ca = sub.add_parser("campaign", help="many randomized runs on Dask: success rates with exact intervals")
    ca.add_argument("spec", help="a campaign TOML file ([campaign], [field], [disturbance], [randomize]: "
                                 "models/campaign.py)")
    ca.add_argument("--out", required=True, help="output directory; rerun into it to resume")
    ca.add_argument("--workers", type=int, default=None, help="local Dask worker processes (default 2)")
    ca.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (its workers run the rows)")
    ca.add_argument("--run", type=int, default=None, metavar="N",
                    help="run N alone (its field, pushes and plant draw), with every output of a single run "
                         "(mujoco.csv, figures): what the report's failures list")
    ca.add_argument("--paper-plain", action="store_true", help="with --run: under the paper's formulation")
    ca.add_argument("--force", action="store_true", help="write into a non-empty foreign --out")
    ca.set_defaults(fn=cmd_campaign)

    sc = sub.add_parser("scenarios", help="list the bundled scenarios")
    sc.set_defaults(fn=cmd_scenarios)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.fn(args)
    except SafecoopError as exc:
        print(f"safecoop: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("safecoop: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `safecoop … | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
