"""Pictures and summary numbers of a track: the map with both edges and the segment starts, and kappa(s).

Used by ``python -m tracks plot NAME``, ``python -m tracks info NAME`` and ``python -m tracks generate`` (a
sheet of generated tracks, :func:`plot_sheet`). Matplotlib runs headless (Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def edges(track):
    """Left and right track edges ``(x_left, y_left), (x_right, y_right)`` [m], each (n,), from eq. (6) with
    ``d = +w_left`` and ``d = -w_right``."""
    t = track.to_numpy()
    nx, ny = -np.sin(t.psi), np.cos(t.psi)
    return (t.x + t.w_left * nx, t.y + t.w_left * ny), (t.x - t.w_right * nx, t.y - t.w_right * ny)


def track_stats(track) -> dict:
    """Length and width statistics of a track.

    Returns:
      dict: ``length_m``, ``n`` samples, ``ds_m``, ``width_min_m / width_median_m / width_max_m`` (total width
      ``w_left + w_right``), ``w_left_min_m``, ``w_right_min_m``, ``radius_min_m`` (``1 / max |kappa|``),
      ``fold_max`` (``max |kappa| w_inner``, must be < 1), ``closed``.
    """
    t = track.to_numpy()
    width = t.w_left + t.w_right
    fold = np.abs(t.kappa) * np.where(t.kappa > 0, t.w_left, t.w_right)
    return {
        "length_m": float(t.length),
        "n": int(t.n),
        "ds_m": float(t.ds),
        "width_min_m": float(width.min()),
        "width_median_m": float(np.median(width)),
        "width_max_m": float(width.max()),
        "w_left_min_m": float(t.w_left.min()),
        "w_right_min_m": float(t.w_right.min()),
        "radius_min_m": float(1.0 / max(np.abs(t.kappa).max(), 1e-12)),
        "fold_max": float(fold.max()),
        "closed": bool(t.closed),
    }


def format_stats(name: str, stats: dict) -> str:
    """A few human-readable lines of :func:`track_stats`."""
    return (
        f"{name}: length {stats['length_m']:.1f} m ({'closed' if stats['closed'] else 'open'}, "
        f"{stats['n']} samples every {stats['ds_m']:.3f} m)\n"
        f"  total width min / median / max: {stats['width_min_m']:.2f} / {stats['width_median_m']:.2f} / "
        f"{stats['width_max_m']:.2f} m (half-widths >= {stats['w_left_min_m']:.2f} left, "
        f"{stats['w_right_min_m']:.2f} right)\n"
        f"  tightest radius {stats['radius_min_m']:.1f} m, max |kappa| * w_inner = {stats['fold_max']:.2f}"
    )


def plot_track(track, segments=None, out="track.png", title: str | None = None, dpi: int = 130) -> Path:
    """Write a PNG: the map (centre line dashed, both edges, start/finish, numbered segment starts) above
    the curvature profile kappa(s) with the segment starts and corners marked.

    Args:
      track: a :class:`jaxrace.track.Track`.
      segments: optional list of :class:`jaxrace.trackio.Segment`.
      out: the PNG path (folders are created).
    Returns:
      The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from jaxrace import track as track_lib

    t = track.to_numpy()
    segments = segments or []
    (xl, yl), (xr, yr) = edges(track)
    loop = (lambda v: np.append(v, v[:1])) if t.closed else (lambda v: v)
    stats = track_stats(track)

    span_x, span_y = np.ptp(t.x) + 30.0, np.ptp(t.y) + 30.0
    map_w = 9.0
    map_h = float(np.clip(map_w * span_y / span_x, 4.0, 13.0))
    fig = plt.figure(figsize=(map_w, map_h + 3.2))
    grid = fig.add_gridspec(2, 1, height_ratios=[map_h, 2.6], hspace=0.18)
    ax = fig.add_subplot(grid[0])
    ax.fill(np.append(loop(xl), loop(xr)[::-1]), np.append(loop(yl), loop(yr)[::-1]), color="0.93", lw=0)
    ax.plot(loop(xl), loop(yl), color="tab:blue", lw=1.0, label="left edge")
    ax.plot(loop(xr), loop(yr), color="tab:red", lw=1.0, label="right edge")
    ax.plot(loop(t.x), loop(t.y), color="0.3", lw=0.8, ls=(0, (5, 4)), label="centre line")
    # Start/finish and the direction of travel.
    ax.plot([xl[0], xr[0]], [yl[0], yr[0]], color="k", lw=2.5)
    k = min(max(int(0.04 * max(span_x, span_y) / t.ds), 1), t.n - 1)  # arrow ~4 % of the map
    ax.annotate(
        "",
        xy=(t.x[k], t.y[k]),
        xytext=(t.x[0], t.y[0]),
        arrowprops={"arrowstyle": "-|>", "color": "k", "lw": 1.5},
    )
    ax.annotate("S/F", (t.x[0], t.y[0]), xytext=(8, -14), textcoords="offset points", fontsize=9)
    cmap = plt.get_cmap("tab10")
    for g in segments:
        c = track_lib.interp(track, np.array([g.start_s, g.corner_s]))
        sx, sy = np.asarray(c["x"]), np.asarray(c["y"])
        color = cmap((g.id - 1) % 10)
        ax.plot(sx[1], sy[1], marker="x", color=color, ms=6, mew=1.5)
        ax.plot(sx[0], sy[0], marker="o", ms=15, mfc="white", mec=color, mew=2.0, zorder=5)
        ax.text(sx[0], sy[0], str(g.id), ha="center", va="center", fontsize=8, weight="bold", zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("east x [m]")
    ax.set_ylabel("north y [m]")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if segments:
        handles += [
            plt.Line2D([], [], marker="o", ls="", mfc="white", mec="k", ms=9),
            plt.Line2D([], [], marker="x", ls="", color="k", ms=6),
        ]
        labels += ["segment start (id)", "corner apex"]
    ax.legend(handles, labels, loc="best", fontsize=8, framealpha=0.9)
    ax.set_title(
        title
        or f"{t.name}: {stats['length_m']:.0f} m, total width {stats['width_min_m']:.1f}-"
        f"{stats['width_max_m']:.1f} m (median {stats['width_median_m']:.1f} m)",
        fontsize=11,
    )

    ax2 = fig.add_subplot(grid[1])
    ax2.plot(t.s, t.kappa, color="k", lw=0.9)
    ax2.axhline(0.0, color="0.6", lw=0.6)
    for g in segments:
        color = cmap((g.id - 1) % 10)
        ax2.axvline(g.start_s, color=color, lw=1.2)
        ax2.axvspan(g.entry_s, g.corner_s, color=color, alpha=0.2, lw=0)
        ax2.text(g.start_s, 1.02, str(g.id), transform=ax2.get_xaxis_transform(), ha="center", fontsize=8)
    ax2.set_xlim(0.0, float(t.length))
    ax2.set_xlabel("arc length s [m]")
    ax2.set_ylabel("kappa [1/m]  (+ left)")
    ax2.grid(alpha=0.3)
    if segments:
        ax2.set_title("segment starts (lines) and corner entry-to-apex (shaded)", fontsize=9, pad=14)

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def plot_sheet(tracks, info, out, rows: int = 3, cols: int = 4) -> Path:
    """Draw ``rows * cols`` tracks of a generated batch (:func:`jaxrace.trackgen.generate_batch` with its info;
    leaves (B, n)) with their edges and primitive counts, like the paper's Fig. 4."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrace.trackgen import PRIMITIVES

    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.8 * rows))
    for i, ax in enumerate(np.ravel(axes)):
        t = jax.tree_util.tree_map(lambda v, i=i: v[i], tracks)
        (xl, yl), (xr, yr) = edges(t)
        tn = t.to_numpy()
        ax.fill(np.concatenate([xl, xr[::-1]]), np.concatenate([yl, yr[::-1]]), color="0.85", lw=0)
        ax.plot(xl, yl, "k-", lw=0.8)
        ax.plot(xr, yr, "k-", lw=0.8)
        ax.plot(tn.x, tn.y, "--", color="tab:red", lw=0.5)
        ax.plot(tn.x[0], tn.y[0], "o", color="tab:green", ms=4)
        counts = np.asarray(info["primitive_counts"][i])
        names = [f"{PRIMITIVES[k]}x{c}" if c > 1 else PRIMITIVES[k] for k, c in enumerate(counts) if c > 0]
        tag = " [fallback]" if bool(info["fallback"][i]) else ""
        half = (len(names) + 1) // 2
        lines = [", ".join(names[:half]), ", ".join(names[half:])]
        ax.set_title(",\n".join(line for line in lines if line) + tag, fontsize=8)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
    fig.suptitle("Procedurally generated training tracks (green dot: start)", fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
