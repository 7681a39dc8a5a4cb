"""The HTML report of a run: one page per recording with interactive plots (Plotly, the ``report`` extra), and the
index page of an evaluation (``docs/outputs.md``, "The HTML report").

A page shows the horizontal trajectory (IEKF, Inter, the baselines when given) over the reference (motion capture,
waypoints, or GPS fixes with their accuracy circles) and the floor plan when given, the 1-sigma position uncertainty
as ellipses every few seconds, the speed smoothed over a stride (:mod:`pdr_core.io.display`; the raw speed a legend
toggle), the walking direction and the phone's yaw, the 1-sigma position and heading uncertainty over time, the
metrics against the baselines, the recording's attributes and the run's status and warnings.

The page is a sink (:class:`ReportSink`) fed by the run's estimate stream; what it keeps is decimated for display
(at most :data:`MAX_POINTS` samples per series, whatever the length of the recording), never the numbers: the
speed is smoothed at the full rate before it is decimated, the metrics are the run's own. Plotly's JavaScript is
inlined (one file that works offline and can be moved alone) or written once beside the pages
(``plotly-VERSION.min.js``) and referred to by its name (``plotlyjs="directory"``); never fetched from a network.
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

import numpy as np

import pdr_core.strict_json as strict_json
from pdr_core.about import install_hint
from pdr_core.config import ErrorState as E
from pdr_core.errors import InputError
from pdr_core.evaluation.metrics import apply_2d, format_metric, frame_fit, metric_label, points_word, unfit_2d
from pdr_core.model.fusion import describe
from pdr_core.io.sequence import atomic_output
from pdr_core.io.display import MIN_WALK_SPEED_M_S, SPEED_WINDOW_S, CentredMean, Decimator, reference_display, speed_h, window_samples, yaw_deg_of_q

MAX_POINTS = 12_000  # samples per series on a page (trajectories, time series), for any length of recording
MAX_REFERENCE_POINTS = 12_000  # samples of a dense reference drawn; waypoints / GPS fixes drawn
MAX_FIXES = 3_000  # waypoints or GPS fixes drawn (every k-th beyond)
MAX_CIRCLES = 600  # GPS accuracy circles drawn (every k-th fix beyond)
MAX_ELLIPSES = 400  # uncertainty ellipses on the map (filled, one trace: a band)
ELLIPSE_EVERY_S = 1.0  # an ellipse every this many seconds, or sparser to stay within MAX_ELLIPSES
PAGE_DATA_MAX_BYTES = 3_000_000  # a page without Plotly's JavaScript and without a floor plan image stays below this
TRAJECTORY_HEIGHT_PX = 640
TIMESERIES_HEIGHT_PX = 720
# the figures of a page's metrics table, in this order (pdr_core.evaluation.metrics.METRIC_TEXT: labels, formats)
PAGE_METRICS = ("ate", "ate_aligned", "rte", "rte_aligned", "rte_10s", "vel_rmse", "wp_rmse_aligned", "wp_rmse_abs", "seg_vel_rmse", "dist_err",
                "dist_est_m", "dist_ref_m", "n_wp", "fit_yaw_rad", "duration_s", "wp_duration_s", "valid_fraction")
# attributes listed first on a page (the others follow by name)
ATTR_ORDER = ("name", "source_format", "device", "platform", "app_version", "person", "placement", "motion", "rate_hz", "acc_lin_source", "gt_kind", "gt_frame", "gt_time_offset_s", "sync_report")
# one colour per quantity: the IEKF's track and speed blue, its walking direction red, its position uncertainty brown
COLORS = {"iekf": "#1f77b4", "walk": "#d62728", "inter": "#ff7f0e", "ref": "#111111", "sigma": "#8c564b", "yaw": "#9467bd", "gps": "#2ca02c"}
SIGMA_FILL = "rgba(140,86,75,0.16)"  # the 1-sigma band on the map: COLORS["sigma"], light
VIEW_LABELS = {"ref": "aligned: the reference onto the run (the metrics' fit)", "track": "aligned: the run onto the plan (the metrics' fit)"}


def require_plotly():
    """The ``plotly`` module, or an :class:`InputError` naming the extra that installs it."""
    try:
        import plotly  # noqa: F401
        import plotly.graph_objects  # noqa: F401
    except ImportError:
        raise InputError(None, f"--report needs plotly ({install_hint('report')})") from None
    return plotly


def plotlyjs_asset_name() -> str:
    """File name of the shared Plotly script beside the pages: ``plotly-VERSION.min.js``."""
    from plotly.offline import get_plotlyjs_version

    return f"plotly-{get_plotlyjs_version()}.min.js"


def write_plotlyjs_asset(folder: "str | os.PathLike[str]") -> Path:
    """Plotly's script into ``folder`` (atomically), unless a file of that name and size is already there."""
    from plotly.offline import get_plotlyjs

    path = Path(folder) / plotlyjs_asset_name()
    js = get_plotlyjs().encode()
    if not (path.is_file() and path.stat().st_size == len(js)):
        with atomic_output(path) as tmp:
            tmp.write_bytes(js)
    return path


def _wrap_gaps(deg: np.ndarray) -> np.ndarray:
    """Angles (deg) in (-180, 180] with the sample after each wrap set to NaN, so no line crosses the plot."""
    a = (np.asarray(deg, dtype=float) + 180.0) % 360.0 - 180.0
    out = a.copy()
    jump = np.abs(np.diff(a)) > 180.0
    out[1:][jump] = np.nan
    return out


def _f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32)


def _jlist(a) -> list:
    """An array as a JSON list for a Plotly button's arguments (where typed arrays are not read): mm, null for NaN."""
    return [round(float(v), 3) if np.isfinite(v) else None for v in np.asarray(a, dtype=float)]


def _every(n: int, at_most: int) -> int:
    return max(1, int(np.ceil(n / max(1, at_most))))


def _polygons(cx: np.ndarray, cy: np.ndarray, rx: np.ndarray, ry: np.ndarray, n_vertices: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned ellipses (centres, semi-axes; m) as one NaN-separated polyline (x, y)."""
    a = np.linspace(0.0, 2.0 * np.pi, n_vertices + 1)
    xs = cx[:, None] + rx[:, None] * np.cos(a)[None]
    ys = cy[:, None] + ry[:, None] * np.sin(a)[None]
    sep = np.full((len(cx), 1), np.nan)
    return np.hstack([xs, sep]).ravel(), np.hstack([ys, sep]).ravel()


class ReportSink:
    """The HTML page of one run (a sink: ``open``, ``append``, ``close``, ``abort``; ``docs/outputs.md``).

    Parameters
    ----------
    path : the page, ``NAME.html`` (written under a temporary name, renamed by ``close``).
    gt : the recording's :class:`~pdr_core.io.sequence.Reference`, or None.
    attrs : the recording's attributes (device, rates, ``acc_lin_source``, ``sync_report``, ...), shown in a table.
    floor_plan : ``(png_path, width_m, height_m)``: an image drawn under the map, spanning x in [0, width_m] and
        y in [0, height_m] of the reference's frame (its top edge at y = height_m), or None.
    baselines : ``{label: metrics}`` of other methods on this recording (pdr-eval's baselines), shown beside the
        run's own IEKF and Inter metrics.
    baseline_tracks : ``{label: (t_s (K,), p (K, 2|3))}`` positions of those methods, drawn (hidden until clicked
        in the legend); decimated like the rest.
    notes : warnings about the recording (repairs made while reading, ...); read at ``close`` (a list that the
        run fills works).
    plotlyjs : ``"inline"`` (Plotly's script in the page) or ``"directory"`` (``plotly-VERSION.min.js`` written
        once beside the page and referred to).
    max_points : samples per series kept for display (:class:`pdr_core.io.display.Decimator`).
    """

    def __init__(self, path, gt=None, attrs: dict | None = None, floor_plan=None, baselines: dict | None = None, baseline_tracks: dict | None = None, notes=None, plotlyjs: str = "inline", max_points: int = MAX_POINTS) -> None:
        require_plotly()
        if plotlyjs not in ("inline", "directory"):
            raise ValueError("plotlyjs must be 'inline' or 'directory'")
        self.path = Path(path)
        self.gt = gt
        self.attrs = dict(attrs or {})
        self.floor_plan = None if floor_plan is None else _read_floor_plan(floor_plan)
        self.baselines = dict(baselines or {})
        self.baseline_tracks = dict(baseline_tracks or {})
        self.notes = notes if notes is not None else []
        self.plotlyjs = plotlyjs
        self.max_points = int(max_points)

    # --- the stream ------------------------------------------------------------------------------------

    def open(self, res) -> None:
        rate = float(getattr(res.config, "rate_hz", 0.0) or 0.0)
        self.n_window = window_samples(rate) if rate > 0 else 1
        self._smooth = CentredMean(self.n_window)
        self._dec = Decimator(self.max_points)  # the samples as they are
        self._dec_smooth = Decimator(self.max_points)  # the smoothed speed and velocity, which lag the stream
        self._n_in = 0
        self._t0: float | None = None

    def append(self, t_s, est) -> None:
        t = np.asarray(t_s, dtype=float)
        if not len(t):
            return
        if self._t0 is None:
            self._t0 = float(t[0])
        v = np.asarray(est["v_w"], dtype=float)
        speed = speed_h(v)
        # kept as they are (decimated); what is derived from them is computed at close, on the kept samples only
        fields = {"t": t - self._t0, "p": np.asarray(est["p_w"])[:, :2], "pi": np.asarray(est["p_inter_w"])[:, :2], "speed_raw": speed, "q": est["q_wi"], "P": est["P_diag"]}
        self._dec.add(self._n_in, fields)
        self._n_in += len(t)
        self._take(self._smooth.push(np.column_stack([speed, v[:, 0], v[:, 1]])))

    def _take(self, piece) -> None:
        i0, s = piece
        if len(s):
            self._dec_smooth.add(i0, {"s": s})

    def close(self, res) -> None:
        self._take(self._smooth.finish())
        idx, d = self._dec.result()
        idx_s, ds = self._dec_smooth.result()
        if not d:  # nothing was appended
            d = {"t": np.empty(0), "p": np.empty((0, 2)), "pi": np.empty((0, 2)), "speed_raw": np.empty(0), "q": np.empty((0, 4)), "P": np.empty((0, 18))}
        if not np.array_equal(idx, idx_s):  # both saw every sample: the same indices (Decimator)
            raise AssertionError("report: smoothed and raw samples out of step")
        P = np.asarray(d.pop("P"), dtype=float).reshape(-1, 18)
        d["sig_xy"] = np.sqrt(np.maximum(P[:, E.P][:, :2], 0.0))
        d["sig_yaw_deg"] = np.degrees(np.sqrt(np.maximum(P[:, E.R][:, 2], 0.0)))
        d["yaw_deg"] = yaw_deg_of_q(np.asarray(d.pop("q"), dtype=float).reshape(-1, 4))
        s = ds.get("s", np.empty((0, 3)))
        d["speed"] = s[:, 0] if len(s) else np.empty(0)
        walk = np.degrees(np.arctan2(s[:, 2], s[:, 1])) if len(s) else np.empty(0)
        walk[~(d["speed"] >= MIN_WALK_SPEED_M_S)] = np.nan
        d["walk_deg"] = walk
        self.display = d
        self.stride = self._dec.final_stride
        page = self.render(res)
        if self.plotlyjs == "directory":
            write_plotlyjs_asset(self.path.parent)
        with atomic_output(self.path) as tmp:  # the page appears complete or not at all
            tmp.write_text(page, encoding="utf-8")

    def abort(self) -> None:
        """Nothing was written yet (the page is written by ``close`` only): drop what was kept."""
        self._dec = self._dec_smooth = self._smooth = None

    # --- the page --------------------------------------------------------------------------------------

    def figures(self, res) -> tuple:
        """The two Plotly figures of the page: the map, and the time series (speed, heading, uncertainty)."""
        import plotly.graph_objects as go
        from plotly.subplots import make_subplots

        d, t0 = self.display, (self._t0 or 0.0)
        gt = self.gt
        fmap = go.Figure()
        hover_t = "t = %{customdata:.1f} s<br>x = %{x:.2f} m<br>y = %{y:.2f} m"
        # every trace of the map with its role: "ref" (the reference) or "track" (the run's estimates); the view
        # "aligned" draws one of the two through the metrics' fit (frame_fit), "as run" each in its own frame
        roles: list[str] = []

        def add(role: str, trace) -> None:
            roles.append(role)
            fmap.add_trace(trace)

        ref = None
        points = points_word(gt.kind) if gt is not None else "reference points"
        if gt is not None and gt.kind == "dense" and np.any(gt.valid):
            ref = reference_display(gt, t0, MAX_REFERENCE_POINTS)
            add("ref", go.Scatter(x=_f32(ref["x"]), y=_f32(ref["y"]), customdata=_f32(ref["t"]), mode="lines", name="reference (motion capture)", line=dict(color=COLORS["ref"], width=2), hovertemplate="reference<br>" + hover_t + "<extra></extra>"))
        elif gt is not None and np.any(gt.valid):
            ok = np.asarray(gt.valid, bool)
            t_w, p_w = gt.t_s[ok] - t0, gt.p_m[ok]
            acc = None if gt.accuracy_m is None else np.asarray(gt.accuracy_m, float)[ok]
            if gt.kind == "gps" and acc is not None and np.any(np.isfinite(acc)):
                k = _every(len(t_w), MAX_CIRCLES)
                m = np.isfinite(acc[::k])
                cx, cy = _polygons(p_w[::k, 0][m], p_w[::k, 1][m], acc[::k][m], acc[::k][m], 32)
                add("ref", go.Scatter(x=_f32(cx), y=_f32(cy), mode="lines", fill="toself", name="GPS accuracy (1 sigma)", line=dict(color=COLORS["gps"], width=0.5), fillcolor="rgba(44,160,44,0.10)", hoverinfo="skip"))
            k = _every(len(t_w), MAX_FIXES)
            extra = [t_w[::k]]
            tmpl = "t = %{customdata[0]:.1f} s<br>x = %{x:.2f} m<br>y = %{y:.2f} m"
            if acc is not None:
                extra.append(acc[::k])
                tmpl += "<br>accuracy %{customdata[1]:.1f} m"
            if gt.floor is not None:
                extra.append(np.asarray(gt.floor, float)[ok][::k])
                tmpl += f"<br>floor %{{customdata[{len(extra) - 1}]}}"
            mode = "markers" if gt.kind == "gps" else "lines+markers"
            add("ref", go.Scatter(x=_f32(p_w[::k, 0]), y=_f32(p_w[::k, 1]), customdata=np.column_stack(extra).astype(np.float32), mode=mode, name=points, marker=dict(color=COLORS["gps"] if gt.kind == "gps" else COLORS["ref"], size=6, symbol="square" if gt.kind == "waypoints" else "circle"), line=dict(color=COLORS["ref"], width=1, dash="dash"), hovertemplate=f"{gt.kind}<br>" + tmpl + "<extra></extra>"))
        # the 1-sigma uncertainty: filled ellipses every ELLIPSE_EVERY_S (or sparser, at most MAX_ELLIPSES) in one
        # light trace without outlines, under the tracks: they join into a band of one tint (overlaps not darker)
        t = d["t"]
        if len(t):
            span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
            every_s = max(ELLIPSE_EVERY_S, span / MAX_ELLIPSES)
            picks = np.unique(np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, every_s)))
            picks = picks[picks < len(t)]
            ok = np.all(np.isfinite(d["sig_xy"][picks]), axis=1) & np.all(np.isfinite(d["p"][picks]), axis=1)
            picks = picks[ok]
            ex, ey = _polygons(d["p"][picks, 0], d["p"][picks, 1], d["sig_xy"][picks, 0], d["sig_xy"][picks, 1])
            add("track", go.Scatter(x=_f32(ex), y=_f32(ey), mode="lines", fill="toself", name="1-sigma position", line=dict(width=0, color=COLORS["sigma"]), fillcolor=SIGMA_FILL, hoverinfo="skip"))
        for label, (tb, pb) in self.baseline_tracks.items():
            tb, pb = np.asarray(tb, float), np.asarray(pb, float)
            k = _every(len(tb), self.max_points)
            add("track", go.Scatter(x=_f32(pb[::k, 0]), y=_f32(pb[::k, 1]), mode="lines", name=label, line=dict(width=1, dash="dot"), visible="legendonly", hoverinfo="skip"))
        add("track", go.Scatter(x=_f32(d["pi"][:, 0]), y=_f32(d["pi"][:, 1]), customdata=_f32(t), mode="lines", name="Inter (integral of v)", line=dict(color=COLORS["inter"], width=1, dash="dash"), hovertemplate="Inter<br>" + hover_t + "<extra></extra>"))
        add("track", go.Scatter(x=_f32(d["p"][:, 0]), y=_f32(d["p"][:, 1]), customdata=_f32(t), mode="lines", name="IEKF", line=dict(color=COLORS["iekf"], width=2), hovertemplate="IEKF<br>" + hover_t + "<extra></extra>"))
        if len(t):
            add("track", go.Scatter(x=_f32(d["p"][:1, 0]), y=_f32(d["p"][:1, 1]), mode="markers", name="start", marker=dict(color="black", size=9, symbol="circle-open", line=dict(width=2)), hovertemplate="start<extra></extra>"))
        images = []
        if self.floor_plan is not None:
            uri, w_m, h_m = self.floor_plan
            images.append(dict(source=uri, xref="x", yref="y", x=0.0, y=h_m, sizex=w_m, sizey=h_m, xanchor="left", yanchor="top", sizing="stretch", layer="below", opacity=0.9))
        fmap.update_layout(
            template="plotly_white", height=TRAJECTORY_HEIGHT_PX, margin=dict(l=60, r=20, t=40, b=50), title=dict(text="Horizontal trajectory", x=0.01),
            xaxis=dict(title="x (m)", zeroline=False), yaxis=dict(title="y (m)", scaleanchor="x", scaleratio=1, zeroline=False),
            legend=dict(orientation="h", y=-0.12), images=images, hovermode="closest",
        )
        self.frame = self._frames(fmap, roles, res)
        # --- the time series        # --- the time series
        fts = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.06, specs=[[{}], [{}], [{"secondary_y": True}]],
                            subplot_titles=(f"Horizontal speed (smoothed over {SPEED_WINDOW_S:g} s)", "Heading (deg, from x towards y)", "1-sigma uncertainty"))
        tt = _f32(t)
        ts = "t = %{x:.1f} s<br>"
        fts.add_trace(go.Scatter(x=tt, y=_f32(d["speed"]), name="IEKF speed", line=dict(color=COLORS["iekf"], width=1.5), hovertemplate=ts + "%{y:.2f} m/s<extra>IEKF</extra>"), row=1, col=1)
        fts.add_trace(go.Scatter(x=tt, y=_f32(d["speed_raw"]), name="IEKF speed, raw", line=dict(color=COLORS["iekf"], width=0.6), opacity=0.5, visible="legendonly", hovertemplate=ts + "%{y:.2f} m/s<extra>raw</extra>"), row=1, col=1)
        if ref is not None:
            fts.add_trace(go.Scatter(x=_f32(ref["t"]), y=_f32(ref["speed"]), name="reference speed", line=dict(color=COLORS["ref"], width=1.2), hovertemplate=ts + "%{y:.2f} m/s<extra>reference</extra>"), row=1, col=1)
        fts.add_trace(go.Scatter(x=tt, y=_f32(_wrap_gaps(d["walk_deg"])), name="IEKF walking direction", line=dict(color=COLORS["walk"], width=1.5), hovertemplate=ts + "%{y:.0f} deg<extra>walking</extra>"), row=2, col=1)
        if ref is not None:
            # in the frame the map opens in: the run's, after the metrics' fit when the reference was moved into it
            turn, name = (float(np.degrees(np.arctan2(self.frame["fit"][0][1, 0], self.frame["fit"][0][0, 0]))), "reference walking direction (after the fit)") if self.frame["moved"] == "ref" else (0.0, "reference walking direction")
            fts.add_trace(go.Scatter(x=_f32(ref["t"]), y=_f32(_wrap_gaps(ref["walk_deg"] - turn)), name=name, line=dict(color=COLORS["ref"], width=1.2), hovertemplate=ts + "%{y:.0f} deg<extra>reference</extra>"), row=2, col=1)
        fts.add_trace(go.Scatter(x=tt, y=_f32(_wrap_gaps(d["yaw_deg"])), name="IEKF phone yaw (x axis)", line=dict(color=COLORS["yaw"], width=1), visible="legendonly", hovertemplate=ts + "%{y:.0f} deg<extra>phone yaw</extra>"), row=2, col=1)
        fts.add_trace(go.Scatter(x=tt, y=_f32(np.hypot(d["sig_xy"][:, 0], d["sig_xy"][:, 1])), name="position (m)", line=dict(color=COLORS["sigma"], width=1.5), hovertemplate=ts + "%{y:.2f} m<extra>position</extra>"), row=3, col=1, secondary_y=False)
        fts.add_trace(go.Scatter(x=tt, y=_f32(d["sig_yaw_deg"]), name="heading (deg)", line=dict(color=COLORS["walk"], width=1.5, dash="dot"), hovertemplate=ts + "%{y:.1f} deg<extra>heading</extra>"), row=3, col=1, secondary_y=True)
        fts.update_yaxes(title_text="m/s", row=1, col=1, rangemode="tozero")
        fts.update_yaxes(title_text="deg", row=2, col=1, range=[-180, 180], tickvals=[-180, -90, 0, 90, 180])
        fts.update_yaxes(title_text="position (m)", row=3, col=1, secondary_y=False, rangemode="tozero")
        fts.update_yaxes(title_text="heading (deg)", row=3, col=1, secondary_y=True, rangemode="tozero", showgrid=False, tickmode="auto", nticks=6)
        fts.update_xaxes(title_text="time since start (s)", row=3, col=1)
        fts.update_layout(template="plotly_white", height=TIMESERIES_HEIGHT_PX, margin=dict(l=60, r=60, t=40, b=50), hovermode="x", legend=dict(orientation="h", y=-0.08))
        return fmap, fts

    def _frames(self, fmap, roles: list[str], res) -> dict:
        """Put the map in its opening view and add the switch between the views (a Plotly button).

        With the metrics' fit (:func:`pdr_core.evaluation.metrics.frame_fit`, the run's frame onto the reference's)
        the view "aligned" draws the reference in the run's frame through the inverse of that fit, or, over a floor
        plan (an image in the reference's frame, which cannot be turned), the run's tracks onto the plan through the
        fit; "as run" draws each in its own frame. A floor plan's view opens on the walk (the tracks and the
        reference), not the whole plan. Returns what was drawn: ``view`` ("aligned" or "as run"), ``moved``
        ("ref", "track" or None), ``fit`` (or None) and ``points`` (the reference's first point as drawn)."""
        fit = frame_fit(res.metrics) if res.status == "ok" else None
        on_plan = self.floor_plan is not None
        moved = None if fit is None else ("track" if on_plan else "ref")
        as_run = [(np.asarray(tr.x, float), np.asarray(tr.y, float)) for tr in fmap.data]

        def view(aligned: bool):
            out = []
            for (x, y), role in zip(as_run, roles):
                if aligned and role == moved:
                    q = np.column_stack([x, y])
                    q = apply_2d(*fit, q) if moved == "track" else unfit_2d(fit, q)
                    x, y = q[:, 0], q[:, 1]
                out.append((x, y))
            return out

        def ranges(xy) -> dict:
            """The axis ranges on the walk: the tracks and the reference with a margin (not hidden traces)."""
            keep = [i for i, tr in enumerate(fmap.data) if tr.visible != "legendonly"]
            xs = np.concatenate([xy[i][0] for i in keep] or [np.zeros(1)])
            ys = np.concatenate([xy[i][1] for i in keep] or [np.zeros(1)])
            ok = np.isfinite(xs) & np.isfinite(ys)
            if not ok.any():
                return {"xaxis.autorange": True, "yaxis.autorange": True}
            lo, hi = np.array([xs[ok].min(), ys[ok].min()]), np.array([xs[ok].max(), ys[ok].max()])
            pad = 0.08 * float(np.max(hi - lo)) + 2.0
            return {"xaxis.range": [float(lo[0] - pad), float(hi[0] + pad)], "yaxis.range": [float(lo[1] - pad), float(hi[1] + pad)]}

        opening = view(fit is not None)
        for tr, (x, y) in zip(fmap.data, opening):
            tr.x, tr.y = _f32(x), _f32(y)
        if on_plan:
            r = ranges(opening)
            fmap.update_layout({k.replace(".", "_"): v for k, v in r.items()})
        if fit is not None:
            idx = [i for i, role in enumerate(roles) if role == moved]
            buttons = []
            for label, xy in ((VIEW_LABELS[moved], opening), ("as run: each in its own frame", view(False))):
                lay = ranges(xy) if on_plan else {"xaxis.autorange": True, "yaxis.autorange": True}
                buttons.append(dict(label=label, method="update", args=[{"x": [_jlist(xy[i][0]) for i in idx], "y": [_jlist(xy[i][1]) for i in idx]}, lay, idx]))
            fmap.update_layout(updatemenus=[dict(type="buttons", direction="right", buttons=buttons, showactive=True, active=0, x=0.2, xanchor="left", y=1.01, yanchor="bottom", pad=dict(r=0, t=0), font=dict(size=11))])
        # the reference's positions (not the GPS accuracy circles) as drawn at the opening
        first = next((i for i, (role, tr) in enumerate(zip(roles, fmap.data)) if role == "ref" and not tr.fill), None)
        return {"view": "aligned" if fit is not None else "as run", "moved": moved, "fit": fit, "ref_xy": None if first is None else np.column_stack(opening[first])}

    def render(self, res) -> str:
        """The page's HTML (needs :meth:`close`'s display data)."""
        import plotly.io as pio

        fmap, fts = self.figures(res)
        cfg = {"displaylogo": False, "responsive": True, "scrollZoom": True}
        div_map = pio.to_html(fmap, full_html=False, include_plotlyjs=False, div_id="trajectory", config=cfg, default_width="100%", default_height=f"{TRAJECTORY_HEIGHT_PX}px")
        div_ts = pio.to_html(fts, full_html=False, include_plotlyjs=False, div_id="timeseries", config=cfg, default_width="100%", default_height=f"{TIMESERIES_HEIGHT_PX}px")
        title = html.escape(str(res.name))
        warnings = self._warnings(res)
        quality = getattr(res, "quality", "ok") if res.status == "ok" else "suspect"
        summary = describe(getattr(res, "fusion", None) or {}, quality, list(getattr(res, "quality_reasons", []) or []))
        parts = [
            f"<h1>{title}</h1>",
            f'<p class="status {"ok" if quality == "ok" else "bad"}" id="verdict">verdict: {html.escape(summary[0][1])}</p>',
            '<table class="kv summary" id="summary">' + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in summary[1:]) + f"<tr><th>filter</th><td>{html.escape(res.status)}</td></tr></table>",
        ]
        if warnings:
            parts.append('<div class="warnings"><b>Warnings</b><ul>' + "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul></div>")
        how = _NOTE_HOW.format(window=SPEED_WINDOW_S, stride=self._stride_note())
        parts += [div_map, _NOTE_SHORT.format(frame=html.escape(self._frame_note())), div_ts,
                  f'<details class="how" id="how-to-read"><summary>How to read this</summary><p class="note">{html.escape(how)}</p></details>']
        parts.append("<h2>Metrics</h2>" + self._metrics_table(res))
        parts.append("<h2>Recording</h2>" + _kv_table(self._attr_rows()))
        parts.append("<h2>Run</h2>" + _kv_table(self._run_rows(res)))
        return _page(f"pdr report: {title}", "\n".join(parts), self._script_tag())

    def _frame_note(self) -> str:
        """One sentence on the frame the map is drawn in (:meth:`_frames`)."""
        f = self.frame
        if self.gt is None or not np.any(self.gt.valid):
            return ""
        if f["fit"] is None:
            return " The reference is drawn in its own frame (no fit: the run has no metrics), which may differ from the run's by a rotation."
        deg = float(np.degrees(np.arctan2(f["fit"][0][1, 0], f["fit"][0][0, 0])))
        what = "the run's tracks are turned onto the floor plan" if f["moved"] == "track" else "the reference is drawn in the run's frame"
        return (f" Aligned view: {what} by the fit that the yaw-fitted metrics use (from the run's frame to the reference's: a turn "
                f"of {deg:.1f} deg and a shift); the button 'as run' draws each in its own frame.")

    def _script_tag(self) -> str:
        if self.plotlyjs == "directory":
            return f'<script src="{html.escape(plotlyjs_asset_name())}" charset="utf-8"></script>'
        from plotly.offline import get_plotlyjs

        return f'<script type="text/javascript">{get_plotlyjs()}</script>'

    def _stride_note(self) -> str:
        n = self._dec.n_seen
        if self.stride <= 1:
            return f"every sample shown ({n})"
        return f"every {self.stride}-th of {n} samples shown (display only; the metrics use every sample)"

    def _warnings(self, res) -> list[str]:
        w = []
        if res.status != "ok":
            w.append(f"the run stopped: {res.status}; the estimates after sample {res.stop_sample} are missing")
        if res.n_gated:
            w.append(f"{res.n_gated} update(s) skipped by the gate (gate_chi2 / yaw_aid_gate_sigmas)")
        if res.n_floored:
            w.append(f"{res.n_floored} step(s) after which a covariance entry was raised to p_floor")
        for n in self.notes:
            w.append(n.describe() if hasattr(n, "describe") else str(n))
        return w

    def _metrics_table(self, res) -> str:
        """The metrics against the reference: a row per figure (its label with its unit), a column per method."""
        cols = {}
        if res.metrics:
            cols["IEKF"] = res.metrics
        if res.metrics_inter:
            cols["Inter"] = res.metrics_inter
        cols.update(self.baselines)
        if not cols:
            return "<p>No metrics: the recording has no reference, or none were computed.</p>"

        def finite(m, k):
            v = _scalar(m.get(k))
            return v is not None and bool(np.isfinite(v))

        # the figures known for at least one method
        keys = [k for k in PAGE_METRICS if any(finite(m, k) for m in cols.values())]
        if not keys:
            kind = "" if self.gt is None else f" (the metrics of a dense reference are not defined against {self.gt.kind})"
            return f"<p>No metric could be computed against this reference{kind}.</p>"
        points = points_word(self.gt.kind) if self.gt is not None else "reference points"
        head = "<tr><th>figure</th>" + "".join(f"<th>{html.escape(str(name))}</th>" for name in cols) + "</tr>"
        body = "".join(f"<tr><th>{html.escape(metric_label(k, points))}</th>" + "".join(f'<td class="num">{format_metric(_scalar(m.get(k)), k)}</td>' for m in cols.values()) + "</tr>" for k in keys)
        note = ('<p class="note">IEKF: the filter\'s position. Inter: the integral of the filter\'s velocity, a second '
                "estimate from the same run." + (" The others are baselines from the same start." if self.baselines else "") + "</p>")
        return f'<table class="metrics" id="metrics">{head}{body}</table>{note}'

    def _attr_rows(self) -> list[tuple[str, str]]:
        a = {k: v for k, v in self.attrs.items() if not str(k).startswith("_") and k not in ("format", "format_version")}
        order = [k for k in ATTR_ORDER if k in a] + sorted(k for k in a if k not in ATTR_ORDER)
        rows = [(k, _attr_text(a[k])) for k in order]
        if self.gt is not None:
            rows.append(("reference", f"{self.gt.kind}, {len(self.gt.t_s)} samples, {int(np.sum(self.gt.valid))} valid"))
        if self.floor_plan is not None:
            rows.append(("floor plan", f"{self.floor_plan[1]:g} m x {self.floor_plan[2]:g} m"))
        return rows

    def _run_rows(self, res) -> list[tuple[str, str]]:
        d = self.display
        dur = float(d["t"][-1] - d["t"][0]) if len(d["t"]) > 1 else 0.0
        ini = res.init
        rows = [("status", res.status), ("duration", f"{dur:.1f} s ({self._dec.n_seen} samples)"), ("initial state", f"{ini.method}" + (f": {ini.note}" if ini.note else "")),
                ("adapter", strict_json.dumps(res.adapter)), ("gated updates", str(res.n_gated)), ("covariance floor events", str(res.n_floored))]
        if res.input_path is not None:
            rows.insert(0, ("input", str(res.input_path)))
        cfg = res.config.to_dict() if hasattr(res.config, "to_dict") else {}
        rows.append(("configuration", strict_json.dumps(cfg, default=str)))
        return rows


def _scalar(v):
    if isinstance(v, (bool, np.bool_)):
        return None
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    return None


def _attr_text(v) -> str:
    if isinstance(v, (list, dict)):
        return strict_json.dumps(v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _read_floor_plan(fp) -> tuple[str, float, float]:
    """``(png_path, width_m, height_m)`` -> (data URI, width, height); an :class:`InputError` for a bad one."""
    try:
        path, w_m, h_m = fp
        w_m, h_m = float(w_m), float(h_m)
    except (TypeError, ValueError):
        raise InputError(None, "floor_plan must be (image path, width_m, height_m)") from None
    if not (np.isfinite(w_m) and np.isfinite(h_m) and w_m > 0 and h_m > 0):
        raise InputError(path, f"floor plan size must be positive metres, found {w_m!r} x {h_m!r}")
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read the floor plan ({e.strerror or e})") from None
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        mime = "image/png"
    elif data[:3] == b"\xff\xd8\xff":
        mime = "image/jpeg"
    else:
        raise InputError(path, "floor plan is not a PNG or JPEG image")
    return f"data:{mime};base64,{base64.b64encode(data).decode()}", w_m, h_m


def _kv_table(rows) -> str:
    body = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{_long(v)}</td></tr>" for k, v in rows)
    return f'<table class="kv">{body}</table>'


def _long(text: str, limit: int = 300) -> str:
    """Text for a cell; a long one folded in a <details>."""
    s = str(text)
    if len(s) <= limit:
        return html.escape(s)
    return f"<details><summary>{html.escape(s[:120])} ...</summary><pre>{html.escape(s)}</pre></details>"


_NOTE_SHORT = '<p class="note">Drag to zoom, double-click to reset, click a legend entry to show or hide it.{frame}</p>'
_NOTE_HOW = (
    "The shaded band is the filter's 1-sigma position uncertainty: filled ellipses every second or so (at most "
    f"{MAX_ELLIPSES}) whose semi-axes are its 1-sigma of x and y (the diagonal of P, docs/outputs.md: the result keeps no "
    "correlation, so they are drawn axis-aligned, inside the same box as the 1-sigma ellipse). They are the spread "
    "of the filter's invariant position error: the position error once the orientation error has been undone as a "
    "rotation about the world origin, which is the position's own spread near the origin and differs from it far "
    "from it (docs/outputs.md). "
    "Speed: the centred moving average of the horizontal speed over {window:g} s (one stride); the "
    "raw speed is a legend entry. Walking direction: the direction of the velocity averaged likewise, shown while "
    "the averaged speed is above 0.2 m/s. Heading uncertainty: the filter's 1-sigma of the orientation error about "
    "the vertical. Samples: {stride}. Metrics: docs/metrics.md."
)
_CSS = """
body { font-family: system-ui, -apple-system, Segoe UI, Roboto, sans-serif; margin: 1.2em auto; max-width: 1300px; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
.status { font-weight: bold; } .status.ok { color: #2a7a2a; } .status.bad { color: #b00020; }
.warnings { background: #fff4e5; border: 1px solid #f0b060; padding: 0.4em 1em; margin: 0.6em 0; }
.note { color: #555; font-size: 0.88em; max-width: 1100px; }
table { border-collapse: collapse; font-size: 0.9em; margin: 0.4em 0; }
th, td { border: 1px solid #ddd; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
table.kv th { background: #f6f6f6; font-weight: 600; white-space: nowrap; }
table.metrics th, table.index th { background: #f0f3f7; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.index th { cursor: pointer; user-select: none; } table.index th:hover { background: #dde6f0; }
div.wide { overflow-x: auto; } table.index { font-size: 0.82em; }
pre { white-space: pre-wrap; word-break: break-all; max-width: 1100px; }
"""


def _page(title: str, body: str, script_tag: str) -> str:
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{title}</title>\n<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<style>{_CSS}</style>\n{script_tag}\n</head>\n<body>\n{body}\n</body>\n</html>\n"
    )


# --- the index page of an evaluation ---------------------------------------------------------------------

_SORT_JS = """
<script>
// click a header to sort its table by that column (again: the other way); n/a sorts last
document.querySelectorAll("table.index").forEach(function (table) {
  table.querySelectorAll("th").forEach(function (th, col) {
    th.addEventListener("click", function () {
      var asc = th.dataset.order !== "asc";
      table.querySelectorAll("th").forEach(function (h) { delete h.dataset.order; });
      th.dataset.order = asc ? "asc" : "desc";
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var key = function (r) { var c = r.cells[col]; return c.dataset.v !== undefined ? c.dataset.v : c.textContent; };
      rows.sort(function (a, b) {
        var x = key(a), y = key(b), nx = x === "" ? NaN : Number(x), ny = y === "" ? NaN : Number(y);
        if (!isNaN(nx) || !isNaN(ny)) {
          if (isNaN(nx)) return 1; if (isNaN(ny)) return -1;
          return asc ? nx - ny : ny - nx;
        }
        return asc ? x.localeCompare(y) : y.localeCompare(x);
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
</script>
"""


def _index_table(rows: list[dict], columns: list[tuple[str, str]], link_key: str | None) -> str:
    """A sortable table: ``columns`` (key, label); numeric cells carry their value in ``data-v``."""
    head = "<thead><tr>" + "".join(f"<th>{html.escape(lab)}</th>" for _, lab in columns) + "</tr></thead>"
    out = []
    for r in rows:
        cells = []
        for k, _ in columns:
            v = r.get(k, "")
            sv = _scalar(v)
            if sv is not None:
                metric = k.split(":")[-1]
                dv = "" if not np.isfinite(sv) else repr(abs(sv) if metric == "dist_err" else sv)
                text = str(int(v)) if isinstance(v, (int, np.integer)) else format_metric(sv, metric)
                cells.append(f'<td class="num" data-v="{dv}">{text}</td>')
            elif k == link_key and r.get("page"):
                cells.append(f'<td><a href="{html.escape(r["page"])}">{html.escape(str(v))}</a></td>')
            else:
                cells.append(f"<td>{html.escape(str(v))}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    return f'<div class="wide"><table class="index">{head}<tbody>{"".join(out)}</tbody></table></div>'


def write_index(path: "str | os.PathLike[str]", recordings: list[dict], means: list[dict], columns: list[tuple[str, str]], mean_columns: list[tuple[str, str]], title: str = "pdr evaluation") -> Path:
    """The index page of an evaluation (atomically): one row per recording (``recordings``, each with a ``page``
    to link from its ``recording`` cell) and the per-dataset means (``means``), both sortable by clicking a header.
    Plain HTML and a few lines of inline script: no Plotly."""
    body = (
        f"<h1>{html.escape(title)}</h1>"
        f"<p class=\"note\">{len(recordings)} recording(s). Click a header to sort; click a recording for its page. "
        "|dist err| is the distance error in percent of the distance walked.</p>"
        "<h2>Per recording</h2>" + _index_table(recordings, columns, "recording") + "<h2>Mean per dataset</h2>" + _index_table(means, mean_columns, None) + _SORT_JS
    )
    with atomic_output(path) as tmp:
        tmp.write_text(_page(html.escape(title), body, ""), encoding="utf-8")
    return Path(path)
