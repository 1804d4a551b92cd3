"""The README's API example runs as written."""

import re
from pathlib import Path

import numpy as np


def test_readme_python_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README.md has no python example"
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)
    assert scope["x1"].shape == (8,)
    assert scope["g"].shape == (30, 2) and np.all(np.isfinite(np.asarray(scope["g"])))
    assert scope["tracks"].x.shape[0] == 64
    X, Y = float(scope["X"]), float(scope["Y"])
    assert abs(X - 120.0) < 1e-2 and abs(Y - 100.0) < 1e-2  # Frenet round trip
