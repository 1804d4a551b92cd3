"""How curved the tracks are: the share of a track's length tighter than a few radii, for real circuits and for
the procedural generator.

A faster opponent that has more grip but the same power gains only in bends tighter than the radius at which the
ego's grip limits its speed (at 35 m/s, v_max, about R = 120 m for the ego's 10.1 m/s²). How often the training
world's opponent gets to pass therefore depends on how much of the generated tracks lies in such bends, and a
training world whose tracks are straighter than the evaluation circuit's defends more easily than eval does.
This compares them::

    python -m benchmarks.track_spectrum                                   # Thunderhill West, the default generator
    python -m benchmarks.track_spectrum --weights 0.05,0.25,0.2,0.15,0.05,0.3 --circuits thunderhill_west,monza

The generator's share is pooled over ``--tracks`` tracks of seeds ``0..n-1``, each over its whole length.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

RADII = (30.0, 60.0, 100.0, 200.0)


def spectrum(kappa, radii=RADII) -> dict:
    """``{R: share of the samples with |kappa| > 1 / R}`` (uniformly spaced samples: shares of length).

    Args:
      kappa: curvature samples [1/m], any shape (pooled).
      radii: the radii [m].
    """
    k = np.abs(np.asarray(kappa, np.float64)).ravel()
    if k.size == 0:
        raise ValueError("spectrum: no curvature samples")
    return {float(r): float(np.mean(k > 1.0 / r)) for r in radii}


def generated(cfg, n_tracks: int = 16, radii=RADII) -> dict:
    """:func:`spectrum` of ``n_tracks`` procedural tracks (seeds ``0..n_tracks-1``) of ``cfg`` (a
    :class:`jaxrace.trackgen.TrackGenConfig`), pooled."""
    import jax

    from jaxrace import trackgen

    tracks = trackgen.generate_batch(jax.random.split(jax.random.PRNGKey(0), n_tracks), cfg)
    return spectrum(np.asarray(tracks.kappa), radii)


def table(rows: dict, radii=RADII) -> str:
    """A markdown table of ``{name: spectrum}``."""
    head = "| track | " + " | ".join(f"R < {r:g} m" for r in radii) + " |"
    lines = [head, "|---" * (len(radii) + 1) + "|"]
    for name, sp in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{100 * sp[float(r)]:.0f} %" for r in radii) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.track_spectrum", description=__doc__.split("\n\n")[0].replace("\n", " ")
    )
    p.add_argument(
        "--circuits", default="thunderhill_west", help="comma-separated shipped tracks (tracks/<name>.csv)"
    )
    p.add_argument(
        "--weights",
        action="append",
        default=[],
        help="TrackGenConfig.primitive_weights of a generator to compare beside the default (6 numbers, comma-"
        "separated; repeatable)",
    )
    p.add_argument("--tracks", type=int, default=16, help="procedural tracks per generator")
    a = p.parse_args(argv)
    if a.tracks < 1:
        p.error(f"--tracks must be >= 1, got {a.tracks}")
    from jaxrace import trackgen, trackio

    variants = {"generator (default)": trackgen.TrackGenConfig()}
    for text in a.weights:
        try:
            w = tuple(float(x) for x in text.strip("[]()").split(",") if x.strip())
            variants[f"generator, weights {','.join(f'{x:g}' for x in w)}"] = dataclasses.replace(
                trackgen.TrackGenConfig(), primitive_weights=w
            )
        except ValueError as e:
            p.error(f"--weights {text!r}: {e}")
    rows = {}
    for name in [c.strip() for c in a.circuits.split(",") if c.strip()]:
        try:
            rows[name] = spectrum(trackio.load(name).kappa)
        except trackio.TrackFileError as e:
            p.error(str(e))
    for name, cfg in variants.items():
        rows[name] = generated(cfg, a.tracks)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
