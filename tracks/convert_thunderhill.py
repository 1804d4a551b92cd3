"""Build ``tracks/thunderhill_west.csv`` and ``tracks/thunderhill_west_segments.csv`` from the surveyed KML.

Run ``python -m tracks.convert_thunderhill [--kml FILE] [--out FILE.csv]`` (``--help`` lists every setting).

Source: Thunderhill Raceway Park, West circuit, from the Self Racing Cars 2016 data release as redistributed in
``teamsoulless/thunderhill`` (``track-kml/Elevation_TrackBounds-Data/myplaces.kml``). The KML holds the two
measured track edges (``InnerPerimeter``, ``OuterPerimeter``, closed loops, 1-21 m point spacing) and three
RTK GPS logs of a car (``Outside``, ``Center``, ``Inside``).

Centre line
-----------
1. Every LineString's lon/lat (WGS-84) is mapped to a local east/north tangent plane [m] about the mean of
   the edge points (via ECEF: exact to ~1e-7 at this size; a spherical equirectangular map would be 0.3 %
   off in scale).
2. Each edge gets a periodic smoothing spline (RMS residual ``edge_fit_rms_m``), sampled every
   ``edge_sample_m`` as a dense polyline.
3. A first centre line is the midpoints between points of one edge and their nearest points on the other.
   Then, ``iterations`` times: resample uniformly (``ds_m``); at each sample measure the nearest distances
   ``d_left, d_right`` to the edges on either side (side = sign of the cross product of the direction of
   travel with the vector to the edge point); move the sample to the midpoint ``c + n (d_left - d_right) / 2``;
   smooth with a periodic discrete smoothing spline (Whittaker-Henderson, third differences, which leaves
   circular arcs alone) that removes wavelengths shorter than ``smoothing_length_m``.
4. The direction of travel is the order of the ``Center`` trace; ``s = 0`` is where the centre line passes
   between the first points of the two edge traces (both start on the main straight, side by side).
5. Half-widths ``w_left, w_right`` are the final nearest distances to the two edges.

Segments
--------
``tracks/thunderhill_west_segments.csv`` comes from the curvature rule of :mod:`jaxrace.segments` (the
paper's nine evaluation corners, 20 s from each), applied to the written centre line.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from scipy import interpolate, sparse, spatial
from scipy.sparse import linalg as sparse_linalg

from jaxrace import cli, trackio
from jaxrace import segments as segments_lib
from jaxrace import track as track_lib

DEFAULT_KML = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "thunderhill_west" / "myplaces.kml"
).resolve()
DEFAULT_OUT = Path(__file__).resolve().parent / "thunderhill_west.csv"
EDGE_NAMES = ("InnerPerimeter", "OuterPerimeter")
TRAVEL_TRACE = "Center"

# WGS-84 ellipsoid.
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563


@dataclasses.dataclass(frozen=True)
class CenterlineConfig:
    """How the centre line and widths are made from the two measured edges."""

    edge_fit_rms_m: float = dataclasses.field(
        default=0.1, metadata={"help": "RMS residual of the periodic smoothing spline through each edge [m]"}
    )
    edge_sample_m: float = dataclasses.field(
        default=0.1, metadata={"help": "spacing of the dense edge polylines used for distances [m]"}
    )
    smoothing_length_m: float = dataclasses.field(
        default=25.0,
        metadata={"help": "centre-line wiggles shorter than this wavelength are smoothed out [m]"},
    )
    ds_m: float = dataclasses.field(default=1.0, metadata={"help": "spacing of the written centre line [m]"})
    iterations: int = dataclasses.field(default=6, metadata={"help": "re-centring iterations"})


# --------------------------------------------------------------------------------------------------------
# KML and projection
# --------------------------------------------------------------------------------------------------------


def parse_kml(path) -> dict[str, np.ndarray]:
    """Every named ``Placemark`` with a ``LineString``: name -> (m, 2) array of ``[lon, lat]`` [deg]."""
    out = {}
    for elem in ET.parse(path).getroot().iter():
        if not elem.tag.endswith("Placemark"):
            continue
        name = next((c.text for c in elem if c.tag.endswith("name")), None)
        coords = next((c for c in elem.iter() if c.tag.endswith("coordinates")), None)
        if name is None or coords is None or not coords.text:
            continue
        lonlat = [[float(v) for v in tok.split(",")[:2]] for tok in coords.text.split()]
        out[name.strip()] = np.asarray(lonlat, np.float64)
    return out


def _ecef(lon_deg, lat_deg):
    lon, lat = np.radians(lon_deg), np.radians(lat_deg)
    e2 = WGS84_F * (2.0 - WGS84_F)
    n = WGS84_A / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
    return np.stack(
        [n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon), n * (1.0 - e2) * np.sin(lat)], axis=-1
    )


def lonlat_to_local(lonlat, lon0: float, lat0: float) -> np.ndarray:
    """WGS-84 lon/lat [deg] (m, 2) at zero height -> east/north [m] (m, 2) in the tangent plane at (lon0, lat0)."""
    d = _ecef(lonlat[:, 0], lonlat[:, 1]) - _ecef(np.array(lon0), np.array(lat0))
    lon, lat = math.radians(lon0), math.radians(lat0)
    east = np.array([-math.sin(lon), math.cos(lon), 0.0])
    north = np.array([-math.sin(lat) * math.cos(lon), -math.sin(lat) * math.sin(lon), math.cos(lat)])
    return np.stack([d @ east, d @ north], axis=-1)


# --------------------------------------------------------------------------------------------------------
# Closed-polyline helpers (all arrays (m, 2) [m], first point not repeated)
# --------------------------------------------------------------------------------------------------------


def _closed_arc(p):
    q = np.vstack([p, p[:1]])
    return q, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(q, axis=0).T))])


def dense_edge(p, rms_m: float, spacing_m: float) -> np.ndarray:
    """A measured closed edge through a periodic smoothing spline, sampled every ``spacing_m``."""
    q, chord = _closed_arc(p)
    tck, _ = interpolate.splprep(q.T, u=chord, s=rms_m**2 * len(q), per=1, k=3)
    t = np.linspace(0.0, chord[-1], int(chord[-1] / spacing_m) + 1)[:-1]
    return np.stack(interpolate.splev(t, tck), axis=-1)


def resample_loop(p, ds_m: float) -> np.ndarray:
    """Linear resampling of a closed polyline to ``round(L / ds_m)`` points uniform in arc length."""
    q, arc = _closed_arc(p)
    n = max(int(round(arc[-1] / ds_m)), 3)
    s = np.arange(n) * (arc[-1] / n)
    return np.stack([np.interp(s, arc, q[:, 0]), np.interp(s, arc, q[:, 1])], axis=-1)


def smooth_loop(p, ds_m: float, wavelength_m: float) -> np.ndarray:
    """Periodic Whittaker-Henderson smoother: ``argmin_c |c - p|^2 + lam |D^3 c|^2`` on uniform samples.

    The third-difference operator has gain ``(2 sin(w / 2))^6`` at angular frequency w [rad/sample], so
    ``lam = (wavelength / (2 pi ds))^6`` puts the half-power cut-off at ``wavelength_m``.
    """
    n = len(p)
    eye = sparse.identity(n, format="csr")
    shift = sparse.csr_matrix((np.ones(n), (np.arange(n), (np.arange(n) + 1) % n)), shape=(n, n))
    d3 = (shift - eye) @ (shift - eye) @ (shift - eye)
    lam = (wavelength_m / (2.0 * math.pi * ds_m)) ** 6
    a = (eye + lam * (d3.T @ d3)).tocsc()
    solve = sparse_linalg.factorized(a)
    return np.stack([solve(p[:, 0]), solve(p[:, 1])], axis=-1)


def loop_heading(p) -> np.ndarray:
    """Heading [rad] (m,) of a closed polyline from a periodic interpolating cubic spline."""
    q, chord = _closed_arc(p)
    dx = interpolate.CubicSpline(chord, q[:, 0], bc_type="periodic")(chord[:-1], 1)
    dy = interpolate.CubicSpline(chord, q[:, 1], bc_type="periodic")(chord[:-1], 1)
    return np.arctan2(dy, dx)


# --------------------------------------------------------------------------------------------------------
# Centre line
# --------------------------------------------------------------------------------------------------------


def edge_distances(c, edges, trees):
    """Nearest distances [m] from centre points c (n, 2) to the edge on each side: ``(w_left, w_right, left)``.

    ``left`` is the index (0 or 1) of the edge found on the left, per sample (side = sign of
    ``cross(t, e - c)`` with t the direction of travel, e the nearest edge point).
    """
    psi = loop_heading(c)
    t = np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    dist, side = [], []
    for edge, tree in zip(edges, trees, strict=True):
        d, i = tree.query(c)
        dist.append(d)
        side.append(np.sign(t[:, 0] * (edge[i, 1] - c[:, 1]) - t[:, 1] * (edge[i, 0] - c[:, 0])))
    left = np.where(side[0] > 0, 0, 1)
    if np.any(side[0] == side[1]):
        k = int(np.argmax(side[0] == side[1]))
        raise ValueError(f"both edges lie on the same side of the centre line near {c[k].round(1)} m")
    w_left = np.where(left == 0, dist[0], dist[1])
    w_right = np.where(left == 0, dist[1], dist[0])
    return w_left, w_right, left


def build_centerline(edge_a, edge_b, travel, start, cfg: CenterlineConfig):
    """Centre line midway between two closed edges, oriented and started as described in the module docstring.

    Args:
      edge_a, edge_b: measured edges [m], (m_a, 2), (m_b, 2), closed loops in any direction.
      travel: (k, 2) a driven trace [m] whose order is the direction of travel.
      start: (2,) a point [m] on the start/finish line.
    Returns:
      ``(c, w_left, w_right, info)``: c (n, 2) [m] uniform with spacing ~``ds_m``, s = 0 at the start; the
      half-widths (n,) [m]; ``info`` a dict of diagnostics.
    """
    edges = [dense_edge(e, cfg.edge_fit_rms_m, cfg.edge_sample_m) for e in (edge_a, edge_b)]
    trees = [spatial.cKDTree(e) for e in edges]
    stride = max(int(round(cfg.ds_m / cfg.edge_sample_m)), 1)
    _, j = trees[1].query(edges[0][::stride])
    c = resample_loop(0.5 * (edges[0][::stride] + edges[1][j]), cfg.ds_m)

    # Direction of travel: sample indices along the driven trace must mostly increase.
    _, k = spatial.cKDTree(c).query(travel)
    dk = np.diff(k)
    dk = (dk + len(c) // 2) % len(c) - len(c) // 2
    forward = np.mean(dk[dk != 0] > 0)
    if forward < 0.5:
        c, forward = c[::-1].copy(), 1.0 - forward

    for _ in range(cfg.iterations):
        w_left, w_right, _ = edge_distances(c, edges, trees)
        psi = loop_heading(c)
        normal = np.stack([-np.sin(psi), np.cos(psi)], axis=-1)
        mid = c + normal * (0.5 * (w_left - w_right))[:, None]
        mid = resample_loop(mid, cfg.ds_m)
        c = resample_loop(smooth_loop(mid, cfg.ds_m, cfg.smoothing_length_m), cfg.ds_m)

    i0 = int(np.argmin(np.hypot(*(c - start).T)))
    c = np.roll(c, -i0, axis=0)
    w_left, w_right, left = edge_distances(c, edges, trees)
    off = w_left - w_right
    info = {
        "travel_forward_fraction": float(forward),
        "left_edge": EDGE_NAMES[int(np.round(np.mean(left)))],
        "left_edge_fraction": float(max(np.mean(left == 0), np.mean(left == 1))),
        "off_centre_max_m": float(np.max(np.abs(off)) / 2),
        "off_centre_rms_m": float(np.sqrt(np.mean(off**2)) / 2),
        "start_offset_m": float(np.hypot(*(c[0] - start))),
    }
    return c, w_left, w_right, info


# --------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------


def convert(kml: Path, out: Path, cfg: CenterlineConfig, rule: segments_lib.SegmentRule) -> dict:
    """Read the KML, write ``out`` and ``<out stem>_segments.csv``; return statistics."""
    lines = parse_kml(kml)
    missing = [n for n in (*EDGE_NAMES, TRAVEL_TRACE) if n not in lines]
    if missing:
        raise SystemExit(f"{kml}: no LineString placemark(s) {missing}; found {sorted(lines)}")
    edge_lonlat = np.vstack([lines[n] for n in EDGE_NAMES])
    lon0, lat0 = (float(v) for v in edge_lonlat.mean(axis=0))
    local = {name: lonlat_to_local(v, lon0, lat0) for name, v in lines.items()}
    edge_a, edge_b = (local[n] for n in EDGE_NAMES)
    start = 0.5 * (edge_a[0] + edge_b[0])
    c, w_left, w_right, info = build_centerline(edge_a, edge_b, local[TRAVEL_TRACE], start, cfg)

    trk = track_lib.from_centerline(c[:, 0], c[:, 1], w_right, w_left, closed=True, ds=cfg.ds_m)
    trackio.check_curvature(trk, path=out)
    trackio.write_points(out, c[:, 0], c[:, 1], w_right, w_left)
    trk = trackio.load_csv(out, name=out.stem)  # what users will get, validated
    segments = segments_lib.find_segments(trk, rule)
    seg_path = out.with_name(f"{out.stem}_segments.csv")
    comment = segments_lib.file_comment(out.stem, rule, "python -m tracks.convert_thunderhill")
    trackio.save_segments(segments, seg_path, comment)
    t = trk.to_numpy()
    width = t.w_left + t.w_right
    fold = np.abs(t.kappa) * np.where(t.kappa > 0, t.w_left, t.w_right)
    return {
        "origin_lon_lat_deg": (lon0, lat0),
        **info,
        "length_m": float(t.length),
        "n": t.n,
        "width_min_median_max_m": (float(width.min()), float(np.median(width)), float(width.max())),
        "kappa_abs_max": float(np.abs(t.kappa).max()),
        "fold_max": float(fold.max()),
        "segments": segments,
        "files": (out, seg_path),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m tracks.convert_thunderhill", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "--kml", type=Path, default=DEFAULT_KML, help="the surveyed KML (default: %(default)s)"
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="centre-line CSV to write (default: %(default)s)"
    )
    cli.add_dataclass_flags(parser, CenterlineConfig)
    cli.add_dataclass_flags(parser, segments_lib.SegmentRule)
    args = parser.parse_args(argv)
    stats = convert(
        args.kml.resolve(),
        args.out,
        CenterlineConfig(**cli.flag_values(CenterlineConfig, args)),
        segments_lib.SegmentRule(**cli.flag_values(segments_lib.SegmentRule, args)),
    )
    for key, value in stats.items():
        if key != "segments":
            print(f"{key}: {value}")
    for g in stats["segments"]:
        print(
            f"segment {g.id}: start_s {g.start_s:7.1f} m  entry {g.entry_s:7.1f} m  apex {g.corner_s:7.1f} m  {g.corner}"
        )


if __name__ == "__main__":
    main()
