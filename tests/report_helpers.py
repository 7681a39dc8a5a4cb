"""Estimate streams and run headers for the report tests, made without running the filter."""

from __future__ import annotations

import numpy as np

from pdr_core.config import ErrorState as E
from pdr_core.config import FilterConfig
from pdr_core.io.sequence import Reference
from pdr_core.io.sinks import EST_WIDTHS
from pdr_core.pipeline.init import InitialState
from pdr_core.pipeline.run import RunResult


def run_header(name: str = "walk", rate_hz: float = 200.0, **kw) -> RunResult:
    """A RunResult as a run hands it to its sinks (no estimates)."""
    ini = InitialState(0, np.eye(3), np.zeros(3), np.zeros(3), np.eye(3), 0.0, "gt", "from the reference at t = 0 s")
    return RunResult(name, np.array([np.nan, np.nan]), {}, ini, FilterConfig(rate_hz=rate_hz), {"adapter": "constant"}, **kw)


def walk_piece(i0: int, n: int, rate_hz: float = 200.0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Samples ``i0 .. i0 + n - 1`` of an endless synthetic walk: times, and every estimate field.

    The walker turns slowly (heading ``psi = 0.3 sin(t / 300) + t / 2000`` rad) at a speed that swings once per
    stride, ``1.3 + 0.4 sin(2 pi t / 1.2)`` m/s; the position is its exact integral only roughly (display tests
    do not need it); ``P_diag`` grows linearly: position variance ``1e-3 t`` m^2 (x) and ``2e-3 t`` (y), yaw
    ``1e-6 t`` rad^2."""
    t = (i0 + np.arange(n)) / rate_hz
    psi = 0.3 * np.sin(t / 300.0) + t / 2000.0
    speed = 1.3 + 0.4 * np.sin(2 * np.pi * t / 1.2)
    v = np.column_stack([speed * np.cos(psi), speed * np.sin(psi), np.zeros(n)])
    p = np.column_stack([1.3 * t * np.cos(0.3 * np.sin(t / 300.0)) / 10, 50 * np.sin(t / 500.0), np.zeros(n)])
    est = {k: np.zeros((n, w)) for k, w in EST_WIDTHS.items()}
    est["p_w"], est["p_inter_w"], est["v_w"] = p, p + 0.1, v
    est["q_wi"] = np.column_stack([np.cos(psi / 2), np.zeros(n), np.zeros(n), np.sin(psi / 2)])
    est["q_bi"][:, 0] = 1.0
    est["v_body"][:, 0] = speed
    P = np.full((n, 18), 1e-6)
    P[:, E.P.start] = 1e-3 * t
    P[:, E.P.start + 1] = 2e-3 * t
    P[:, E.R.start + 2] = 1e-6 * t
    est["P_diag"] = P
    return t, est


def feed_pieces(sinks, res, n_total: int, piece: int, rate_hz: float = 200.0) -> None:
    """Open ``sinks`` (a list), append the walk in pieces of ``piece`` samples, close."""
    for s in sinks:
        s.open(res)
    for i0 in range(0, n_total, piece):
        t, est = walk_piece(i0, min(piece, n_total - i0), rate_hz)
        for s in sinks:
            s.append(t, est)
    for s in sinks:
        s.close(res)


def feed_estimates(sink, res, t, est, piece: int = 1000) -> None:
    """Open ``sink``, append the estimates ``est`` at times ``t`` in pieces of ``piece`` samples, close."""
    sink.open(res)
    for a in range(0, len(t), piece):
        sink.append(t[a : a + piece], {k: v[a : a + piece] for k, v in est.items()})
    sink.close(res)


def turned_reference(kind: str, n: int = 6000):
    """The synthetic walk's first ``n`` samples and a reference that is that walk turned by 140 deg and moved by
    (30, -12) m: motion capture at 10 Hz, waypoints or GPS fixes every 2 s. Returns t, est, gt, the map (R, t) and
    the samples of the reference. The positions are the integral of the velocity here (feed with :func:`feed_estimates`)."""
    t, est = walk_piece(0, n)
    est["p_w"] = np.cumsum(est["v_w"], axis=0) / 200.0
    th = np.radians(140.0)
    R, shift = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]), np.array([30.0, -12.0])
    k = np.arange(0, n, 20 if kind == "dense" else 400)
    p_ref = np.column_stack([est["p_w"][k, :2] @ R.T + shift, np.zeros(len(k)) if kind == "dense" else np.full(len(k), np.nan)])
    if kind == "dense":
        gt = Reference(t[k], p_ref, np.tile([1.0, 0, 0, 0], (len(k), 1)), np.ones(len(k), bool))
    else:
        gt = Reference(t[k], p_ref, None, np.ones(len(k), bool), kind=kind, accuracy_m=np.full(len(k), 3.0) if kind == "gps" else None)
    return t, est, gt, (R, shift), k
