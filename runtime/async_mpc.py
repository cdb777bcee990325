"""The MPC off the 1 kHz thread, for real-time runs (twin, real robots).

At each of its 200 Hz ticks the control loop hands the MPC's inputs (state, rotations, foot
horizon, contacts, reference) to a worker thread and goes on with the last forces it adopted;
when a solution is ready, the next control tick adopts it. The solve itself is one call of the
generated tick, during which ctypes releases the GIL, and the loop's own wait for its grid
point is C too, so the worker runs in what was the loop's idle time: the loop never waits for
the MPC (except for the very first forces, which `TeamStack` waits for). A tick at which the
worker is still busy is skipped (counted), never queued, so a slow solve cannot build a backlog.
`stats` reports the latency from hand-over to poll [ms] and the ticks skipped. The control loop
tracks the age of the forces it uses: older than `stacks.team.MPC_STALE_TICKS`, they count as
a failed MPC for the fault policy. An exception in the worker is raised again in the control
thread at the next `poll` (the fault policy latches).

The in-process MuJoCo runs keep the synchronous MPC: there, time is the simulator's and a
thread would only make runs irreproducible. In real time it is opt-in (`plan --async-mpc`),
because on this 2-core machine, with the twin on one core, it is worse than the synchronous
MPC. Measured on paper-4 through the twin (2 % loss, 2 ms latency, 45 s): 4788 missed deadlines
against 1295 synchronous; the controller's median was 380 µs against 238. The worker has no
core of its own, and it takes the GIL from the loop for its Python part; the hand-over to
adoption was 1.0 ms median (2.1 ms p99). With a spare core, the solve (≈120 µs of C without the GIL) would overlap the
loop instead, but that is not measured here. Pinning the worker to the twin's CPU is worse
still: the worker, descheduled there while it held the GIL, stalled the loop for 14 ms, and
the link latched after 14 s (a calf above its speed limit).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from .mpc import MpcSolution, SrbMpc


class AsyncMpc:
    def __init__(self, mpc: SrbMpc, clock=time.perf_counter):
        self.mpc, self._clock = mpc, clock
        self._inputs = (np.zeros(mpc.nx), np.zeros(9 * mpc.n), np.zeros((mpc.N, mpc.nf)),
                        np.zeros((mpc.N, 4 * mpc.n)), np.zeros((mpc.N, mpc.nx)))
        self._request = threading.Event()
        self._lock = threading.Lock()  # guards _ready between the two threads
        self._busy = False
        self._ready: tuple | None = None  # (solution, hand-over time) not yet polled
        self._error: BaseException | None = None
        self._closed = False
        self._submitted_at = 0.0
        self.skipped = 0
        self.latencies_ms: list[float] = []
        self._thread = threading.Thread(target=self._work, name="safecoop-mpc", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        """A solve is running: the MPC's buffers are the worker's until it is done."""
        return self._busy

    def submit(self, x0, R_op, feet, contact, x_des) -> bool:
        """Hand one tick's inputs over (copied); False (skipped) while the last one is solving."""
        if self._busy:
            self.skipped += 1
            return False
        for buffer, value in zip(self._inputs, (x0, R_op, feet, contact, x_des)):
            buffer[:] = value
        self._busy = True
        self._submitted_at = self._clock()
        self._request.set()
        return True

    def poll(self) -> MpcSolution | None:
        """A solution not seen before, or None."""
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is None:
            return None
        self.latencies_ms.append((self._clock() - ready[1]) * 1e3)
        return ready[0]

    def _work(self) -> None:
        while True:
            self._request.wait()
            self._request.clear()
            if self._closed:
                return
            submitted = self._submitted_at
            try:
                solution = self.mpc.solve(*self._inputs)
                with self._lock:
                    self._ready = (solution, submitted)
            except BaseException as exc:  # noqa: BLE001 — handed to the control thread
                self._error = exc
            self._busy = False

    def stats(self) -> dict:
        """Hand-over to adoption [ms] (median, p99, max) and the ticks skipped while busy."""
        from .timing import spread

        return {"latency_ms": spread(np.asarray(self.latencies_ms)), "skipped": self.skipped,
                "solved": len(self.latencies_ms)}

    def close(self) -> None:
        self._closed = True
        self._request.set()
        self._thread.join(timeout=1.0)
