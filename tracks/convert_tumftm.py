"""Copy held-out circuits from TUMFTM/racetrack-database into ``tracks/``, validated and resampled.

Run ``python -m tracks.convert_tumftm [--src DIR] [--ds M] [NAME ...]``.

Source: ``TUMFTM/racetrack-database`` commit e59595d (LGPL-3.0; the licence is copied beside the files as
``tracks/LICENSE-racetrack-database``). Each chosen ``tracks/<Name>.csv`` is read with
:func:`jaxrace.trackio.load_csv` (so it must pass every check) and written as ``tracks/<snake_name>.csv`` in the
same format: by default with its points unchanged (about 5 m apart; :func:`jaxrace.trackio.load` resamples at
load time, so the copy gives exactly the original's Track), or with ``--ds M`` resampled uniformly by the
periodic cubic spline of :func:`jaxrace.track.from_centerline` (positions then agree to < 0.1 mm, but spline
curvature, which is only continuous, can differ by ~2e-3 1/m at the tightest chicanes). The copy is reloaded
and compared with the original.

Default choice, three circuits of different character that no training run has seen:

* ``Monza`` -> ``monza``: 5.8 km, long straights and tight chicanes (minimum radius ~9 m).
* ``Budapest`` -> ``budapest``: 4.4 km, twisty, slow corners, little straight.
* ``BrandsHatch`` -> ``brands_hatch``: 3.9 km, flowing, narrow (median total width ~9 m).
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import jax
import numpy as np

from jaxrace import track as track_lib
from jaxrace import trackio

DEFAULT_SRC = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "racetrack-database"
).resolve()
OUT_DIR = Path(__file__).resolve().parent
DEFAULT_TRACKS = ("Monza", "Budapest", "BrandsHatch")
LICENSE_NAME = "LICENSE-racetrack-database"
RAW_XY_DECIMALS = 6
"""Decimals of the source files' positions; the copies keep all of them."""


def snake_name(name: str) -> str:
    """``"BrandsHatch"`` -> ``"brands_hatch"``."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()


def compare(copy, original) -> dict:
    """Deviation of a resampled copy from the original track (both 1 m Tracks, call under float64): the max
    lateral distance of the copy's samples from the original centre line [m], and the max |kappa| and
    half-width differences at the same s."""
    s, d = track_lib.cartesian_to_frenet(original, copy.x, copy.y, s_guess=copy.s, window=5)
    at = track_lib.interp(original, s)
    return {
        "position_max_m": float(np.max(np.abs(d))),
        "kappa_max_abs_diff": float(np.max(np.abs(copy.kappa - at["kappa"]))),
        "width_max_abs_diff_m": float(np.max(np.abs(copy.w_left - at["w_left"]))),
        "length_diff_m": float(copy.length - original.length),
    }


def convert(src: Path, names, ds: float | None = None, out_dir: Path = OUT_DIR) -> list[dict]:
    """Validate and copy each named track (resampled at ``ds`` [m] if given); copy the licence. Returns one
    stats dict per track, with the copy's deviation from the original (0 when not resampled)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "LICENSE", out_dir / LICENSE_NAME)
    results = []
    for name in names:
        raw = src / "tracks" / f"{name}.csv"
        out = out_dir / f"{snake_name(name)}.csv"
        # float64 throughout: a float32 Track holds positions ~1 km from the origin to only ~1e-4 m.
        with jax.enable_x64(True):
            pts, _ = trackio.read_points(raw)
            original = trackio.load_csv(raw)  # every check, including curvature
            if ds is None:
                trackio.write_points(out, *pts.T, xy_decimals=RAW_XY_DECIMALS)
            else:
                trackio.save_csv(track_lib.from_centerline(*pts.T, closed=True, ds=ds), out)
            stats = compare(trackio.load_csv(out), original)
        t = trackio.load_csv(out).to_numpy()
        width = t.w_left + t.w_right
        fold = np.abs(t.kappa) * np.where(t.kappa > 0, t.w_left, t.w_right)
        results.append(
            {
                "name": out.stem,
                "source": raw.name,
                "length_m": float(t.length),
                "width_min_median_max_m": (float(width.min()), float(np.median(width)), float(width.max())),
                "radius_min_m": float(1.0 / np.abs(t.kappa).max()),
                "fold_max": float(fold.max()),
                **stats,
            }
        )
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m tracks.convert_tumftm", description=__doc__.split("\n")[0]
    )
    parser.add_argument(
        "names", nargs="*", default=list(DEFAULT_TRACKS), help="TUMFTM track names (file stems)"
    )
    parser.add_argument(
        "--src", type=Path, default=DEFAULT_SRC, help="racetrack-database checkout (default: %(default)s)"
    )
    parser.add_argument(
        "--ds",
        type=float,
        default=None,
        help="resample the copies uniformly at this spacing [m]; default: keep the original points, so a copy "
        "loads to exactly the same Track as the original",
    )
    args = parser.parse_args(argv)
    for r in convert(args.src, args.names, args.ds):
        print(", ".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
