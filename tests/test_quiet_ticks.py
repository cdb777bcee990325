"""The quiet ticks in one C call (`stacks/quiet_ticks`) are the Python loop's ticks, to the bit."""

from dataclasses import replace

import numpy as np
import pytest

from safecoop.runtime import cooperative
from safecoop.runtime.backends.perturbation import Perturbation
from safecoop.runtime.loop import Every, Push, push_edges


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _both(scenario, duration, **kw):
    slow = cooperative.run(scenario, duration, quiet_ticks=False, **kw)
    fast = cooperative.run(scenario, duration, quiet_ticks=True, **kw)
    assert slow.ticks == fast.ticks
    differ = [k for k in slow.columns if k != "control_us" and not _same(slow.columns[k], fast.columns[k])]
    assert not differ, differ
    assert slow.wbc_failures == fast.wbc_failures and slow.mpc_failures == fast.mpc_failures
    assert fast.control_us.shape == slow.control_us.shape and np.all(fast.control_us > 0)
    return slow, fast


def test_a_pushed_payload_carrying_pair_with_latency_runs_the_same_bits(paper_scenarios):
    """A push starting and ending off the 200 Hz grid, 2 ms of latency (the FIFO in C), a payload."""
    push = Push(0, 1.0005, 0.3131, (30.0, 10.0, 0.0))
    slow, _ = _both(paper_scenarios["paper-4"], 2.5, pushes=(push,),
                    perturbation=Perturbation(latency_s=0.002, payload_kg=1.0))
    assert slow.ticks == 2500


def test_failed_whole_body_qps_on_quiet_ticks_fall_back_as_in_python(paper_scenarios):
    """A shove no A1 holds: the QPs fail on quiet ticks, each booked and answered in Python."""
    slow, _ = _both(paper_scenarios["paper-4"], 2.0, pushes=(Push(0, 1.0005, 0.6, (400.0, 300.0, 0.0)),))
    assert sum(slow.wbc_failures) > 0


def test_a_run_that_settles_ends_on_the_same_tick(paper_scenarios):
    """Nothing to do: the pair stands, and `settle_s` ends the run on a quiet tick inside a C call."""
    s = paper_scenarios["paper-4"]
    slow, _ = _both(replace(s, goals=s.starts.copy()), 4.0, settle_s=0.5013)
    assert 1000 < slow.ticks < 4000


def test_every_counts_the_ticks_before_its_layer_is_due():
    every = Every(5)
    assert every.quiet(0) == 0 and every(0)
    assert [every.quiet(k) for k in range(1, 5)] == [4, 3, 2, 1]
    assert every.quiet(5) == 0 and every(5) and every.quiet(6) == 4


@pytest.mark.parametrize("start, duration", [(1.0005, 0.3131), (0.0, 0.2), (2.0, 0.001)])
def test_push_edges_are_the_ticks_where_a_push_starts_or_ends(start, duration):
    dt, n = 0.001, 4000
    push = Push(0, start, duration, (1.0, 0.0, 0.0))
    active = np.array([push.active(k * dt) for k in range(n)])
    expected = np.flatnonzero(active != np.concatenate(([False], active[:-1])))
    assert list(push_edges((push,), dt, n)) == list(expected) and len(expected) == 2
