"""Track files: every malformed-file case names file, line and problem; round trips; the shipped tracks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from jaxrace import track as track_lib
from jaxrace import trackio

HELD_OUT = ("monza", "budapest", "brands_hatch")


def circle_rows(radius=50.0, m=40, w_right=5.0, w_left=5.0):
    """Rows ``[x, y, w_right, w_left]`` of a counter-clockwise circle (a valid closed track)."""
    th = np.arange(m) * 2.0 * math.pi / m
    return [[radius * math.cos(a), radius * math.sin(a), w_right, w_left] for a in th]


def write(tmp_path, rows, name="track.csv", header=trackio.HEADER):
    """Write rows (lists of values or raw strings) to a CSV; returns the path. Line 1 is the header."""
    lines = [header] if header is not None else []
    for r in rows:
        lines.append(r if isinstance(r, str) else ",".join(f"{v:.6f}" for v in r))
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def raises_naming(path, line, *words):
    """Load ``path`` and check the TrackFileError names the file, the line (if given) and the problem."""
    with pytest.raises(trackio.TrackFileError) as info:
        trackio.load_csv(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    if line is not None:
        assert f"line {line}:" in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def with_row(rows, i, value):
    rows = list(rows)
    rows[i] = value
    return rows


# Data row i is on line i + 2 (line 1 is the header).
@pytest.mark.parametrize(
    "row, words",
    [
        ("1.0,2.0,5.0", ["3 columns", "missing column"]),
        ("1.0,2.0,5.0,5.0,7.0", ["5 columns", "extra column"]),
        ("1.0,abc,5.0,5.0", ["y_m", "'abc'", "not a number"]),
        ("1.0,2.0,nan,5.0", ["w_tr_right_m", "'nan'", "finite"]),
        ("1.0,inf,5.0,5.0", ["y_m", "'inf'", "finite"]),
        ("50.0,0.0,0.0,5.0", ["w_tr_right_m = 0 m", "positive"]),
        ("50.0,0.0,5.0,-1.5", ["w_tr_left_m = -1.5 m", "positive"]),
    ],
)
def test_bad_row_names_file_line_and_problem(tmp_path, row, words):
    path = write(tmp_path, with_row(circle_rows(), 7, row))
    raises_naming(path, 9, *words)


def test_line_numbers_count_comments_and_blank_lines(tmp_path):
    rows = circle_rows()
    rows = rows[:3] + ["# a comment", ""] + with_row(rows[3:], 2, "1.0,2.0,x,5.0")
    path = write(tmp_path, rows)
    raises_naming(path, 9, "w_tr_right_m", "not a number")  # header, 3 rows, comment, blank, 3rd row


def test_header_with_other_columns_is_rejected(tmp_path):
    path = write(tmp_path, circle_rows(), header="# x_m,y_m,w_tr_left_m,w_tr_right_m")
    raises_naming(path, 1, "header", "w_tr_left_m")


def test_too_few_points(tmp_path):
    path = write(tmp_path, circle_rows(m=9))
    raises_naming(path, None, "9 centre-line points", "at least 10")


def test_repeated_point(tmp_path):
    rows = circle_rows()
    path = write(tmp_path, rows[:5] + [rows[4]] + rows[5:])
    raises_naming(path, 7, "repeats the one on line 6")


def test_repeated_first_point_at_the_end_is_tolerated(tmp_path):
    rows = circle_rows()
    a = trackio.load_csv(write(tmp_path, rows, "a.csv"))
    b = trackio.load_csv(write(tmp_path, rows + [rows[0]], "b.csv"))
    np.testing.assert_allclose(float(a.length), float(b.length), rtol=1e-9)


def test_open_polyline_loaded_as_closed(tmp_path):
    th = np.linspace(0.0, math.pi, 30)  # a half circle: closing it needs a 100 m jump
    path = write(tmp_path, [[50 * math.cos(a), 50 * math.sin(a), 5.0, 5.0] for a in th])
    raises_naming(path, 31, "closing the loop", "open")
    assert trackio.load_csv(path, closed=False).closed is False


def test_self_intersecting_centre_line(tmp_path):
    # A figure eight (Gerono lemniscate): the two lobes cross at the origin.
    th = np.arange(60) * 2.0 * math.pi / 60 + 0.01
    rows = [[100.0 * math.cos(a), 100.0 * math.sin(a) * math.cos(a), 3.0, 3.0] for a in th]
    msg = raises_naming(write(tmp_path, rows), None, "crosses itself")
    # Row k is at theta = k * 6 deg + 0.01 rad, so rows 14-15 straddle theta = 90 deg (lines 16-17) and
    # cross rows 44-45, which straddle 270 deg (lines 46-47).
    assert "line 16:" in msg and "to line 17" in msg and "from line 46 to line 47" in msg, msg


def test_curvature_tighter_than_the_width(tmp_path):
    # R = 10 m, counter-clockwise: the left side is inside; w_left = 11 m folds the inner edge over.
    rows = circle_rows(radius=10.0, m=40, w_right=3.0, w_left=3.0)
    for i, w in ((19, 10.5), (20, 12.0), (21, 10.5)):  # widths are interpolated linearly between rows
        rows[i] = rows[i][:3] + [w]
    msg = raises_naming(write(tmp_path, rows), 22, "curvature too tight", "inner (left)", "must be < 1")
    assert "s = " in msg


def test_the_outer_side_may_be_wider_than_the_radius(tmp_path):
    trk = trackio.load_csv(write(tmp_path, circle_rows(radius=10.0, w_right=12.0, w_left=3.0)))
    assert float(trk.w_right.max()) > 10.0


def test_find_self_intersection_matches_brute_force():
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = int(rng.integers(4, 25))
        x, y = rng.uniform(0, 10, m), rng.uniform(0, 10, m)
        for closed in (True, False):
            got = trackio.find_self_intersection(x, y, closed)
            p = np.stack([x, y], -1)
            q = np.roll(p, -1, 0) if closed else p[1:]
            nseg = len(q)
            want = None
            for i in range(nseg):
                for j in range(i + 2, nseg):
                    if closed and i == 0 and j == nseg - 1:
                        continue
                    if trackio.segments_intersect(p[i], q[i], p[j], q[j]):
                        want = (i, j)
                        break
                if want:
                    break
            assert got == want, (m, closed, got, want)
    square = np.array([0.0, 1.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0, 1.0])
    assert trackio.find_self_intersection(*square) is None
    bow_tie = np.array([0.0, 1.0, 0.0, 1.0]), square[1]  # the two diagonals, segments 1 and 3, cross
    assert trackio.find_self_intersection(*bow_tie) == (1, 3)


def test_save_load_round_trip(tmp_path):
    x, y = (
        60.0 * np.cos(np.linspace(0, 2 * np.pi, 90, endpoint=False)),
        35.0 * np.sin(np.linspace(0, 2 * np.pi, 90, endpoint=False)),
    )
    wr, wl = 4.0 + np.sin(np.linspace(0, 6, 90)), 5.0 + 0.5 * np.cos(np.linspace(0, 4, 90))
    a = track_lib.from_centerline(x, y, wr, wl, closed=True, ds=1.0, name="ellipse")
    path = tmp_path / "sub" / "ellipse.csv"
    trackio.save_csv(a, path)
    trackio.save_csv(a, path)  # overwriting is fine
    assert sorted(p.name for p in path.parent.iterdir()) == ["ellipse.csv"]  # no temporary file left
    assert path.read_text().splitlines()[0] == trackio.HEADER
    b = trackio.load_csv(path)
    assert b.name == "ellipse" and b.n == a.n and b.closed
    np.testing.assert_allclose(float(b.length), float(a.length), rtol=1e-5)
    # Positions to float32 round-off (the file keeps 1 um), widths to the file's 0.1 mm.
    np.testing.assert_allclose(b.x, a.x, atol=3e-5)
    np.testing.assert_allclose(b.y, a.y, atol=3e-5)
    np.testing.assert_allclose(b.kappa, a.kappa, atol=1e-4)
    np.testing.assert_allclose(b.w_left, a.w_left, atol=1e-4)
    np.testing.assert_allclose(b.w_right, a.w_right, atol=1e-4)


def test_thunderhill_west_is_shipped_and_sane():
    t = trackio.load("thunderhill_west")
    assert t.closed and t.name == "thunderhill_west"
    assert 2500.0 <= float(t.length) <= 2800.0
    width = np.asarray(t.w_left + t.w_right)
    assert 10.0 <= float(np.median(width)) <= 12.5
    assert 9.5 <= width.min() and width.max() <= 14.5
    # Smooth curvature: no GPS spikes, far from folding the inner edge.
    kappa = np.asarray(t.kappa)
    assert np.abs(kappa).max() < 0.1  # tightest radius > 10 m
    inner = np.where(kappa > 0, np.asarray(t.w_left), np.asarray(t.w_right))
    assert np.max(np.abs(kappa) * inner) < 0.6
    assert np.max(np.abs(np.diff(kappa))) / t.ds < 0.02  # [1/m^2]
    assert Path(trackio.tracks_dir(), "thunderhill_west.csv").stat().st_size < 300_000


def test_thunderhill_west_segments():
    t = trackio.load("thunderhill_west")
    segs = trackio.load_segments("thunderhill_west")
    assert [g.id for g in segs] == list(range(1, 10))
    starts = np.array([g.start_s for g in segs])
    assert np.all(np.diff(starts) > 0) and starts[0] >= 0.0 and starts[-1] < float(t.length)
    for g in segs:
        assert 0.0 <= g.corner_s < float(t.length) and 0.0 <= g.entry_s < float(t.length)
        lead = float(track_lib.delta_s(t, g.entry_s, g.start_s))
        assert lead == pytest.approx(150.0, abs=0.2)  # the documented rule: start 150 m before entry
        assert g.corner.split()[0] in ("left", "right") and "R=" in g.corner and g.corner.endswith("deg")


@pytest.mark.parametrize("name", HELD_OUT)
def test_held_out_tracks_load_and_validate(name):
    t = trackio.load(name)
    assert t.closed and t.name == name
    assert 3000.0 < float(t.length) < 7000.0
    kappa = np.asarray(t.kappa)
    inner = np.where(kappa > 0, np.asarray(t.w_left), np.asarray(t.w_right))
    assert np.max(np.abs(kappa) * inner) < 1.0
    assert float(np.min(t.w_left)) > 0.0 and float(np.min(t.w_right)) > 0.0


def test_available_and_unknown_name():
    names = trackio.available()
    assert set(HELD_OUT) | {"thunderhill_west"} <= set(names)
    assert not any(n.endswith("_segments") for n in names)
    with pytest.raises(trackio.TrackFileError, match="unknown track 'nowhere'.*thunderhill_west"):
        trackio.load("nowhere")
    with pytest.raises(trackio.TrackFileError, match="no segment file"):
        trackio.load_segments("nowhere")


def test_segment_rule_reproduces_every_committed_segment_file():
    """Thunderhill West's file was made by the rule; the held-out circuits' files too: recomputing gives
    the same segments to the 0.1 m they are written with."""
    from jaxrace import segments as segments_lib
    from tracks import __main__ as cli

    for name in ("thunderhill_west", *HELD_OUT):
        have = trackio.load_segments(name)
        got = segments_lib.find_segments(trackio.load(name), strict=False)
        assert cli._same(have, got), (name, have, got)
    assert len(trackio.load_segments("thunderhill_west")) == 9
    assert cli.main(["segments", "all", "--check"]) == 0


def test_a_circuit_without_a_segment_file_gets_the_rule(tmp_path):
    """A TUMFTM CSV outside tracks/ with no segment file beside it: the rule's segments, computed at load;
    for a copy of Thunderhill West they equal the committed file."""
    src = Path(trackio.tracks_dir(), "thunderhill_west.csv")
    copy = tmp_path / "my_circuit.csv"
    copy.write_text(src.read_text())
    segs, source = trackio.segments_for(copy)
    assert source == "rule"
    from tracks import __main__ as cli

    assert cli._same(segs, trackio.load_segments("thunderhill_west"))
    # a segment file beside the CSV wins
    trackio.save_segments(segs[:2], tmp_path / "my_circuit_segments.csv")
    segs2, source2 = trackio.segments_for(copy)
    assert source2.endswith("my_circuit_segments.csv") and len(segs2) == 2
    # a circuit without corners: the rule's error names the track
    oval = write(tmp_path, circle_rows(), "round.csv")
    with pytest.raises(trackio.TrackFileError, match="round: no straight anywhere"):
        trackio.segments_for(oval)


def test_shipped_tracks_live_in_the_package():
    """The product reads its tracks from the installed package, never from the raw data folder."""
    import tracks

    assert trackio.tracks_dir().resolve() == Path(tracks.__file__).resolve().parent
    assert tracks.path("thunderhill_west").is_file()
    assert tracks.available() == trackio.available()


def test_load_by_path(tmp_path):
    path = write(tmp_path, circle_rows(), "my_oval.csv")
    assert trackio.load(path).name == "my_oval"
    assert trackio.load(str(path)).name == "my_oval"


def test_bad_segment_file(tmp_path):
    path = tmp_path / "x_segments.csv"
    path.write_text("# comment\nid,start_s,corner_s,corner\n1,10.0,50.0,left\n2,abc,80.0,right\n")
    with pytest.raises(trackio.TrackFileError, match=r"x_segments.csv, line 4: bad segment row"):
        trackio.load_segments(path)
    path.write_text("id,start_s,corner\n1,10.0,left\n")
    with pytest.raises(trackio.TrackFileError, match=r"line 1: header lacks column\(s\) \['corner_s'\]"):
        trackio.load_segments(path)


def test_segments_round_trip(tmp_path):
    segs = [trackio.Segment(1, 12.5, 30.0, 41.2, "left R=20m 90deg"), trackio.Segment(2, 99.0, 120, 130, "x")]
    path = tmp_path / "s.csv"
    trackio.save_segments(segs, path, comment="two lines\nof comment")
    assert trackio.load_segments(path) == segs


def test_cli_info_and_plot(tmp_path, capsys):
    from tracks import __main__ as cli

    assert cli.main(["info", "thunderhill_west"]) == 0
    out = capsys.readouterr().out
    assert "thunderhill_west: length 26" in out and "segment 9" in out
    png = tmp_path / "th.png"
    assert cli.main(["plot", "thunderhill_west", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    assert cli.main(["info", "nowhere"]) == 2
    assert "available: " in capsys.readouterr().err
