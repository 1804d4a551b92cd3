"""``python -m tracks {list, info, plot}`` — look at the shipped tracks (or any TUMFTM CSV by path).

Examples::

    python -m tracks list
    python -m tracks info thunderhill_west
    python -m tracks plot thunderhill_west --out results/tracks/thunderhill_west.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_PLOT_DIR = Path("results") / "tracks"


def _load(name: str):
    from jaxrace import trackio

    trk = trackio.load(name)
    try:
        segments = trackio.load_segments(name)
    except trackio.TrackFileError:
        segments = []
    return trk, segments


def _info(args) -> int:
    from jaxrace import trackplot

    trk, segments = _load(args.name)
    print(trackplot.format_stats(trk.name, trackplot.track_stats(trk)))
    for g in segments:
        print(f"  segment {g.id}: start s = {g.start_s:7.1f} m, apex s = {g.corner_s:7.1f} m, {g.corner}")
    return 0


def _plot(args) -> int:
    from jaxrace import trackplot

    trk, segments = _load(args.name)
    out = args.out or DEFAULT_PLOT_DIR / f"{trk.name}.png"
    path = trackplot.plot_track(trk, segments, out)
    print(trackplot.format_stats(trk.name, trackplot.track_stats(trk)))
    print(f"wrote {path}")
    return 0


def _list(args) -> int:
    from jaxrace import trackio

    for name in trackio.available():
        print(name)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tracks", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="names of the shipped tracks").set_defaults(func=_list)
    p = sub.add_parser("info", help="length, width and curvature statistics, and the segments")
    p.add_argument("name", help="a shipped track name (see 'list') or a path to a TUMFTM CSV")
    p.set_defaults(func=_info)
    p = sub.add_parser("plot", help="write a PNG of the map and kappa(s)")
    p.add_argument("name", help="a shipped track name (see 'list') or a path to a TUMFTM CSV")
    p.add_argument(
        "--out", type=Path, default=None, help=f"PNG to write (default: {DEFAULT_PLOT_DIR}/<name>.png)"
    )
    p.set_defaults(func=_plot)
    args = parser.parse_args(argv)
    from jaxrace import trackio

    try:
        return args.func(args)
    except trackio.TrackFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
