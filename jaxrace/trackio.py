"""Track files: read, validate and write the TUMFTM centre-line CSV format, and the segment lists.

The format (``TUMFTM/racetrack-database``), one point per line, comment lines start with ``#``::

    # x_m,y_m,w_tr_right_m,w_tr_left_m
    -0.320123,1.087714,5.739,5.932
    ...

``x_m, y_m`` is the centre line [m]; for a closed track the first point is **not** repeated at the end (a
repeated one is tolerated and dropped). ``w_tr_right_m, w_tr_left_m`` are the distances from the centre line to
the right and left track edges [m] with respect to the direction of travel, which is the order of the points.

Every problem found in a file raises :class:`TrackFileError` naming the file, the line (1-based, as an editor
shows it) and what is wrong. Checks, in order: the header (if any) names the four columns in this order, each
row has four finite numbers, there are at least :data:`MIN_POINTS` points, widths are positive, consecutive
points differ, a closed loop's closing gap is not much longer than its other steps, the centre line does not
cross itself (segment-segment test on the points as given), and after resampling no curvature is so tight that
the inner edge folds over: ``|kappa| * w_inner < 1`` with ``w_inner = w_left`` in left bends (``kappa > 0``)
and ``w_right`` in right bends.

Named tracks (``load("thunderhill_west")``) are read from the installed ``tracks`` package directory, never
from the raw data the converters read.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from jaxrace import track as track_lib

HEADER = "# x_m,y_m,w_tr_right_m,w_tr_left_m"
COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")
MIN_POINTS = 10
"""Fewest centre-line points a file may have."""
CLOSING_GAP_FACTOR = 10.0
"""A closed loop's closing step (last point to first) may be at most this many median steps long."""
SEGMENT_COLUMNS = ("id", "start_s", "entry_s", "corner_s", "corner")


class TrackFileError(ValueError):
    """A track or segment file that cannot be used; the message names the file, the line and the problem."""


@dataclasses.dataclass(frozen=True)
class Segment:
    """One evaluation segment of a track (a row of ``tracks/<name>_segments.csv``).

    Attributes:
      id: segment number, 1-based, in driving order from the start/finish line.
      start_s: arc length where both cars start [m], in [0, length).
      entry_s: arc length where the segment's corner begins [m].
      corner_s: arc length of the corner's apex (peak |kappa|) [m].
      corner: a short description, e.g. ``"left R=19m 117deg"``.
    """

    id: int
    start_s: float
    entry_s: float
    corner_s: float
    corner: str


# --------------------------------------------------------------------------------------------------------
# Reading and validating
# --------------------------------------------------------------------------------------------------------


def _error(path, problem: str, line: int | None = None) -> TrackFileError:
    where = f"{path}, line {line}" if line is not None else f"{path}"
    return TrackFileError(f"{where}: {problem}")


def read_points(path, closed: bool = True):
    """Parse and validate the rows of a centre-line CSV (no resampling).

    Args:
      path: the CSV file.
      closed: whether the points form a loop (enables the closing-gap check and the closing segment in the
        self-intersection test).
    Returns:
      ``(points, lines)``: ``points`` (m, 4) float64 ``[x, y, w_right, w_left]`` [m], ``lines`` (m,) int, the
      1-based line number of each point in the file.
    Raises:
      TrackFileError: on any of the problems listed in the module docstring except curvature.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise TrackFileError(f"{path}: cannot read track file ({e.strerror or e})") from e
    rows, lines = [], []
    header_seen = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            names = [c.strip() for c in line.lstrip("#").split(",")]
            if not header_seen and not rows and len(names) > 1:
                header_seen = True
                if tuple(names) != COLUMNS:
                    raise _error(
                        path, f"header names columns {names}, expected {list(COLUMNS)} in this order", lineno
                    )
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != len(COLUMNS):
            what = "missing" if len(fields) < len(COLUMNS) else "extra"
            raise _error(
                path,
                f"{len(fields)} columns ({what} column), expected {len(COLUMNS)}: {', '.join(COLUMNS)}",
                lineno,
            )
        values = []
        for name, field in zip(COLUMNS, fields, strict=True):
            try:
                v = float(field)
            except ValueError:
                raise _error(path, f"column {name} is {field!r}, not a number", lineno) from None
            if not math.isfinite(v):
                raise _error(path, f"column {name} is {field!r}, expected a finite number", lineno)
            values.append(v)
        if values[2] <= 0.0 or values[3] <= 0.0:
            name, v = (COLUMNS[2], values[2]) if values[2] <= 0.0 else (COLUMNS[3], values[3])
            raise _error(path, f"width {name} = {v:g} m, widths must be positive", lineno)
        rows.append(values)
        lines.append(lineno)
    pts = np.asarray(rows, np.float64).reshape(-1, 4)
    lines = np.asarray(lines, np.int64)
    if closed and len(pts) > 1 and np.hypot(*(pts[-1, :2] - pts[0, :2])) == 0.0:
        pts, lines = pts[:-1], lines[:-1]  # the first point repeated at the end: tolerated, dropped
    if len(pts) < MIN_POINTS:
        raise _error(path, f"{len(pts)} centre-line points, at least {MIN_POINTS} are needed")
    step = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    dup = np.flatnonzero(step == 0.0)
    if dup.size:
        i = dup[0]
        raise _error(
            path,
            f"the point repeats the one on line {lines[i]} (consecutive points must differ)",
            lines[i + 1],
        )
    if closed:
        gap = float(np.hypot(*(pts[-1, :2] - pts[0, :2])))
        median = float(np.median(step))
        if gap > CLOSING_GAP_FACTOR * median:
            raise _error(
                path,
                f"closing the loop from this last point to the first (line {lines[0]}) spans {gap:.1f} m, "
                f"{gap / median:.0f} times the median step of {median:.2f} m; is the track open (closed=False)?",
                lines[-1],
            )
    crossing = find_self_intersection(pts[:, 0], pts[:, 1], closed)
    if crossing is not None:
        i, j = crossing
        m = len(pts)
        xy = _segment_intersection_point(pts[:, :2], i, j)
        raise _error(
            path,
            f"the centre line crosses itself: the segment from this line to line {lines[(i + 1) % m]} crosses "
            f"the segment from line {lines[j]} to line {lines[(j + 1) % m]} near "
            f"(x, y) = ({xy[0]:.2f}, {xy[1]:.2f}) m",
            lines[i],
        )
    return pts, lines


def find_self_intersection(x, y, closed: bool = True):
    """First pair of non-adjacent polyline segments that intersect (or touch), or None.

    Segment ``i`` joins points ``i`` and ``i + 1`` (and, when ``closed``, the last point to the first). Two
    segments can only meet if their midpoints are at most the longest segment length apart, so candidate
    pairs come from a k-d tree (``query_pairs``); each is then tested with the orientation predicate
    ``o(a, b, c) = cross(b - a, c - a)``: they meet iff ``o1 * o2 <= 0`` and ``o3 * o4 <= 0`` and their
    bounding boxes overlap (the last makes collinear segments exact). Vectorised NumPy; a few ms for
    m = 3000 (the brute-force O(m^2) test gives the same answer, see the tests).

    Args:
      x, y: points [m], shape (m,).
    Returns:
      ``(i, j)`` with ``i < j``, the lowest-indexed pair of intersecting segments, or None.
    """
    from scipy import spatial

    p = np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)], axis=-1)
    q = np.roll(p, -1, axis=0) if closed else p[1:]
    p = p if closed else p[:-1]
    nseg = len(p)
    reach = float(np.max(np.hypot(*(q - p).T))) * (1.0 + 1e-9) + 1e-12
    pairs = spatial.cKDTree(0.5 * (p + q)).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = np.sort(pairs, axis=1).T
    # Adjacent segments share a point: skip (i, i + 1) and, on a loop, the closing pair (0, nseg - 1).
    keep = j > i + 1
    if closed:
        keep &= ~((i == 0) & (j == nseg - 1))
    i, j = i[keep], j[keep]
    hit = segments_intersect(p[i], q[i], p[j], q[j])
    if not np.any(hit):
        return None
    i, j = i[hit], j[hit]
    k = np.lexsort((j, i))[0]
    return int(i[k]), int(j[k])


def segments_intersect(a, b, c, d):
    """Whether segments ``a-b`` and ``c-d`` intersect or touch; each argument (..., 2), result (...)."""
    lo1, hi1, lo2, hi2 = np.minimum(a, b), np.maximum(a, b), np.minimum(c, d), np.maximum(c, d)
    boxes = np.all((lo1 <= hi2) & (lo2 <= hi1), axis=-1)
    o1, o2 = _cross(b - a, c - a), _cross(b - a, d - a)
    o3, o4 = _cross(d - c, a - c), _cross(d - c, b - c)
    return boxes & (o1 * o2 <= 0.0) & (o3 * o4 <= 0.0)


def _cross(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _segment_intersection_point(p, i, j):
    """Approximate crossing point of segments i and j of the (closed) polyline ``p`` (m, 2)."""
    m = len(p)
    a, b, c, d = p[i], p[(i + 1) % m], p[j], p[(j + 1) % m]
    denom = _cross(b - a, d - c)
    if abs(denom) < 1e-12:
        return 0.5 * (a + b)
    t = _cross(c - a, d - c) / denom
    return a + np.clip(t, 0.0, 1.0) * (b - a)


def check_curvature(track, lines=None, chord=None, path="track"):
    """Raise if the inner edge folds over anywhere: ``|kappa| * w_inner >= 1`` (the Frenet map (6) is then not
    one-to-one across the track).

    Args:
      track: a resampled :class:`jaxrace.track.Track`.
      lines, chord: (m,) the file line and chord-length position [m] of each input point, to name the line
        nearest the offending sample; optional.
      path: the file, for the message.
    """
    t = track.to_numpy()
    w_inner = np.where(t.kappa > 0.0, t.w_left, t.w_right)
    fold = np.abs(t.kappa) * w_inner
    bad = np.flatnonzero(fold >= 1.0)
    if bad.size == 0:
        return
    k = bad[np.argmax(fold[bad])]
    s = float(t.s[k])
    side = "left" if t.kappa[k] > 0 else "right"
    line = None
    if lines is not None and chord is not None:
        line = int(lines[np.argmin(np.abs(chord * (float(t.length) / chord[-1]) - s))])
    raise _error(
        path,
        f"curvature too tight for the width at s = {s:.1f} m ({bad.size} samples affected): kappa = "
        f"{t.kappa[k]:.4f} 1/m (radius {1.0 / abs(t.kappa[k]):.2f} m) with the inner ({side}) half-width "
        f"{w_inner[k]:.2f} m gives |kappa| * w = {fold[k]:.2f}, must be < 1 (smooth the centre line or narrow "
        "the track)",
        line,
    )


def load_csv(path, closed: bool = True, ds: float = 1.0, name: str | None = None):
    """Read a TUMFTM centre-line CSV into a :class:`jaxrace.track.Track`, validated and resampled.

    Args:
      path: the CSV file.
      closed: whether the centre line is a loop.
      ds: target sample spacing [m] (see :func:`jaxrace.track.from_centerline`).
      name: the track's label; default the file's stem.
    Returns:
      A Track with samples about ``ds`` apart.
    Raises:
      TrackFileError: naming the file, the line and the problem.
    """
    path = Path(path)
    pts, lines = read_points(path, closed)
    trk = track_lib.from_centerline(
        pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3], closed=closed, ds=ds, name=name or path.stem
    )
    step = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    chord = np.concatenate([[0.0], np.cumsum(step)])
    if closed:
        chord = np.append(chord, chord[-1] + np.hypot(*(pts[0, :2] - pts[-1, :2])))
        lines = np.append(lines, lines[0])
    check_curvature(trk, lines, chord, path)
    return trk


# --------------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------------


def atomic_write_text(path, text: str):
    """Write ``text`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="\n") as f:
            f.write(text)
        # mkstemp makes the file private (0600); give it the mode an ordinary new file would get.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_points(path, x, y, w_right, w_left, xy_decimals: int = 6, width_decimals: int = 4):
    """Write centre-line points (each (m,) [m]) as a TUMFTM CSV, atomically.

    Six decimals in position (1 um, as in the TUMFTM files) keep the curvature of a 1 m-spaced file clean: an
    interpolating spline turns rounding noise ``e`` in positions into curvature noise of several ``e / ds^2``
    (4e-4 1/m with 0.1 mm rounding). A float32 Track ~1 km from the origin only holds positions to ~1e-4 m;
    write under ``jax.enable_x64(True)`` (or with :func:`write_points` from float64 arrays) for exact files.
    """
    fmt = f"{{:.{xy_decimals}f}},{{:.{xy_decimals}f}},{{:.{width_decimals}f}},{{:.{width_decimals}f}}\n"
    body = "".join(fmt.format(*row) for row in zip(x, y, w_right, w_left, strict=True))
    atomic_write_text(path, HEADER + "\n" + body)


def save_csv(track, path, xy_decimals: int = 6, width_decimals: int = 4):
    """Write a Track's samples as a TUMFTM CSV (closed: first sample not repeated), atomically."""
    t = track.to_numpy()
    write_points(path, t.x, t.y, t.w_right, t.w_left, xy_decimals, width_decimals)


# --------------------------------------------------------------------------------------------------------
# Named tracks and segments
# --------------------------------------------------------------------------------------------------------


def tracks_dir() -> Path:
    """The installed ``tracks`` package directory, where the shipped track files live."""
    spec = importlib.util.find_spec("tracks")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the 'tracks' package (shipped track files) is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def available() -> list[str]:
    """Names of the shipped tracks (``tracks/<name>.csv``, segment files excluded), sorted."""
    return sorted(p.stem for p in tracks_dir().glob("*.csv") if not p.stem.endswith("_segments"))


def _is_path(name_or_path) -> bool:
    s = str(name_or_path)
    return isinstance(name_or_path, os.PathLike) or os.sep in s or "/" in s or s.endswith(".csv")


def load(name_or_path, ds: float = 1.0, closed: bool = True):
    """A shipped track by name (``"thunderhill_west"`` -> ``tracks/thunderhill_west.csv``) or a CSV by path.

    Raises:
      TrackFileError: for an unknown name (the message lists the available ones) or a bad file.
    """
    if _is_path(name_or_path):
        return load_csv(name_or_path, closed=closed, ds=ds)
    path = tracks_dir() / f"{name_or_path}.csv"
    if not path.is_file():
        raise TrackFileError(
            f"unknown track {name_or_path!r}; available: {', '.join(available())} (or pass a path to a CSV)"
        )
    return load_csv(path, closed=closed, ds=ds, name=str(name_or_path))


def load_segments(name_or_path) -> list[Segment]:
    """Evaluation segments of a track: ``tracks/<name>_segments.csv`` for a name, else the given CSV.

    Columns ``id, start_s, entry_s, corner_s, corner`` (``entry_s`` optional, default ``corner_s``); lines
    starting with ``#`` are comments.

    Returns:
      The segments in file order.
    Raises:
      TrackFileError: for a missing file, a missing column or a bad value (naming the file and line).
    """
    if _is_path(name_or_path):
        path = Path(name_or_path)
    else:
        path = tracks_dir() / f"{name_or_path}_segments.csv"
        if not path.is_file():
            have = [p.stem[: -len("_segments")] for p in sorted(tracks_dir().glob("*_segments.csv"))]
            raise TrackFileError(f"no segment file for track {name_or_path!r}; tracks with segments: {have}")
    try:
        text = path.read_text()
    except OSError as e:
        raise TrackFileError(f"{path}: cannot read segment file ({e.strerror or e})") from e
    numbered = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1) if ln.strip() and ln[0] != "#"]
    if not numbered:
        raise _error(path, "empty segment file")
    reader = csv.DictReader([ln for _, ln in numbered], skipinitialspace=True)
    required = [c for c in SEGMENT_COLUMNS if c != "entry_s"]
    missing = [c for c in required if c not in (reader.fieldnames or [])]
    if missing:
        raise _error(
            path, f"header lacks column(s) {missing}, expected {list(SEGMENT_COLUMNS)}", numbered[0][0]
        )
    out = []
    for (lineno, _), row in zip(numbered[1:], reader, strict=True):
        try:
            corner_s = float(row["corner_s"])
            entry = row.get("entry_s")
            seg = Segment(
                id=int(row["id"]),
                start_s=float(row["start_s"]),
                entry_s=float(entry) if entry not in (None, "") else corner_s,
                corner_s=corner_s,
                corner=(row["corner"] or "").strip(),
            )
        except (TypeError, ValueError) as e:
            raise _error(path, f"bad segment row {dict(row)} ({e})", lineno) from e
        if not all(math.isfinite(v) for v in (seg.start_s, seg.entry_s, seg.corner_s)):
            raise _error(path, "arc lengths must be finite numbers", lineno)
        out.append(seg)
    return out


def save_segments(segments, path, comment: str = ""):
    """Write segments (a sequence of :class:`Segment`) as CSV, atomically; ``comment`` lines go on top."""
    head = "".join(f"# {ln}\n" for ln in comment.splitlines())
    body = "".join(f"{g.id},{g.start_s:.1f},{g.entry_s:.1f},{g.corner_s:.1f},{g.corner}\n" for g in segments)
    atomic_write_text(path, head + ",".join(SEGMENT_COLUMNS) + "\n" + body)


def segment_file(name_or_path) -> Path:
    """Where the segment file of a track lives: ``tracks/<name>_segments.csv`` for a shipped name,
    ``<stem>_segments.csv`` beside a track CSV given by path (it need not exist)."""
    if _is_path(name_or_path):
        p = Path(name_or_path)
        return p.with_name(f"{p.stem}_segments.csv")
    return tracks_dir() / f"{name_or_path}_segments.csv"


def segments_for(name_or_path, track=None) -> tuple[list[Segment], str]:
    """The evaluation segments of a track (a shipped name or a TUMFTM CSV path) and where they came from.

    The track's segment file (:func:`segment_file`) when it exists; otherwise the curvature rule of
    :mod:`jaxrace.segments` with its defaults, applied to the track now (up to 9 segments).

    Args:
      name_or_path: as for :func:`load`.
      track: the loaded track, if the caller has it (else it is loaded).
    Returns:
      ``(segments, source)``: ``source`` is the file's path or ``"rule"``.
    Raises:
      TrackFileError: a bad track or segment file, or a circuit where the rule finds no corner.
    """
    path = segment_file(name_or_path)
    if path.is_file():
        return load_segments(path), str(path)
    from jaxrace import segments as segments_lib

    trk = track if track is not None else load(name_or_path)
    try:
        return segments_lib.find_segments(trk, strict=False), "rule"
    except ValueError as e:
        raise TrackFileError(str(e)) from None
