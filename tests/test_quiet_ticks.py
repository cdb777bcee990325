"""The quiet ticks in one C call (`runtime/quiet_ticks`) are the Python loop's ticks, to the bit."""

from dataclasses import replace

import numpy as np
import pytest

from safecoop.runtime import cooperative
from safecoop.runtime.backends.mujoco_backend import MujocoBackend
from safecoop.runtime.backends.perturbation import Perturbation
from safecoop.runtime.loop import Every, Push, push_edges
from safecoop.runtime.quiet_ticks import QuietTicks
from safecoop.runtime.stacks.team import TeamStack


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


@pytest.fixture
def spy(monkeypatch):
    """Counts the quiet ticks run in C and the pending ticks; keeps every stack and backend made."""
    seen = {"done": 0, "pending": 0, "stacks": [], "backends": []}
    call, init, from_scene = QuietTicks.__call__, TeamStack.__init__, MujocoBackend.from_scene.__func__

    def counted(self, k, limit):
        done, pending = call(self, k, limit)
        seen["done"] += done
        seen["pending"] += pending
        return done, pending

    def kept_stack(self, *args, **kwargs):
        init(self, *args, **kwargs)
        seen["stacks"].append(self)

    def kept_backend(cls, *args, **kwargs):
        seen["backends"].append(from_scene(cls, *args, **kwargs))
        return seen["backends"][-1]

    monkeypatch.setattr(QuietTicks, "__call__", counted)
    monkeypatch.setattr(TeamStack, "__init__", kept_stack)
    monkeypatch.setattr(MujocoBackend, "from_scene", classmethod(kept_backend))
    return seen


def _both(spy, scenario, duration, **kw):
    """The run in Python, then with its quiet ticks in C: the same log, controllers and plant."""
    slow = cooperative.run(scenario, duration, quiet_ticks=False, **kw)
    assert spy["done"] == 0
    fast = cooperative.run(scenario, duration, quiet_ticks=True, **kw)
    assert spy["done"] > 0.7 * fast.ticks  # most ticks ran in C
    assert slow.ticks == fast.ticks
    differ = [k for k in slow.columns if k != "control_us" and not _same(slow.columns[k], fast.columns[k])]
    assert not differ, differ
    assert slow.wbc_failures == fast.wbc_failures and slow.mpc_failures == fast.mpc_failures
    assert fast.control_us.shape == slow.control_us.shape and np.all(fast.control_us > 0)
    (a, b), (plant_a, plant_b) = spy["stacks"], spy["backends"]
    for wa, wb, ea, eb in zip(a.wbc, b.wbc, a.estimators, b.estimators):
        assert (wa.ticks, wa.failures, wa._failed_in_row, ea.ticks) == (wb.ticks, wb.failures, wb._failed_in_row,
                                                                         eb.ticks)
        assert _same(wa.last_tau, wb.last_tau) and _same(ea.x, eb.x) and _same(ea.P, eb.P)
    if plant_a._delay is not None:
        assert (plant_a._delay._head, plant_a._delay._started) == (plant_b._delay._head, plant_b._delay._started)
    return slow, fast, plant_a, plant_b


def test_a_pushed_payload_carrying_pair_with_latency_runs_the_same_bits(spy, paper_scenarios):
    """A push starting and ending off the 200 Hz grid, 2 ms of latency (the FIFO in C), a payload."""
    push = Push(0, 1.0005, 0.3131, (30.0, 10.0, 0.0))
    slow, _, plant_a, plant_b = _both(spy, paper_scenarios["paper-4"], 2.5, pushes=(push,),
                                      perturbation=Perturbation(latency_s=0.002, payload_kg=1.0))
    assert slow.ticks == 2500 and plant_a._delay is not None
    assert _same(plant_a.data.qpos, plant_b.data.qpos) and _same(plant_a.data.ctrl, plant_b.data.ctrl)
    assert _same(plant_a._delay._rows, plant_b._delay._rows)


def test_failed_whole_body_qps_on_quiet_ticks_fall_back_as_in_python(spy, paper_scenarios):
    """A shove no A1 holds: the QPs fail on quiet ticks, each booked and answered in Python."""
    slow, *_ = _both(spy, paper_scenarios["paper-4"], 2.0, pushes=(Push(0, 1.0005, 0.6, (400.0, 300.0, 0.0)),))
    assert sum(slow.wbc_failures) > 0 and spy["pending"] > 0


def test_a_run_that_settles_ends_on_the_same_tick(spy, paper_scenarios):
    """Nothing to do: the pair stands, and `settle_s` ends the run on a quiet tick, the last of
    its C call: neither the plant nor the controllers run past it."""
    s = paper_scenarios["paper-4"]
    slow, _, plant_a, plant_b = _both(spy, replace(s, goals=s.starts.copy()), 4.0, settle_s=0.5013)
    assert 1000 < slow.ticks < 4000 and (slow.ticks - 1) % 5 != 0  # the last tick was a quiet one
    assert plant_a.data.time == plant_b.data.time and _same(plant_a.data.qpos, plant_b.data.qpos)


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
