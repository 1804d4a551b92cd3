"""Learning-curve figure from ``metrics.jsonl``: return, overtake rate, collision rate and mean lead Δs of the
training episodes that finished in each chunk, against environment steps; and, where the run scored the
deterministic policy on held-out episodes (``eval/*`` keys, :mod:`train.score`), its overtake time beside the
benchmark's on the same episodes and their ratio with its 95 % interval."""

from __future__ import annotations

import json
import os

# (metric key in metrics.jsonl, panel title, y label)
PANELS = (
    ("episode/return", "return", "episode return [-]"),
    ("episode/overtaken", "overtake rate", "fraction of episodes [-]"),
    ("episode/collision", "collision rate", "fraction of episodes [-]"),
    ("episode/delta_s_per_step", "mean lead Δs", "Δs [m]"),
)


def read_jsonl(path: str) -> list[dict]:
    """All complete JSON lines of ``path`` (a torn last line from an interrupted write is skipped)."""
    rows = []
    if not os.path.exists(path):
        return rows
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def plot_learning_curve(rows: list[dict], out_png: str, title: str = "") -> str | None:
    """Write the 2 x 2 learning-curve PNG (atomically); returns its path, or None without data."""
    evals = [r for r in rows if "eval/ot_ratio" in r]
    rows = [r for r in rows if r.get("episodes", 0) > 0]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    cols = 3 if evals else 2
    fig, axes = plt.subplots(2, cols, figsize=(5 * cols, 6.5), sharex=True, squeeze=False)
    if evals:
        es = [r["step"] for r in evals]
        ax = axes[0, 2]
        for name, style in (("policy", "o-"), ("benchmark", "s--")):
            ax.plot(es, [r[f"eval/{name}_overtake_time_s"] for r in evals], style, ms=3, label=name)
        ax.set_title(f"held-out overtake time ({evals[-1].get('eval/episodes', '?')} episodes)")
        ax.set_ylabel("mean overtake time [s]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax = axes[1, 2]
        ratio = [r["eval/ot_ratio"] for r in evals]
        lo = [a - r["eval/ot_ratio_lo"] for a, r in zip(ratio, evals)]
        hi = [r["eval/ot_ratio_hi"] - a for a, r in zip(ratio, evals)]
        ax.errorbar(es, ratio, yerr=[lo, hi], fmt="o-", ms=3, capsize=3)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_title("policy / benchmark (95 % interval)")
        ax.set_ylabel("overtake-time ratio [-]")
        ax.grid(alpha=0.3)
    for ax, (key, name, ylabel) in zip(axes[:, :2].ravel(), PANELS):
        y = [r.get(key, float("nan")) for r in rows]
        ax.plot(steps, y, marker="o", ms=3)
        std = [r.get(key + "_std") for r in rows]
        if key == "eval/episode_reward" and all(s is not None for s in std):
            ax.fill_between(
                steps, [a - b for a, b in zip(y, std)], [a + b for a, b in zip(y, std)], alpha=0.2
            )
        ax.set_title(name)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    from matplotlib import ticker

    for ax in axes[1]:
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    fig.suptitle(title or "SAC training episodes on fresh procedural tracks (per chunk)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out_png)), exist_ok=True)
    tmp = out_png + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out_png)
    return out_png


def final_metrics(rows: list[dict], fraction: float = 0.1) -> dict:
    """Episode-weighted means of the ``episode/*`` metrics over the last ``fraction`` of the run's chunks
    (at least one chunk with finished episodes), plus the number of episodes they cover."""
    rows = [r for r in rows if r.get("episodes", 0) > 0]
    if not rows:
        return {}
    k = max(1, int(round(fraction * len(rows))))
    tail = rows[-k:]
    n = sum(r["episodes"] for r in tail)
    keys = sorted({key for r in tail for key in r if key.startswith("episode/")})
    out = {key: sum(r[key] * r["episodes"] for r in tail if key in r) / n for key in keys}
    out["episodes"] = n
    out["from_step"] = tail[0]["step"]
    return out
