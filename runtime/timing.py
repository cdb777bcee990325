"""Timing reports of real-time runs: the spread of a sample of periods or latencies, and a run's
deadlines (the twin, the real robots, the async MPC all report through these)."""

from __future__ import annotations

import numpy as np


def spread(x: np.ndarray, suffix: str = "") -> dict:
    """{median, p99, max}`suffix` of x, or {} when x is empty (timing reports)."""
    if x.size == 0:
        return {}
    return {f"median{suffix}": float(np.median(x)), f"p99{suffix}": float(np.percentile(x, 99)),
            f"max{suffix}": float(x.max())}


def deadlines(loop_period: dict, packet_periods: list[dict], overruns: int, control_us) -> dict:
    """A real-time run's timing: the control loop's period [ms] (`loop_period_stats`), the
    intervals between packets on the wire of the worst link (`period_stats` of each), the grid
    points missed plus the loop iterations that spanned more than one tick, and the
    controller's latency [µs] per iteration."""
    control_us = np.asarray(control_us, dtype=float)
    keys = ("median_ms", "p99_ms", "max_ms")
    return {"control_period_ms": {k: loop_period.get(k) for k in keys},
            "packet_interval_ms": {k: max((p[k] for p in packet_periods if k in p), default=None) for k in keys},
            "missed_deadlines": int(max(p.get("missed_ticks", 0) for p in packet_periods) + overruns),
            "controller_latency_us": spread(control_us)}
