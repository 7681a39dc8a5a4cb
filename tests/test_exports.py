"""pdr-run --geojson --gpx --csv: the track in the formats other tools read, read back by independent parsers (json,
gpxpy, xml, numpy) and checked against the result file; the frame rule; the inverse of the importers' geodetic map."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from datetime import timezone

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from pdr_core.cli import run_cmd
from pdr_core.io.exports import CSV_COLUMNS, horizontal_distance_m, map_track_every, map_track_indices, track_frame
from pdr_core.io.importers._geo import enu_from_geodetic, geodetic_from_enu, haversine_m
from pdr_core.io.sequence import Reference, write_sequence
from pdr_core.sim import SimConfig, simulate_walk

LAT0, LON0, ALT0, UNIX0 = 49.4478, 11.0683, 310.0, 1_700_000_000.0
GPX_NS = "{http://www.topografix.com/GPX/1/1}"


def _strict_loads(text: str):
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"not JSON: {c}")))


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    """``geo.h5``: a walk with GPS fixes every 4 s, its geographic origin, a magnetic-north heading and an absolute
    clock (as a Sensor Logger export); ``room.h5``: a walk with motion capture and no geographic origin."""
    d = tmp_path_factory.mktemp("exports")
    seq, _ = simulate_walk(SimConfig(placement="texting", seed=3, duration_s=30.0, n_turns=2, n_stops=0))
    g = seq.gt
    k = np.arange(0, len(g.t_s), int(4.0 * seq.rate_hz))
    p = g.p_m[k].copy()
    seq.gt = Reference(g.t_s[k], p, None, np.ones(len(k), bool), kind="gps", accuracy_m=np.full(len(k), 3.0))
    seq.name = "geo"
    seq.attrs.update(gt_origin_lat_deg=LAT0, gt_origin_lon_deg=LON0, gt_origin_alt_m=ALT0, heading_reference="magnetic north", unix_time_offset_s=UNIX0)
    write_sequence(seq, d / "geo.h5")
    room, _ = simulate_walk(SimConfig(seed=4, duration_s=20.0, n_turns=1, n_stops=0))
    room.name = "room"
    write_sequence(room, d / "room.h5")
    return d


@pytest.fixture(scope="module")
def outputs(walks, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    res = CliRunner().invoke(run_cmd, [str(walks / "geo.h5"), str(walks / "room.h5"), "--no-model", "--out-dir", str(out), "--geojson", "--gpx", "--csv"])
    assert res.exit_code == 0, res.output
    return out, res


def _result(path):
    with h5py.File(path) as fh:
        return fh["est/t"][()], {k: fh[f"est/{k}"][()] for k in ("p_w", "v_w", "P_diag")}, json.loads(fh.attrs["init"])["method"], float(json.loads(fh.attrs["config"])["rate_hz"])


def test_geojson_is_rfc7946_in_longitude_latitude(outputs):
    out, _ = outputs
    t, est, method, rate = _result(out / "geo.h5")
    assert method == "waypoints"
    doc = _strict_loads((out / "geo.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 1
    feat = doc["features"][0]
    assert feat["type"] == "Feature" and feat["geometry"]["type"] == "LineString"
    coords = np.array(feat["geometry"]["coordinates"])
    idx = map_track_indices(len(t), map_track_every(rate))
    assert map_track_every(rate) == 20 and coords.shape == (len(idx), 2)  # 200 Hz -> 10 points a second, and the last
    lon, lat = coords[:, 0], coords[:, 1]
    assert np.all(np.abs(lon) <= 180) and np.all(np.abs(lat) <= 90)
    assert np.all(np.abs(lat - LAT0) < 0.01) and np.all(np.abs(lon - LON0) < 0.01)  # [longitude, latitude], near the origin
    # back to metres by the importers' own map: the result file's positions, to the 1e-8 degree of the file (1 mm)
    p = est["p_w"][idx]
    back = enu_from_geodetic(lat, lon, LAT0, LON0, ALT0 + p[:, 2], ALT0)
    np.testing.assert_allclose(back[:, :2], p[:, :2], atol=2e-3)
    props = feat["properties"]
    assert props["name"] == "geo" and props["georeferenced"] is True and props["north"] == "magnetic north"
    assert props["duration_s"] == pytest.approx(t[-1] - t[0]) and props["points"] == len(idx) and props["samples_per_point"] == 20
    assert props["distance_m"] == pytest.approx(horizontal_distance_m(p), rel=1e-9)
    assert props["distance_m"] == pytest.approx(float(np.sum(haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:]))), rel=5e-3)
    assert props["start_time"] == "2023-11-14T22:13:20.000Z"


def test_geojson_without_a_geographic_origin_is_in_local_metres_and_says_so(outputs):
    out, _ = outputs
    t, est, method, rate = _result(out / "room.h5")
    feat = _strict_loads((out / "room.geojson").read_text())["features"][0]
    idx = map_track_indices(len(t), map_track_every(rate))
    np.testing.assert_allclose(np.array(feat["geometry"]["coordinates"]), est["p_w"][idx, :2], atol=1e-4)
    props = feat["properties"]
    assert props["georeferenced"] is False and "local metres" in props["crs"] and "no geographic origin" in props["frame"]
    assert "start_time" not in props and props["distance_m"] == pytest.approx(horizontal_distance_m(est["p_w"][idx]))


def test_gpx_read_back_by_gpxpy(outputs):
    gpxpy = pytest.importorskip("gpxpy")
    out, _ = outputs
    t, est, _, rate = _result(out / "geo.h5")
    idx = map_track_indices(len(t), map_track_every(rate))
    text = (out / "geo.gpx").read_text()
    root = ET.fromstring(text)
    assert root.tag == f"{GPX_NS}gpx" and root.get("version") == "1.1"
    gpx = gpxpy.parse(text)
    assert len(gpx.tracks) == 1 and len(gpx.tracks[0].segments) == 1 and gpx.tracks[0].name == "geo"
    pts = gpx.tracks[0].segments[0].points
    assert len(pts) == len(idx)
    times = np.array([pt.time.astimezone(timezone.utc).timestamp() for pt in pts])
    np.testing.assert_allclose(times, UNIX0 + t[idx], atol=1e-3)
    lat, lon = np.array([pt.latitude for pt in pts]), np.array([pt.longitude for pt in pts])
    feat = _strict_loads((out / "geo.geojson").read_text())["features"][0]
    np.testing.assert_allclose(np.c_[lon, lat], np.array(feat["geometry"]["coordinates"]), atol=1e-8)
    back = enu_from_geodetic(lat, lon, LAT0, LON0, ALT0 + est["p_w"][idx, 2], ALT0)
    np.testing.assert_allclose(back[:, :2], est["p_w"][idx, :2], atol=2e-3)


def test_no_gpx_without_a_geographic_origin_and_one_notice(outputs):
    out, res = outputs
    assert not (out / "room.gpx").exists()
    notices = [ln for ln in res.stderr.splitlines() if "room.gpx" in ln]
    assert len(notices) == 1 and notices[0].startswith("pdr-run: notice: ") and "GPX needs a geographic origin" in notices[0], res.stderr


def test_csv_read_back_with_numpy_equals_the_result_file(outputs):
    out, _ = outputs
    for name in ("geo", "room"):
        t, est, _, _ = _result(out / f"{name}.h5")
        head = (out / f"{name}.csv").read_text().splitlines()[0]
        assert tuple(head.split(",")) == CSV_COLUMNS
        a = np.genfromtxt(out / f"{name}.csv", delimiter=",", names=True)
        assert len(a) == len(t)
        np.testing.assert_allclose(a["time_s"], t, atol=1e-9)
        for j, c in enumerate(("x_m", "y_m", "z_m")):
            np.testing.assert_allclose(a[c], est["p_w"][:, j], atol=1e-6)
            np.testing.assert_allclose(a[c.replace("_m", "_sigma_m")], np.sqrt(est["P_diag"][:, 6 + j]), atol=1e-6)
        v = est["v_w"]
        speed = np.hypot(v[:, 0], v[:, 1])
        np.testing.assert_allclose(a["speed_m_s"], speed, atol=1e-6)
        walking = speed >= 0.2
        assert np.all(np.isnan(a["heading_deg"][~walking])) and walking.mean() > 0.5
        hd = np.degrees(np.arctan2(v[walking, 0], v[walking, 1])) % 360
        assert np.all(np.abs((a["heading_deg"][walking] - hd + 180) % 360 - 180) < 1e-3)
        u = v[walking, :2] / speed[walking, None]
        P = est["P_diag"][walking]
        np.testing.assert_allclose(a["speed_sigma_m_s"][walking], np.sqrt(u[:, 0] ** 2 * P[:, 3] + u[:, 1] ** 2 * P[:, 4]), atol=1e-6)
        across = u[:, 1] ** 2 * P[:, 3] + u[:, 0] ** 2 * P[:, 4]
        np.testing.assert_allclose(a["heading_sigma_deg"][walking], np.degrees(np.sqrt(P[:, 2] + across / speed[walking] ** 2)), atol=1e-3)


def test_a_streamed_run_writes_the_same_tracks(walks, outputs, tmp_path, monkeypatch):
    """Pieces of 7 s (the map track's decimation runs across them) give the tracks of the whole-recording run."""
    import pdr_core.pipeline.stream as stream

    out, _ = outputs
    whole = stream.stream_run
    monkeypatch.setattr(stream, "STREAM_MIN_S", 5.0)
    streamed = []
    monkeypatch.setattr(stream, "stream_run", lambda *a, **k: streamed.append(a[0]) or whole(*a, **{**k, "piece_s": 7.0}))
    res = CliRunner().invoke(run_cmd, [str(walks / "geo.h5"), "--no-model", "--out-dir", str(tmp_path), "--geojson", "--gpx", "--csv", "-q"])
    assert res.exit_code == 0 and streamed == [walks / "geo.h5"], res.output
    a, b = (_strict_loads((d / "geo.geojson").read_text())["features"][0] for d in (out, tmp_path))
    np.testing.assert_allclose(np.array(b["geometry"]["coordinates"]), np.array(a["geometry"]["coordinates"]), atol=1e-8)
    assert b["properties"] == pytest.approx(a["properties"])
    np.testing.assert_allclose(np.genfromtxt(tmp_path / "geo.csv", delimiter=",", skip_header=1), np.genfromtxt(out / "geo.csv", delimiter=",", skip_header=1), atol=1e-6, equal_nan=True)
    assert (tmp_path / "geo.gpx").read_text().count("<trkpt") == (out / "geo.gpx").read_text().count("<trkpt")


def test_existing_track_files_are_kept_unless_force(walks, outputs):
    out, _ = outputs
    before = (out / "room.csv").read_text()
    (out / "room.h5").rename(out / "room.h5.kept")
    try:
        res = CliRunner().invoke(run_cmd, [str(walks / "room.h5"), "--no-model", "--out-dir", str(out), "--csv"])
        assert res.exit_code == 2 and res.stderr == f"pdr-run: error: {out / 'room.csv'}: exists (use --force to overwrite)\n"
        assert (out / "room.csv").read_text() == before
    finally:
        (out / "room.h5.kept").rename(out / "room.h5")


def test_gpx_without_gpxpy_is_one_line(walks, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "gpxpy", None)
    res = CliRunner().invoke(run_cmd, [str(walks / "geo.h5"), "--no-model", "--out-dir", str(tmp_path / "o"), "--gpx"])
    assert res.exit_code == 2 and res.stderr == "pdr-run: error: --gpx needs gpxpy (pip install 'pdr-iekf[export]')\n"
    assert not (tmp_path / "o").exists()


# --- the frame rule and the geodetic conversion --------------------------------------------------------------


def test_the_track_is_geographic_only_in_the_references_north_referenced_frame():
    geo = {"gt_origin_lat_deg": LAT0, "gt_origin_lon_deg": LON0, "heading_reference": "true north"}
    assert track_frame(geo, "waypoints").geographic and track_frame(geo, "waypoints").north == "true north"
    assert track_frame({"origin_lat_deg": LAT0, "origin_lon_deg": LON0, "heading_reference": "magnetic north"}, "waypoints").geographic  # surveyed landmarks
    assert track_frame(geo, "gt").geographic  # the reference's own orientation
    assert not track_frame(geo, "device").geographic  # started at the phone's origin, not the reference's
    assert not track_frame({**geo, "heading_reference": "arbitrary"}, "waypoints").geographic
    assert not track_frame({"heading_reference": "true north"}, "waypoints").geographic
    assert not track_frame({**geo, "gt_origin_lat_deg": float("nan")}, "waypoints").geographic
    assert track_frame(geo, "waypoints").h0_m is None and track_frame({**geo, "gt_origin_alt_m": ALT0}, "waypoints").h0_m == ALT0


@pytest.mark.parametrize("heights", [False, True])
def test_geodetic_from_enu_inverts_the_importers_map(heights):
    rng = np.random.default_rng(0)
    lat = LAT0 + rng.uniform(-0.05, 0.05, 500)  # up to 5.5 km from the origin
    lon = LON0 + rng.uniform(-0.05, 0.05, 500)
    h = rng.uniform(-50, 50, 500) + ALT0 if heights else None
    h0 = ALT0 if heights else 0.0
    p = enu_from_geodetic(lat, lon, LAT0, LON0, h, h0)
    la, lo = geodetic_from_enu(p[:, 0], p[:, 1], LAT0, LON0, p[:, 2] if heights else None, h0)
    assert np.max(np.abs(la - lat)) < 1e-10 and np.max(np.abs(lo - lon)) < 1e-10  # about 10 micrometres
    assert geodetic_from_enu(0.0, 0.0, LAT0, LON0) == pytest.approx((LAT0, LON0), abs=1e-12)


def test_map_track_indices():
    assert map_track_every(200.0) == 20 and map_track_every(100.0) == 10 and map_track_every(5.0) == 1
    assert list(map_track_indices(41, 20)) == [0, 20, 40] and list(map_track_indices(45, 20)) == [0, 20, 40, 44]
    assert list(map_track_indices(1, 20)) == [0] and len(map_track_indices(0, 20)) == 0
