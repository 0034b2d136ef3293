"""Shared fixtures: allocator daemons as real processes on loopback, stopped by their own pid."""
from __future__ import annotations

import mpca.service  # noqa: F401  (first: one BLAS thread in the test process too, as in the daemon)
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STARTUP_S = 60.0   # how long a daemon may take to serve: seconds on a busy 2-core machine, waited on, not slept


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class AllocatorProcess:
    """``mpca-allocator`` in a subprocess; ``stop`` by its own pid (SIGTERM, then SIGKILL)."""

    def __init__(self, *args: str):
        self.args = [sys.executable, "-m", "mpca.service.cli", "--log-level", "WARNING", *args]
        self.proc = subprocess.Popen(self.args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""


@pytest.fixture
def allocator_processes():
    """Start daemons with ``start(*args)``; all are stopped by pid at teardown."""
    started: list[AllocatorProcess] = []

    def start(*args: str) -> AllocatorProcess:
        process = AllocatorProcess(*args)
        started.append(process)
        return process

    yield start
    for process in started:
        process.stop()


def wait_until(predicate, timeout_s: float = 10.0, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or the time runs out (for state that arrives over the network)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


def clarabel_direct(qp, tolerance=1e-12):
    """The QuadraticProgram handed to Clarabel's own API (no cvxpy), at tight tolerances: lb = ub rows as the
    zero cone, finite bounds as Az ≤ ub and −Az ≤ −lb in the non-negative cone."""
    import clarabel
    import numpy as np
    from scipy import sparse

    a = qp.A.tocsr()
    equal = qp.lb == qp.ub
    upper, lower = (qp.ub < 1e20) & ~equal, (qp.lb > -1e20) & ~equal
    matrix = sparse.vstack([a[equal], a[upper], -a[lower]]).tocsc()
    b = np.concatenate([qp.ub[equal], qp.ub[upper], -qp.lb[lower]])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
    settings.tol_ktratio = 1e-10
    settings.max_iter = 500
    cones = [clarabel.ZeroConeT(int(equal.sum())), clarabel.NonnegativeConeT(int(upper.sum() + lower.sum()))]
    solution = clarabel.DefaultSolver(sparse.triu(qp.P).tocsc(), qp.q, matrix, b, cones, settings).solve()
    assert str(solution.status) == "Solved", solution.status
    return np.array(solution.x)
