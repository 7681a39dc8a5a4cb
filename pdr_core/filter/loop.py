"""The filter loop: propagate then update at every sample, over a whole recording or one sample at a time.

Sample and step indexing (both :func:`run_filter` and :class:`StreamingFilter`): sample 0 is the
initial state (no propagation, no update). Step n >= 1 propagates with the inputs of sample n - 1 over
``dt = t[n] - t[n-1]``, then updates with the measurement variances ``noise_diag[:, n]``; the state
recorded at sample n is the state after that update. ``noise_diag[:, 0]`` is recorded but not used.

Each step is checked (:func:`filter_step`, ``docs/errors.md`` "Divergence"): an update with S not positive definite
or a non-finite innovation is refused and stops the recording, one beyond ``cfg.gate_chi2`` is skipped, the
diagonal of P is floored at ``cfg.p_floor`` and must stay finite. :func:`run_filter_checked` reports where each
recording stopped (its outputs are NaN from there) and the counts.

Two position estimates (method.md, "Outputs and metrics"): ``p_w`` is the filter state ("IEKF");
``p_inter_w`` integrates the recorded ``v_w`` by the trapezoid rule from ``p_w[:, 0]`` ("Inter").
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.filter.iekf import (
    FilterHealth, HealthLog, State, StepCheck, UpdateInfo, floor_covariance, innovation_test, propagate, propagate_cov, update,
)
from pdr_core.filter.lie import rot_to_quat
from pdr_core.filter.inputs import Estimate, FilterOutput, body_velocity, mask_stopped, prepare_inputs
from pdr_core.filter.measurements import BodyVelocityPseudo, MeasurementModel
from pdr_core.filter.fast import run_filter_fast_checked


def filter_step(
    state: State,
    P: np.ndarray,
    memory: Any,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    dt_s: np.ndarray,
    t_s: np.ndarray,
    noise_diag: np.ndarray,
    Q: np.ndarray,
    cfg: FilterConfig,
    model: MeasurementModel,
) -> tuple[State, np.ndarray, Any, np.ndarray, UpdateInfo | None, StepCheck]:
    """One step: propagate with the previous sample's inputs over ``dt_s``, then update at time ``t_s``
    (unless the model's ``measure`` returns None: no update at this step), then the covariance checks.

    gyro_rad_s, acc_m_s2 (B, 3) of sample n-1; dt_s, t_s (B,); noise_diag (B, m) variances of sample n;
    Q (15, 15) = ``cfg.Q``. Returns the updated state, P, model memory, the measured value y, the
    update's info and the :class:`~pdr_core.filter.iekf.StepCheck` of the step. An update is skipped (state and P as
    propagated) for a recording whose S is not positive definite or not finite, or whose innovation is not
    finite (``failure``), or whose Mahalanobis distance squared exceeds ``cfg.gate_chi2`` (``gated``); then
    the diagonal of P is floored at ``cfg.p_floor`` (``floored``) and checked (``failure``).
    """
    state, F, G = propagate(state, gyro_rad_s, acc_m_s2, dt_s, cfg)  # 1. state propagation
    P = propagate_cov(P, F, G, Q, dt_s)  # 2. covariance propagation
    y = model.measure(state, memory, t_s)  # 3. measured value (from the propagated state)
    B = state.p_w.shape[0]
    info = None
    gated = np.zeros(B, dtype=bool)
    failure = np.zeros(B, dtype=np.int64)
    if y is None:  # this model does not update at this step: y and the returned info are NaN / None
        y = np.full((B, model.dim), np.nan)
    else:
        h, H = model.predict(state, memory)  # 4. prediction and Jacobian
        new, P_new, info = update(state, P, y, h, H, noise_diag)  # 5. update
        failure, d2 = innovation_test(info.S, info.innovation, cfg.gate_chi2 < np.inf)  # 6. S positive definite, the gate
        gated = (failure == 0) & (d2 > cfg.gate_chi2)
        accept = (failure == 0) & ~gated
        if np.all(accept):
            state, P = new, P_new
        elif np.any(accept):
            state = State(*(np.where(accept.reshape((B,) + (1,) * (a.ndim - 1)), a, b) for a, b in zip(new, state)))
            P = np.where(accept[:, None, None], P_new, P)
    extra = getattr(model, "extra_update", None)  # 6b. a second measurement of the model at this step (yaw aiding)
    if extra is not None:
        state, P, gated_extra = extra(state, P, memory)
        gated = gated | gated_extra
    P, floored, diag_failure = floor_covariance(P, cfg.p_floor)  # 7. the floor and the covariance check
    failure = np.where(failure == 0, diag_failure, failure)
    memory = model.remember(state, memory, t_s)  # 8. model memory after the update
    return state, P, memory, y, info, StepCheck(gated, floored, failure)


def run_filter(
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    t_s: np.ndarray,
    noise_diag: np.ndarray,
    state0: State,
    P0: np.ndarray,
    cfg: FilterConfig,
    model: MeasurementModel | None = None,
    fast: bool = True,
) -> FilterOutput:
    """Run the filter over whole recordings (propagate then update at every step; see the module notes).

    Parameters
    ----------
    gyro_rad_s : (B, N, 3) angular velocity, IMU frame, rad/s.
    acc_m_s2 : (B, N, 3) acceleration, IMU frame, m/s^2 (gravity-free or with gravity per ``cfg.acc_mode``).
    t_s : (N,) or (B, N) sample times, s, strictly increasing, at about ``cfg.rate_hz``.
    noise_diag : (B, N, m) measurement variances per sample (``cfg.N0`` everywhere for the constant adapter).
    state0 : State, the initial state (sample 0).  P0 : (B, 18, 18) its covariance.
    cfg : FilterConfig.  model : measurement model, default :class:`BodyVelocityPseudo` (the paper);
        :class:`pdr_core.model.velocity.LearnedVelocity` for the velocity mode.
    fast : with either of those models, run :func:`pdr_core.filter.fast.run_filter_fast` (the same numbers to
        rounding error); False runs the per-step reference implementation below.

    Returns
    -------
    FilterOutput, per sample n = 0..N-1 the state after the update of step n; NaN from the sample where a
    recording stopped (:func:`run_filter_checked` also says where and why).
    """
    return run_filter_checked(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg, model, fast)[0]


def run_filter_checked(
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    t_s: np.ndarray,
    noise_diag: np.ndarray,
    state0: State,
    P0: np.ndarray,
    cfg: FilterConfig,
    model: MeasurementModel | None = None,
    fast: bool = True,
) -> tuple[FilterOutput, FilterHealth]:
    """:func:`run_filter`, and the :class:`~pdr_core.filter.iekf.FilterHealth` of the run.

    A recording whose step fails (:class:`~pdr_core.filter.iekf.StepCheck`) stops there: its outputs are NaN from that
    sample on (in the batch it goes on from its initial state, unseen, so that the arrays stay finite), the
    other recordings go on.
    """
    fast_path = "pseudo" if model is None else vars(type(model)).get("fast_path")  # a subclass runs the reference loop
    if fast and fast_path is not None:

        if fast_path == "velocity":
            return run_filter_fast_checked(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg, velocity=model)
        v_fw0 = None if model is None else model.v_fw0_m_s
        return run_filter_fast_checked(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg, v_fw0_m_s=v_fw0)
    model = BodyVelocityPseudo(cfg) if model is None else model
    gyro, acc, t, noise_diag, P0 = prepare_inputs(gyro_rad_s, acc_m_s2, t_s, noise_diag, state0, P0, cfg)
    B = state0.p_w.shape[0]
    N = gyro.shape[1]
    dt = np.diff(t, axis=1)
    Q = cfg.Q

    R_wi = np.empty((B, N, 3, 3))
    R_bi = np.empty((B, N, 3, 3))
    v_w, p_w, bg, ba = (np.empty((B, N, 3)) for _ in range(4))
    P_diag = np.empty((B, N, P0.shape[-1]))
    y_meas = np.full((B, N, model.dim), np.nan)
    log = HealthLog(B)

    state, P = state0, P0
    memory = model.init_memory(state0, t[:, 0])
    n = 0
    with warnings.catch_warnings():  # a diverging recording's arithmetic overflows: no warnings
        warnings.simplefilter("ignore", RuntimeWarning)
        while True:
            R_wi[:, n], v_w[:, n], p_w[:, n], bg[:, n], ba[:, n], R_bi[:, n] = state
            P_diag[:, n] = np.diagonal(P, axis1=-2, axis2=-1)
            n += 1
            if n == N:
                break
            state, P, memory, y_meas[:, n], _, chk = filter_step(
                state, P, memory, gyro[:, n - 1], acc[:, n - 1], dt[:, n - 1], t[:, n], noise_diag[:, n], Q, cfg, model
            )
            active = log.active()
            log.n_gated += chk.gated & active
            log.n_floored += chk.floored & active
            failed = chk.failure != 0
            if np.any(failed):  # stop those recordings; they go on from their initial state, unseen
                for b in np.flatnonzero(failed):
                    log.fail(int(b), n, float(t[b, n]), int(chk.failure[b]))
                state = State(*(np.where(failed.reshape((B,) + (1,) * (a.ndim - 1)), a0, a) for a, a0 in zip(state, state0)))
                P = np.where(failed[:, None, None], P0, P)
                if not np.any(log.active()):
                    break

    for b in np.flatnonzero(log.stop >= 0):  # rows never recorded (all stopped) must not be read: NaN first
        for x in (R_wi, R_bi, v_w, p_w, bg, ba, P_diag):
            x[b, log.stop[b]:] = np.nan
    increments = np.concatenate([p_w[:, :1], 0.5 * (v_w[:, :-1] + v_w[:, 1:]) * dt[..., None]], axis=1)
    with np.errstate(invalid="ignore"):  # NaN rows of stopped recordings
        q_wi, q_bi = rot_to_quat(R_wi), rot_to_quat(R_bi)
    out = FilterOutput(
        t_s=np.array(t),
        p_w=p_w,
        p_inter_w=np.cumsum(increments, axis=1),
        v_w=v_w,
        q_wi_wxyz=q_wi,
        bg=bg,
        ba=ba,
        q_bi_wxyz=q_bi,
        v_body=body_velocity(R_wi, R_bi, v_w),
        noise_diag=noise_diag.copy(),
        P_diag=P_diag,
        y_meas=y_meas,
        state=state,
        P=P,
    )
    return mask_stopped(out, log.stop), log.freeze()


class StreamingFilter:
    """The filter fed one sample at a time (for an app); gives exactly the numbers of :func:`run_filter`.

    Parameters
    ----------
    state0 : State, the estimate at the first pushed sample.  P0 : (B, 18, 18).
    cfg : FilterConfig.  model : measurement model, default :class:`BodyVelocityPseudo`.
    """

    def __init__(self, state0: State, P0: np.ndarray, cfg: FilterConfig, model: MeasurementModel | None = None) -> None:
        self.cfg = cfg
        self.model = BodyVelocityPseudo(cfg) if model is None else model
        self._Q = cfg.Q
        self._state = state0
        self._P = np.asarray(P0, dtype=float)
        self._B = state0.p_w.shape[0]
        self._memory: Any = None
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # t, gyro, acc of the last sample
        self._p_inter = state0.p_w

    @property
    def state(self) -> State:
        return self._state

    @property
    def P(self) -> np.ndarray:
        return self._P

    def push(self, t_s: float | np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, noise_diag: np.ndarray) -> Estimate:
        """Feed one sample: time (scalar or (B,)), gyro (B, 3) rad/s, acc (B, 3) m/s^2, noise_diag (B, m).

        The first push returns the initial state; each later one propagates with the previous sample's
        inputs, updates with this sample's ``noise_diag`` and returns the updated estimate.
        """
        B = self._B
        t = np.broadcast_to(np.asarray(t_s, dtype=float), (B,))
        gyro = np.broadcast_to(np.asarray(gyro_rad_s, dtype=float), (B, 3))
        acc = np.broadcast_to(np.asarray(acc_m_s2, dtype=float), (B, 3))
        noise = np.broadcast_to(np.asarray(noise_diag, dtype=float), (B, self.model.dim))
        if self._prev is None:
            self._memory = self.model.init_memory(self._state, t)
            y = np.full((B, self.model.dim), np.nan)
        else:
            t_prev, gyro_prev, acc_prev = self._prev
            dt = t - t_prev
            if not np.all(dt > 0):
                raise ValueError("sample times must be strictly increasing")
            v_prev = self._state.v_w
            self._state, self._P, self._memory, y, _, _ = filter_step(
                self._state, self._P, self._memory, gyro_prev, acc_prev, dt, t, noise, self._Q, self.cfg, self.model
            )
            self._p_inter = self._p_inter + 0.5 * (v_prev + self._state.v_w) * dt[:, None]
        self._prev = (t, gyro, acc)
        s = self._state
        return Estimate(
            t_s=t.copy(),
            p_w=s.p_w,
            p_inter_w=self._p_inter,
            v_w=s.v_w,
            q_wi_wxyz=rot_to_quat(s.R_wi),
            bg=s.bg,
            ba=s.ba,
            q_bi_wxyz=rot_to_quat(s.R_bi),
            v_body=body_velocity(s.R_wi, s.R_bi, s.v_w),
            noise_diag=noise.copy(),
            P_diag=np.diagonal(self._P, axis1=-2, axis2=-1).copy(),
            y_meas=y,
        )
