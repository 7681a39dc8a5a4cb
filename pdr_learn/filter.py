"""The invariant EKF of ``docs/method.md`` in torch, differentiable end to end.

A replica of :mod:`pdr_core.filter.iekf`, :mod:`pdr_core.filter.measurements` and :mod:`pdr_core.filter.loop`,
function for function with the same names, arguments and step comments, so the two can be read side by
side; float64 results agree with the NumPy filter to rounding error (``tests/test_parity.py``). The
configuration, the error-state layout and every constant come from :mod:`pdr_core`; NumPy matrices of the
configuration are converted once per :func:`run_filter` call.

Differentiability: matrices are assembled from blocks with ``torch.cat`` (no in-place writes), the gain
uses ``torch.linalg.solve``, small-angle and zero-distance cases go through ``torch.where`` with safe
arguments, and the speed memory is written out of place. Gradients reach the measurement variances
``noise_diag``, the initial state and the inputs. Any floating dtype works (float32 for training, float64
for checks); times are kept in float64 (``t_s`` of a long recording in float32 would spoil ``dt``).

Rotations are re-orthonormalised in one place only, as in NumPy: :func:`retract`, once per update.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.utils.checkpoint

from pdr_core.config import MEAS_DIM, NOISE_DIM, STATE_DIM, ErrorState, FilterConfig, ProcessNoise
from pdr_core.filter.inputs import RATE_RTOL
from pdr_core.filter.measurements import speed_window_samples
from pdr_learn.lie import hat, rot_to_quat, so3_exp_left_jacobian, so3_exp_small, so3_orthonormalize

Tensor = torch.Tensor
E = ErrorState
W = ProcessNoise
OUTPUTS = ("all", "train")


def _layout(cls: type, dim: int) -> tuple[slice, ...]:
    """The slices declared on ``cls``, in order; they must tile ``0..dim``."""
    blocks = sorted((v for v in vars(cls).values() if isinstance(v, slice)), key=lambda s: s.start)
    stops = [0] + [s.stop for s in blocks]
    if [s.start for s in blocks] != stops[:-1] or stops[-1] != dim:
        raise ValueError(f"{cls.__name__} does not tile 0..{dim}")
    return tuple(blocks)


_STATE_BLOCKS = _layout(ErrorState, STATE_DIM)
_NOISE_BLOCKS = _layout(ProcessNoise, NOISE_DIM)


def _block_matrix(blocks: dict[tuple[int, int], Tensor], rows: tuple[slice, ...], cols: tuple[slice, ...], like: Tensor) -> Tensor:
    """Assemble a batched matrix (B, rows, cols) from blocks keyed by (row start, column start).

    Missing blocks are zero; runs of zero blocks are created as one zero tensor. No in-place writes.
    """
    B = like.shape[0]
    zeros = lambda r, c: like.new_zeros((B, r, c))  # noqa: E731
    n_cols = cols[-1].stop - cols[0].start
    bands = []
    for rs in rows:
        r = rs.stop - rs.start
        parts, gap = [], 0
        for cs in cols:
            blk = blocks.get((rs.start, cs.start))
            if blk is None:
                gap += cs.stop - cs.start
                continue
            if gap:
                parts.append(zeros(r, gap))
                gap = 0
            parts.append(blk.expand(B, r, cs.stop - cs.start))
        if not parts:
            parts.append(zeros(r, n_cols))
        elif gap:
            parts.append(zeros(r, gap))
        bands.append(torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0])
    return torch.cat(bands, dim=-2)


def _const(x: Any, like: Tensor) -> Tensor:
    """A configuration array (NumPy) or number as a tensor of ``like``'s dtype and device."""
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def _mv(M: Tensor, x: Tensor) -> Tensor:
    """Batched matrix-vector product, (..., n, k) @ (..., k) -> (..., n)."""
    return (M @ x[..., None])[..., 0]


def _norm(d: Tensor) -> Tensor:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at the origin."""
    n2 = (d * d).sum(-1)
    pos = n2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, n2, torch.ones_like(n2))), torch.zeros_like(n2))


# --- state, propagation, retraction, update (pdr_core.filter.iekf) -----------------------------------------------------
class State(NamedTuple):
    """Filter state, batched over B (tensors; fields as :class:`pdr_core.filter.iekf.State`).

    R_wi (B, 3, 3) world-from-IMU; v_w, p_w (B, 3) m/s, m, world frame; bg (B, 3) rad/s and ba (B, 3) m/s^2,
    IMU frame; R_bi (B, 3, 3) body-to-IMU misalignment (world-from-body is ``R_wi @ R_bi``).
    """

    R_wi: Tensor
    v_w: Tensor
    p_w: Tensor
    bg: Tensor
    ba: Tensor
    R_bi: Tensor


class UpdateInfo(NamedTuple):
    """By-products of :func:`update`: innovation ``y - h`` (B, m) and its covariance ``S`` (B, m, m)."""

    innovation: Tensor
    S: Tensor


def make_state(
    R_wi: Any,
    v_w: Any,
    p_w: Any,
    bg: Any = None,
    ba: Any = None,
    R_bi: Any = None,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> State:
    """Build a :class:`State` from (B, ...) arrays or tensors (kept as they are, graph included, when already
    tensors of the dtype); missing biases are zero, a missing ``R_bi`` is identity. ``dtype`` defaults to that
    of ``R_wi`` when it is a tensor, else float64."""
    if dtype is None:
        dtype = R_wi.dtype if isinstance(R_wi, Tensor) and R_wi.is_floating_point() else torch.float64
    R_wi = torch.as_tensor(R_wi, dtype=dtype, device=device)
    device = R_wi.device
    B = R_wi.shape[0]
    vec = lambda x: torch.as_tensor(x, dtype=dtype, device=device).reshape(B, 3)  # noqa: E731
    zeros = R_wi.new_zeros((B, 3))
    return State(
        R_wi=R_wi,
        v_w=vec(v_w),
        p_w=vec(p_w),
        bg=zeros if bg is None else vec(bg),
        ba=zeros if ba is None else vec(ba),
        R_bi=torch.eye(3, dtype=dtype, device=device).expand(B, 3, 3) if R_bi is None
        else torch.as_tensor(R_bi, dtype=dtype, device=device).reshape(B, 3, 3),
    )


def error_jacobians(state: State, g_w: Any) -> tuple[Tensor, Tensor]:
    """Continuous error dynamics ``A`` (B, 18, 18) and noise Jacobian ``G`` (B, 18, 15) (method.md, "Propagation").

    ``g_w`` (3,) gravity used by the propagation (zero for gravity-free input), giving ``A[V, R] = skew(g)``.
    """
    R = state.R_wi
    g_w = _const(g_w, R)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    S_vp = hat(torch.stack([state.v_w, state.p_w], dim=1)) @ R[:, None]  # skew(v) R, skew(p) R: (B, 2, 3, 3)
    A = _block_matrix(
        {
            (E.R.start, E.BG.start): -R,
            (E.V.start, E.R.start): hat(g_w),
            (E.V.start, E.BG.start): -S_vp[:, 0],
            (E.V.start, E.BA.start): -R,
            (E.P.start, E.V.start): eye,
            (E.P.start, E.BG.start): -S_vp[:, 1],
        },
        _STATE_BLOCKS, _STATE_BLOCKS, R,
    )
    G = _block_matrix(
        {
            (E.R.start, W.GYRO.start): R,
            (E.V.start, W.GYRO.start): S_vp[:, 0],
            (E.P.start, W.GYRO.start): S_vp[:, 1],
            (E.V.start, W.ACC.start): R,
            (E.BG.start, W.BG_WALK.start): eye,
            (E.BA.start, W.BA_WALK.start): eye,
            (E.RBI.start, W.RBI_WALK.start): eye,
        },
        _STATE_BLOCKS, _NOISE_BLOCKS, R,
    )
    return A, G


def _dt_column(dt_s: Any, like: Tensor) -> Tensor:
    """A scalar or (B,) time step as a (B, 1) or (1, 1) tensor of ``like``'s dtype."""
    return _const(dt_s, like).reshape(-1, 1)


def propagate(
    state: State, gyro_rad_s: Tensor, acc_m_s2: Tensor, dt_s: Tensor | float, cfg: FilterConfig, *, g_w: Tensor | None = None
) -> tuple[State, Tensor, Tensor]:
    """One propagation step (method.md, "Propagation"), as :func:`pdr_core.filter.iekf.propagate`.

    ``R+ = R exp((w - bg) dt)``, ``v+ = v + (R (a - ba) + g) dt``, ``p+ = p + v dt``; biases and R_bi unchanged.

    Parameters
    ----------
    state : State, batched over B.  gyro_rad_s, acc_m_s2 : (B, 3), IMU frame.  dt_s : scalar or (B,), s.
    cfg : FilterConfig.  g_w : (3,) ``cfg.gravity_w`` already as a tensor (saves a conversion per step).

    Returns
    -------
    state : the propagated State.  F : (B, 18, 18) ``I + A dt``.  G : (B, 18, 15), both at the input state.
    """
    R = state.R_wi
    g_w = _const(cfg.gravity_w, R) if g_w is None else g_w
    dt = _dt_column(dt_s, R)  # (B, 1) or (1, 1)
    acc_w = _mv(R, acc_m_s2 - state.ba) + g_w
    new = state._replace(
        R_wi=R @ so3_exp_small((gyro_rad_s - state.bg) * dt),
        v_w=state.v_w + acc_w * dt,
        p_w=state.p_w + state.v_w * dt,
    )
    A, G = error_jacobians(state, g_w)
    F = torch.eye(STATE_DIM, dtype=R.dtype, device=R.device) + A * dt[:, :, None]
    return new, F, G


def propagate_cov(P: Tensor, F: Tensor, G: Tensor, Q: Tensor, dt_s: Tensor | float) -> Tensor:
    """Covariance propagation ``P+ = F P F^T + G Q G^T dt``.

    P (B, 18, 18), F (B, 18, 18), G (B, 18, 15), Q (15, 15) or (B, 15, 15) spectral density, dt_s scalar or (B,).
    """
    dt = _const(dt_s, P).reshape(-1, 1, 1)
    return F @ P @ F.mT + (G @ Q @ G.mT) * dt


def retract(state: State, dx: Tensor) -> State:
    """Apply an error-state correction ``dx`` (B, 18) on the manifold, as :func:`pdr_core.filter.iekf.retract`.

    ``R = exp(xi_R) R``, ``v = exp(xi_R) v + J xi_v``, ``p = exp(xi_R) p + J xi_p``; ``bg += xi_bg``,
    ``ba += xi_ba``; ``R_bi = R_bi exp(xi_c)``; both rotations then re-orthonormalised.
    """
    phi = torch.stack([dx[:, E.R], dx[:, E.RBI]], dim=1)  # (B, 2, 3): both rotations at once
    Exp, Jl = so3_exp_left_jacobian(phi)
    R_x, J, R_c = Exp[:, 0], Jl[:, 0], Exp[:, 1]
    vp = torch.stack([state.v_w, state.p_w], dim=-1)  # (B, 3, 2)
    xi_vp = torch.stack([dx[:, E.V], dx[:, E.P]], dim=-1)
    vp = R_x @ vp + J @ xi_vp
    rotations = so3_orthonormalize(torch.stack([R_x @ state.R_wi, state.R_bi @ R_c], dim=1))
    return State(
        R_wi=rotations[:, 0],
        v_w=vp[..., 0],
        p_w=vp[..., 1],
        bg=state.bg + dx[:, E.BG],
        ba=state.ba + dx[:, E.BA],
        R_bi=rotations[:, 1],
    )


def update(state: State, P: Tensor, y: Tensor, h: Tensor, H: Tensor, N: Tensor) -> tuple[State, Tensor, UpdateInfo]:
    """Kalman update on the manifold (method.md, "Pseudo-measurements"), as :func:`pdr_core.filter.iekf.update`.

    state, P (B, 18, 18) the prior; y, h (B, m) measured and predicted values; H (B, m, 18);
    N (B, m, m) measurement covariance or (B, m) its diagonal. Returns the posterior state, the Joseph-form
    posterior P (symmetrised) and an :class:`UpdateInfo`.
    """
    if N.ndim == 2:
        N = torch.diag_embed(N)
    Ht = H.mT
    PHt = P @ Ht  # (B, 18, m)
    S = H @ PHt + N  # 1. innovation covariance
    K = torch.linalg.solve(S, PHt.mT).mT  # 2. gain P H^T S^-1 (S symmetric)
    innovation = y - h
    new = retract(state, _mv(K, innovation))  # 3. correction on the manifold
    IKH = torch.eye(STATE_DIM, dtype=P.dtype, device=P.device) - K @ H
    P = IKH @ P @ IKH.mT + K @ N @ K.mT  # 4. Joseph form
    P = 0.5 * (P + P.mT)  # 5. symmetrise
    return new, P, UpdateInfo(innovation=innovation, S=S)


# --- the body-velocity pseudo-measurement (pdr_core.filter.measurements) -----------------------------------------------
class SpeedMemory(NamedTuple):
    """The filter's past horizontal positions, holding the samples of :class:`pdr_core.filter.measurements.SpeedMemory`.

    p_h_m and t_s: tuples of the last (at most) K horizontal positions (B, 2) m and times (B,) s (float64),
    oldest first, so that ``p_h_m[0]`` is the sample K steps back once ``count >= K``; K (int) the window in
    samples; count (int) samples written; v_fw0_m_s (B,) initial speed, m/s. Tuples of references keep the
    memory pure and cheap: a tensor copy of the whole window at every step would keep K positions per step
    alive for backward.
    """

    p_h_m: tuple
    t_s: tuple
    K: int
    count: int
    v_fw0_m_s: Tensor


def init_speed_memory(state0: State, t0_s: Any, cfg: FilterConfig, v_fw0_m_s: Any = None) -> SpeedMemory:
    """Memory holding the initial sample; ``v_fw0_m_s`` (B,) defaults to the horizontal speed of ``state0.v_w``."""
    p0 = state0.p_w
    B = p0.shape[0]
    K = speed_window_samples(cfg)
    v_fw0 = _norm(state0.v_w[:, :2]) if v_fw0_m_s is None else _const(v_fw0_m_s, p0).expand(B)
    t0 = torch.as_tensor(t0_s, dtype=torch.float64, device=p0.device).expand(B)
    memory = SpeedMemory((), (), K, 0, v_fw0)
    return push_speed_memory(memory, p0, t0)


def push_speed_memory(memory: SpeedMemory, p_w: Tensor, t_s: Tensor) -> SpeedMemory:
    """Store ``p_w`` (B, 3) at ``t_s`` (B,) (a new memory; the oldest sample beyond K drops out)."""
    K = memory.K
    return memory._replace(
        p_h_m=(memory.p_h_m + (p_w[:, :2],))[-K:], t_s=(memory.t_s + (t_s.to(torch.float64),))[-K:], count=memory.count + 1
    )


def forward_speed(memory: SpeedMemory, p_w: Tensor, t_s: Tensor, cfg: FilterConfig) -> Tensor:
    """Measured forward speed (B,), m/s: horizontal distance to the position stored K samples back over the
    time between them, capped at ``cfg.speed_cap_m_s``; the initial speed while fewer than K are stored."""
    if memory.count >= memory.K:
        span_s = (t_s.to(torch.float64) - memory.t_s[0]).to(p_w.dtype)
        v_fw = _norm(p_w[:, :2] - memory.p_h_m[0]) / span_s
    else:
        v_fw = memory.v_fw0_m_s
    return torch.clamp(v_fw, max=cfg.speed_cap_m_s)


class BodyVelocityPseudo:
    """Body-frame velocity pseudo-measurement ``y = [v_fw, 0, 0]``, ``h(x) = (R_wi R_bi)^T v_w``;
    ``H[V] = (R_wi R_bi)^T``, ``H[RBI] = skew(h)``, zero elsewhere. Interface of
    :class:`pdr_core.filter.measurements.MeasurementModel` on tensors."""

    dim = MEAS_DIM

    def __init__(self, cfg: FilterConfig, v_fw0_m_s: Any = None) -> None:
        self.cfg = cfg
        self.v_fw0_m_s = v_fw0_m_s

    def h(self, state: State) -> Tensor:
        """Predicted body-frame velocity (B, 3), m/s."""
        return self.predict(state)[0]

    def jacobian(self, state: State) -> Tensor:
        """H (B, 3, 18)."""
        return self.predict(state)[1]

    def predict(self, state: State, memory: Any = None) -> tuple[Tensor, Tensor]:
        """``h`` (B, 3) and ``H`` (B, 3, 18) from one evaluation of ``(R_wi R_bi)^T``."""
        R_bw = (state.R_wi @ state.R_bi).mT
        h = _mv(R_bw, state.v_w)
        rows = (slice(0, self.dim),)
        H = _block_matrix({(0, E.V.start): R_bw, (0, E.RBI.start): hat(h)}, rows, _STATE_BLOCKS, h)
        return h, H

    def init_memory(self, state0: State, t0_s: Any) -> SpeedMemory:
        return init_speed_memory(state0, t0_s, self.cfg, self.v_fw0_m_s)

    def measure(self, state: State, memory: SpeedMemory, t_s: Tensor) -> Tensor:
        """``[v_fw, 0, 0]`` (B, 3) from the propagated position and the one stored a window back."""
        v_fw = forward_speed(memory, state.p_w, t_s, self.cfg)
        return torch.cat([v_fw[:, None], v_fw.new_zeros((v_fw.shape[0], self.dim - 1))], dim=-1)

    def remember(self, state: State, memory: SpeedMemory, t_s: Tensor) -> SpeedMemory:
        """Store the updated position."""
        return push_speed_memory(memory, state.p_w, t_s)


# --- the learned velocity measurement (pdr_core.model.velocity) ------------------------------------------------------
class LearnedVelocity:
    """The velocity mode's measurement, as :class:`pdr_core.model.velocity.LearnedVelocity` on tensors:
    ``h = (R_wi R_il)^T v_w``, ``H[V] = (R_wi R_il)^T``, updates only at the samples ``ends``.

    ends : (E,) sample indices (ints).  y_l : (B, E, 3) measured values (may require grad).
    R_il : (B, E, 3, 3) IMU-from-L rotations (data, no gradient needed).
    """

    dim = MEAS_DIM

    def __init__(self, ends: Any, y_l: Tensor, R_il: Tensor) -> None:
        self.ends = [int(n) for n in ends]
        self.y_l = y_l
        self.R_il = R_il
        self._epoch = {n: e for e, n in enumerate(self.ends)}

    def init_memory(self, state0: State, t0_s: Any) -> int:
        return 0

    def measure(self, state: State, memory: int, t_s: Tensor) -> Tensor | None:
        e = self._epoch.get(memory + 1)
        return None if e is None else self.y_l[:, e]

    def predict(self, state: State, memory: int | None = None) -> tuple[Tensor, Tensor]:
        R_lw = (state.R_wi @ self.R_il[:, self._epoch[memory + 1]].to(state.R_wi.dtype)).mT
        h = _mv(R_lw, state.v_w)
        H = _block_matrix({(0, E.V.start): R_lw}, (slice(0, self.dim),), _STATE_BLOCKS, h)
        return h, H

    def remember(self, state: State, memory: int, t_s: Tensor) -> int:
        return memory + 1


# --- the loop (pdr_core.filter.loop) ----------------------------------------------------------------------------
class FilterOutput(NamedTuple):
    """Per-sample outputs of :func:`run_filter`, leading axes (B, N), fields of
    :class:`pdr_core.filter.loop.FilterOutput`; with ``outputs="train"`` only ``t_s``, ``p_w``, ``v_w``,
    ``v_body``, ``state`` and ``P`` are filled, the others are None."""

    t_s: Tensor
    p_w: Tensor
    p_inter_w: Tensor | None
    v_w: Tensor
    q_wi_wxyz: Tensor | None
    bg: Tensor | None
    ba: Tensor | None
    q_bi_wxyz: Tensor | None
    v_body: Tensor
    noise_diag: Tensor | None
    P_diag: Tensor | None
    y_meas: Tensor | None
    state: State
    P: Tensor


def filter_step(
    state: State,
    P: Tensor,
    memory: Any,
    gyro_rad_s: Tensor,
    acc_m_s2: Tensor,
    dt_s: Tensor,
    t_s: Tensor,
    noise_diag: Tensor,
    Q: Tensor,
    cfg: FilterConfig,
    model: Any,
    *,
    g_w: Tensor | None = None,
) -> tuple[State, Tensor, Any, Tensor, UpdateInfo | None]:
    """One step, as :func:`pdr_core.filter.loop.filter_step`: propagate with sample n-1's inputs over ``dt_s``
    (B,), then update at ``t_s`` (B,) with the variances ``noise_diag`` (B, m) of sample n; Q (15, 15) tensor."""
    state, F, G = propagate(state, gyro_rad_s, acc_m_s2, dt_s, cfg, g_w=g_w)  # 1. state propagation
    P = propagate_cov(P, F, G, Q, dt_s)  # 2. covariance propagation
    y = model.measure(state, memory, t_s)  # 3. measured value (from the propagated state)
    info = None
    if y is None:  # no update at this step (a branch on the step index, not on tensor values)
        y = torch.full((state.p_w.shape[0], model.dim), float("nan"), dtype=P.dtype, device=P.device)
    else:
        h, H = model.predict(state, memory)  # 4. prediction and Jacobian
        state, P, info = update(state, P, y, h, H, noise_diag)  # 5. update
    memory = model.remember(state, memory, t_s)  # 6. model memory after the update
    return state, P, memory, y, info


def body_velocity(R_wi: Tensor, R_bi: Tensor, v_w: Tensor) -> Tensor:
    """``(R_wi R_bi)^T v_w``, over any leading axes: (..., 3, 3), (..., 3, 3), (..., 3) -> (..., 3)."""
    return ((R_wi @ R_bi).mT @ v_w[..., None])[..., 0]


def _check_inputs(gyro: Tensor, acc: Tensor, t: Tensor, noise_diag: Tensor, state0: State, P0: Tensor, cfg: FilterConfig) -> None:
    """Shapes, and the clock (``t`` holds no gradient): the checks of the NumPy loop, values left to it."""
    B = state0.p_w.shape[0]
    if gyro.ndim != 3 or gyro.shape[0] != B or gyro.shape[2] != 3:
        raise ValueError(f"gyro_rad_s must be (B={B}, N, 3), not {tuple(gyro.shape)}")
    N = gyro.shape[1]
    if acc.shape != gyro.shape:
        raise ValueError(f"acc_m_s2 must have the shape of gyro_rad_s {tuple(gyro.shape)}, not {tuple(acc.shape)}")
    if noise_diag.ndim != 3 or noise_diag.shape[:2] != (B, N):
        raise ValueError(f"noise_diag must be (B={B}, N={N}, m), not {tuple(noise_diag.shape)}")
    if t.shape != (B, N):
        raise ValueError(f"t_s must be (N={N},) or (B={B}, N={N}), not {tuple(t.shape)}")
    if P0.shape != (B, STATE_DIM, STATE_DIM):
        raise ValueError(f"P0 must be (B={B}, 18, 18), not {tuple(P0.shape)}")
    if N < 1:
        raise ValueError("at least one sample is needed")
    if N > 1:
        dt = torch.diff(t, dim=1)
        if not bool((dt > 0).all()):
            raise ValueError("t_s must be strictly increasing")
        med = float(torch.median(dt))  # lower middle value: within RATE_RTOL of NumPy's median
        if abs(med * cfg.rate_hz - 1.0) > RATE_RTOL:
            raise ValueError(f"median sample interval {med:.6g} s does not match cfg.rate_hz = {cfg.rate_hz:g} Hz")


def _record(keep: dict[str, list[Tensor]], state: State, P: Tensor, y: Tensor, train: bool) -> None:
    """Append the per-sample outputs of one sample to ``keep`` (only those the loss needs when ``train``)."""
    keep["v_w"].append(state.v_w)
    keep["p_w"].append(state.p_w)
    if train:
        keep["v_body"].append(body_velocity(state.R_wi, state.R_bi, state.v_w))
        return
    keep["R_wi"].append(state.R_wi)
    keep["R_bi"].append(state.R_bi)
    keep["bg"].append(state.bg)
    keep["ba"].append(state.ba)
    keep["P_diag"].append(torch.diagonal(P, dim1=-2, dim2=-1).clone())  # a copy: the view would keep P alive
    keep["y"].append(y)


def _run_steps(state, P, memory, first, last, gyro, acc, dt, t, noise_diag, Q, cfg, model, g_w, train):
    """Steps ``first .. last - 1``; returns the last state, P, memory and the stacked outputs of those samples."""
    keep: dict[str, list[Tensor]] = {k: [] for k in _KEPT}
    for n in range(first, last):
        state, P, memory, y, _ = filter_step(
            state, P, memory, gyro[:, n - 1], acc[:, n - 1], dt[:, n - 1], t[:, n], noise_diag[:, n], Q, cfg, model, g_w=g_w
        )
        _record(keep, state, P, y, train)
    return state, P, memory, {k: torch.stack(v, dim=1) for k, v in keep.items() if v}


_KEPT = ("R_wi", "v_w", "p_w", "bg", "ba", "R_bi", "P_diag", "y", "v_body")


def run_filter(
    gyro_rad_s: Tensor,
    acc_m_s2: Tensor,
    t_s: Any,
    noise_diag: Tensor,
    state0: State,
    P0: Tensor,
    cfg: FilterConfig,
    model: Any = None,
    outputs: str = "all",
    checkpoint_steps: int | None = None,
) -> FilterOutput:
    """Run the filter over whole recordings, as :func:`pdr_core.filter.loop.run_filter` (sample 0 is the initial
    state; step n propagates with the inputs of sample n-1, then updates with ``noise_diag[:, n]``).

    Parameters
    ----------
    gyro_rad_s, acc_m_s2 : (B, N, 3) tensors, IMU frame, rad/s and m/s^2; their dtype and device are used throughout.
    t_s : (N,) or (B, N) sample times, s (kept in float64).
    noise_diag : (B, N, m) measurement variances, (m/s)^2 (may require grad).
    state0 : State (sample 0).  P0 : (B, 18, 18).  cfg : FilterConfig.  model : default :class:`BodyVelocityPseudo`.
    outputs : "all" (every field) or "train" (``p_w``, ``v_w``, ``v_body`` only: less to keep per step).
    checkpoint_steps : when set, the steps run in chunks of this many under ``torch.utils.checkpoint``: the
        backward pass recomputes each chunk instead of keeping every step's graph (same numbers, far less memory,
        about one more forward pass of time).

    Returns
    -------
    FilterOutput of tensors, per sample n = 0..N-1 the state after the update of step n.
    """
    if outputs not in OUTPUTS:
        raise ValueError(f"outputs must be one of {OUTPUTS}, not {outputs!r}")
    if checkpoint_steps is not None and (not isinstance(checkpoint_steps, int) or checkpoint_steps < 1):
        raise ValueError(f"checkpoint_steps must be a positive whole number or None, not {checkpoint_steps!r}")
    model = BodyVelocityPseudo(cfg) if model is None else model
    gyro, acc = gyro_rad_s, acc_m_s2
    like = gyro
    B = state0.p_w.shape[0]
    t = torch.as_tensor(t_s, dtype=torch.float64, device=like.device)
    t = t.expand(B, t.shape[0]) if t.ndim == 1 else t
    P0 = _const(P0, like)
    _check_inputs(gyro, acc, t, noise_diag, state0, P0, cfg)
    N = gyro.shape[1]
    dt = torch.diff(t, dim=1).to(like.dtype)  # differences in float64, then the working dtype
    Q = _const(cfg.Q, like)
    g_w = _const(cfg.gravity_w, like)
    train = outputs == "train"

    keep0: dict[str, list[Tensor]] = {k: [] for k in _KEPT}
    _record(keep0, state0, P0, torch.full((B, model.dim), float("nan"), dtype=like.dtype, device=like.device), train)
    parts = [{k: torch.stack(v, dim=1) for k, v in keep0.items() if v}]
    state, P = state0, P0
    memory = model.init_memory(state0, t[:, 0])
    chunk = N if checkpoint_steps is None or not torch.is_grad_enabled() else checkpoint_steps
    for first in range(1, N, chunk):
        args = (state, P, memory, first, min(first + chunk, N), gyro, acc, dt, t, noise_diag, Q, cfg, model, g_w, train)
        if chunk < N:
            state, P, memory, rec = torch.utils.checkpoint.checkpoint(_run_steps, *args, use_reentrant=False)
        else:
            state, P, memory, rec = _run_steps(*args)
        parts.append(rec)
    cat = lambda k: torch.cat([r[k] for r in parts], dim=1)  # noqa: E731
    v_w, p_w = cat("v_w"), cat("p_w")
    if train:
        return FilterOutput(t, p_w, None, v_w, None, None, None, None, cat("v_body"), None, None, None, state, P)
    R_wi, R_bi = cat("R_wi"), cat("R_bi")
    increments = torch.cat([p_w[:, :1], 0.5 * (v_w[:, :-1] + v_w[:, 1:]) * dt[..., None]], dim=1)
    return FilterOutput(
        t_s=t,
        p_w=p_w,
        p_inter_w=torch.cumsum(increments, dim=1),
        v_w=v_w,
        q_wi_wxyz=rot_to_quat(R_wi),
        bg=cat("bg"),
        ba=cat("ba"),
        q_bi_wxyz=rot_to_quat(R_bi),
        v_body=body_velocity(R_wi, R_bi, v_w),
        noise_diag=noise_diag,
        P_diag=cat("P_diag"),
        y_meas=cat("y"),
        state=state,
        P=P,
    )
