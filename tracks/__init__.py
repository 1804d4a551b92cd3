"""Track files shipped with jaxrace, and the converters that made them.

* ``<name>.csv`` — centre line and half-widths in the TUMFTM format (read with :func:`jaxrace.trackio.load`).
* ``<name>_segments.csv`` — evaluation segments (:func:`jaxrace.trackio.load_segments`).
* ``python -m tracks plot NAME`` / ``python -m tracks info NAME`` — look at a track.
* ``python -m tracks.convert_thunderhill`` / ``python -m tracks.convert_tumftm`` — rebuild the files from the
  raw data in ``../shared/data`` (only needed to regenerate them; nothing reads the raw data at run time).

Provenance and the segment rule: ``tracks/README.md``.
"""

from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent
"""The folder holding the shipped track files."""


def path(name: str) -> Path:
    """Path of the shipped centre-line file of track ``name`` (``tracks/<name>.csv``); it may not exist."""
    return DIR / f"{name}.csv"


def available() -> list[str]:
    """Names of the shipped tracks, sorted."""
    return sorted(p.stem for p in DIR.glob("*.csv") if not p.stem.endswith("_segments"))
