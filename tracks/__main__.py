"""``python -m tracks {list, info, plot, segments}`` — look at the shipped tracks (or any TUMFTM CSV by path)
and write their evaluation segments.

Examples::

    python -m tracks list
    python -m tracks segments monza        # tracks/monza_segments.csv by the rule of jaxrace.segments
    python -m tracks segments all --check  # every shipped circuit's file matches the rule
    python -m tracks info thunderhill_west
    python -m tracks plot thunderhill_west --out results/tracks/thunderhill_west.png
    python -m tracks generate --out results/trackgen/sheet.png   # 12 procedural training tracks
    python -m tracks generate --bench                            # the generator's throughput
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_PLOT_DIR = Path("results") / "tracks"


def _load(name: str):
    from jaxrace import trackio

    trk = trackio.load(name)
    segments, _ = trackio.segments_for(name, trk)
    return trk, segments


def _segments(args) -> int:
    from jaxrace import segments as segments_lib
    from jaxrace import trackio

    names = trackio.available() if args.name == "all" else [args.name]
    stale = []
    for name in names:
        trk = trackio.load(name)
        segs = segments_lib.find_segments(trk, strict=False)
        path = trackio.segment_file(name)
        if args.check:
            have = trackio.load_segments(path) if path.is_file() else None
            ok = have is not None and _same(have, segs)
            print(f"{name}: {path} {'matches the rule' if ok else 'MISSING' if have is None else 'DIFFERS'}")
            stale += [] if ok else [name]
            continue
        comment = segments_lib.file_comment(name, segments_lib.SegmentRule(), "python -m tracks segments")
        trackio.save_segments(segs, path, comment)
        print(f"{name}: wrote {len(segs)} segments to {path}")
    return 1 if stale else 0


def _same(a, b) -> bool:
    """Segment lists equal to the 0.1 m the files are written with."""
    return len(a) == len(b) and all(
        x.id == y.id
        and x.corner == y.corner
        and all(
            abs(u - v) <= 0.051
            for u, v in zip((x.start_s, x.entry_s, x.corner_s), (y.start_s, y.entry_s, y.corner_s))
        )
        for x, y in zip(a, b)
    )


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


def _generate(args) -> int:
    import jax
    import numpy as np

    from jaxrace import cli, trackgen, trackplot

    cfg = trackgen.TrackGenConfig(**cli.flag_values(trackgen.TrackGenConfig, args))
    if args.bench:
        r = trackgen.benchmark(cfg, args.batch, args.repeats, args.seed)
        print(
            f"trackgen: {r['tracks_per_s']:.0f} tracks/s (batch {r['batch']}, median {r['median_s'] * 1e3:.1f} ms "
            f"wall / {r['median_cpu_s'] * 1e3:.1f} ms CPU of {args.repeats}, compile {r['compile_s']:.1f} s, "
            f"fallback rate {r['fallback_rate']:.4f}, {r['device']})"
        )
        return 0
    tracks, info = trackgen.make_batch_fn(cfg)(jax.random.split(jax.random.key(args.seed), 12))
    path = trackplot.plot_sheet(tracks, info, args.out)
    print(f"wrote {path} (fallbacks: {int(np.sum(np.asarray(info['fallback'])))} of 12)")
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
    p = sub.add_parser(
        "segments",
        help="write <name>_segments.csv by the curvature rule of jaxrace.segments ('all': every one)",
    )
    p.add_argument("name", help="a shipped track name, or 'all'")
    p.add_argument(
        "--check", action="store_true", help="only compare the files with the rule (status 1 if not)"
    )
    p.set_defaults(func=_segments)
    p = sub.add_parser(
        "generate",
        help="draw 12 procedurally generated training tracks (the paper's Fig. 4), or time the generator",
    )
    p.add_argument(
        "--out", type=Path, default=Path("results") / "trackgen" / "sheet.png", help="PNG to write"
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the batch")
    p.add_argument("--bench", action="store_true", help="measure tracks/s after compilation instead")
    p.add_argument("--batch", type=int, default=1024, help="(--bench) tracks per jitted batch")
    p.add_argument("--repeats", type=int, default=5, help="(--bench) timed batches (the median is reported)")
    from jaxrace import cli, trackgen  # its config's fields are flags (this loads JAX)

    cli.add_dataclass_flags(p, trackgen.TrackGenConfig)
    p.set_defaults(func=_generate)
    args = parser.parse_args(argv)
    from jaxrace import trackio

    try:
        return args.func(args)
    except trackio.TrackFileError as e:
        print(f"python -m tracks: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
