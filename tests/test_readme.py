"""The README's Python blocks run as written, in order, in one namespace, and give what their comments say.

A block whose fence is preceded by the line ``<!-- slow -->`` compiles for a minute or more (the JAX MPC, the
env step): the default tier runs every other block, the slow tier every block.
"""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SLOW_MARK = "<!-- slow -->"


def readme_blocks() -> list[tuple[str, bool, int]]:
    """``(code, slow, line)`` of every ```python block of README.md, in order (``line``: the fence's, 1-based)."""
    text = (ROOT / "README.md").read_text()
    blocks = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
        line = text.count("\n", 0, m.start()) + 1
        blocks.append((m.group(1), before == SLOW_MARK, line))
    return blocks


def run_blocks(include_slow: bool, monkeypatch) -> dict:
    """Execute the blocks (the slow ones only with ``include_slow``) from the project folder; the namespace."""
    monkeypatch.chdir(ROOT)
    scope: dict = {"__name__": "readme"}
    for code, slow, line in readme_blocks():
        if slow and not include_slow:
            continue
        # Pad so that a traceback's line numbers are the README's.
        exec(compile("\n" * line + code, str(ROOT / "README.md"), "exec"), scope)
    return scope


def check_default_blocks(scope: dict):
    # Tracks and the Frenet frame.
    assert scope["th"].closed and abs(float(scope["th"].length) - 2668.0) < 1.0
    assert len(scope["segments"]) == 9 and scope["source"].endswith("thunderhill_west_segments.csv")
    X, Y = float(scope["X"]), float(scope["Y"])
    assert abs(X - 120.0) < 1e-2 and abs(Y - 100.0) < 1e-2  # Frenet round trip
    # Procedural tracks and the vehicle model.
    assert scope["tracks"].x.shape[0] == 64 and not scope["tracks"].closed
    assert scope["x1"].shape == (8,)
    assert 0.0 < float(scope["util_front"]) < 1.0 and 0.0 < float(scope["util_rear"]) < 1.0
    g = np.asarray(scope["g"])
    assert g.shape == (30, 2) and np.all(np.isfinite(g)) and np.any(g != 0.0)
    # One MPC problem solved by IPOPT: converged, feasible, and its objective is jaxrace.mpc's.
    exact = scope["exact"]
    assert exact.success, exact.status
    assert abs(float(scope["cost"]) - exact.cost) <= 1e-3 * (1.0 + abs(exact.cost))
    assert max(float(np.max(v)) for v in scope["residuals"].values()) < 1e-3


def test_readme_python_blocks_run(monkeypatch):
    blocks = readme_blocks()
    assert len(blocks) >= 5 and any(slow for _, slow, _ in blocks), "README.md lost its python blocks"
    check_default_blocks(run_blocks(include_slow=False, monkeypatch=monkeypatch))


@pytest.mark.slow
def test_readme_python_blocks_run_including_slow_ones(monkeypatch):
    scope = run_blocks(include_slow=True, monkeypatch=monkeypatch)
    check_default_blocks(scope)
    # The same problem in JAX: finite, inside the input bounds, and not better than IPOPT's optimum by more
    # than the JAX MPC's constraint penalty allows.
    sol, exact, vp = scope["sol"], scope["exact"], scope["vp"]
    bounds = np.array([vp.steer_rate_max, vp.jerk_max])
    assert bool(sol.finite) and np.all(np.abs(np.asarray(sol.U)) <= bounds + 1e-6)
    assert float(sol.cost) + float(sol.penalty) >= exact.cost - 1e-2 * abs(exact.cost)
    u_first = np.asarray(scope["u_first"])
    assert u_first.shape == (8, 2) and np.all(np.isfinite(u_first))
    assert np.ptp(u_first, axis=0).max() > 0.0  # different actions, different plans
    # The env with the committed policy: 5 steps, finite, no MPC failure.
    state = scope["state"]
    assert int(state.info["race"].t) == 5 and np.all(np.isfinite(np.asarray(state.obs)))
    assert float(state.metrics["mpc_fail_ego_per_step"]) == 0.0 and float(state.metrics["nan"]) == 0.0
    assert np.isfinite(float(scope["lead_m"]))
