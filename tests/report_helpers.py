"""Estimate streams and run headers for the report tests, made without running the filter."""

from __future__ import annotations

import numpy as np

from pdr_core.config import ErrorState as E
from pdr_core.config import FilterConfig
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
