"""Names and default files of ``python -m eval`` that the command checks before JAX or CasADi load."""

from __future__ import annotations

from pathlib import Path

#: The ego's controllers (:mod:`eval.controllers`), in report order.
CONTROLLERS = ("benchmark", "proposed", "zero", "hold_inside", "gate0", "block", "slow_inside", "yield")

#: What ``--controllers all`` runs: every controller but ``gate0``, which repeats ``benchmark`` by design, and
#: the scripted ``block``, ``slow_inside`` and ``yield`` (run them by name).
DEFAULT_CONTROLLERS = ("benchmark", "proposed", "zero", "hold_inside")

#: Controllers that run the policy file.
POLICY_CONTROLLERS = ("proposed", "gate0")

#: The project folder (where ``policies/`` and ``tracks/`` live), whatever the current folder.
PROJECT_DIR = Path(__file__).resolve().parents[1]

#: The committed policy of the ``proposed`` controller.
DEFAULT_POLICY = str(PROJECT_DIR / "policies" / "proposed.npz")


def shipped_tracks() -> list[str]:
    """Names of the circuits shipped in ``tracks/`` (``<name>.csv``, segment files excluded)."""
    return sorted(p.stem for p in (PROJECT_DIR / "tracks").glob("*.csv") if not p.stem.endswith("_segments"))
