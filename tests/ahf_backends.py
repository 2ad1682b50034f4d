"""The AHF backends a test runs on (the Python reference always, the compiled one when it is built), and
one run of a recording that keeps the state vector after every sample."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf

BACKENDS = ["python", pytest.param("c", marks=pytest.mark.skipif(not accel.available(),
                                                                  reason="_ahf_accel not built"))]


def run_states(backend: str, gyr, acc, mag, dt=None, sample_rate: float = 100.0,
               **params) -> tuple[np.ndarray, np.ndarray]:
    """A fresh AHF (``backend``, ``params``) over the recording: ``(q (N, 4), states (N, N_STATE))``, the
    orientation and the whole state vector after each sample. ``gyr`` rad/s, ``acc`` m/s^2, ``mag`` uT,
    each (N, 3); ``dt`` (N,) s or None (``1 / sample_rate``)."""
    f = ahf.AdaptiveHybridFilter(sample_rate=sample_rate, backend=backend, **params)
    n = np.shape(gyr)[0]
    q = np.empty((n, 4))
    states = np.empty((n, ahf.N_STATE))
    f._batchfn(f._pp, f._s, gyr, acc, mag, dt, q, states)
    return q, states


def simulated_trace(name: str, duration: float, seed: int):
    """The first node's trace of simulator scenario ``name`` (``duration`` s, ``seed``)."""
    from hmcs_daemon.simulator import scenarios

    return next(iter(scenarios.simulate(name, duration=duration, seed=seed).nodes.values()))


def run_trace(backend: str, trace, **params) -> tuple[np.ndarray, np.ndarray]:
    """:func:`run_states` over a simulated node's trace (its readings and rate)."""
    return run_states(backend, trace.gyr, trace.acc, trace.mag, sample_rate=trace.rate, **params)


def assert_backends_agree(trace, label="", **params) -> tuple[np.ndarray, np.ndarray]:
    """The Python reference and the compiled backend give the same bits over ``trace`` with
    ``params``: the orientation and every state after every sample. Returns the Python run's ``(q (N,
    4), states (N, N_STATE))``; ``label`` names the case in a failure."""
    qp, sp = run_trace("python", trace, **params)
    qc, sc = run_trace("c", trace, **params)
    assert qp.tobytes() == qc.tobytes(), label
    assert sp.tobytes() == sc.tobytes(), label
    return qp, sp


def assert_default_is(backend: str, trace, name: str, default, other) -> tuple[np.ndarray, np.ndarray]:
    """Option ``name``'s default is ``default``: the filter built without it is the one with ``name =
    default``, bit for bit in the orientation and every state; and flags mode (``continuous=False``)
    and the paper's filter never read it: ``other`` changes nothing there. For an option off by
    default this says its off-switch is the filter without it. Returns the default run's ``(q (N, 4),
    states (N, N_STATE))``."""
    q0, s0 = run_trace(backend, trace)
    q1, s1 = run_trace(backend, trace, **{name: default})
    assert q0.tobytes() == q1.tobytes()
    assert s0.tobytes() == s1.tobytes()
    for base in (dict(continuous=False), dict(ahf.PAPER_PARAMETERS)):
        a, _ = run_trace(backend, trace, **base)
        b, _ = run_trace(backend, trace, **base, **{name: other})
        assert a.tobytes() == b.tobytes(), base
    return q0, s0
