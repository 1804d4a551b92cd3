"""Tests of benchmarks.track_spectrum: shares of length tighter than given radii."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import track_spectrum
from jaxrace import trackio


def test_spectrum_of_arcs_and_a_straight():
    # 100 m straight, 100 m at R 50, 200 m at R 150 (left and right): the shares of length tighter than each radius.
    kappa = np.concatenate(
        [np.zeros(100), np.full(100, 1 / 50), np.full(100, -1 / 150), np.full(100, 1 / 150)]
    )
    sp = track_spectrum.spectrum(kappa, radii=(40.0, 60.0, 200.0))
    assert sp == {40.0: 0.0, 60.0: 0.25, 200.0: 0.75}
    with pytest.raises(ValueError, match="no curvature"):
        track_spectrum.spectrum([])


def test_table_and_a_shipped_circuit():
    sp = track_spectrum.spectrum(trackio.load("thunderhill_west").kappa)
    shares = [sp[r] for r in track_spectrum.RADII]
    assert shares == sorted(shares) and 0 < shares[0] < shares[-1] < 1  # wider radii take in more of the lap
    md = track_spectrum.table({"thunderhill_west": sp})
    assert md.splitlines()[0] == "| track | R < 30 m | R < 60 m | R < 100 m | R < 200 m |"
    assert md.splitlines()[2].startswith("| thunderhill_west | ")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--weights", "1,2"], "expected 6 non-negative weights"),
        (["--circuits", "nowhere"], "nowhere"),
        (["--tracks", "0"], "--tracks must be >= 1"),
    ],
)
def test_bad_input_is_refused_before_generating(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        track_spectrum.main(argv)
    assert e.value.code == 2 and words in capsys.readouterr().err
