"""``python -m benchmarks.sensitivity``: how far a millimetre carries in each world.

A policy learns what a reference does from the duels that follow it. If a change of the reference too small to
matter parts two duels by seconds, one episode's return says nothing about the action and a handful of starts
says nothing about a controller. This measures that, in the training world (the JAX env, any variant of it by
``--env FIELD=VALUE``) and in the evaluation world (the exact IPOPT MPCs of :mod:`eval.closed_loop` and eval's
opponent), from the same start states: each segment's nominal start and ``starts - 1`` seeded perturbations of
it (:func:`eval.starts.draw`, the starts ``python -m eval --starts K`` runs).

From each start both worlds run two duels for ``duration`` seconds, without termination (as eval runs): the
benchmark (J_ref off) and the *probe*, a constant random residual action with the gate just open (the
lookahead's ``jitter`` candidate, :func:`train.lookahead.fixed_actions`: J_ref at ``jitter_gate`` = 0.003 of
its weight, which moves the ego's line by about a millimetre in the first second). The IPOPT world runs
without the real-time bound by default (``--solve-limit-ms 5000``), so both of its duels are deterministic and
differ by the probe alone. With ``--probe start`` the probe is the benchmark itself from a start whose ego sits a
millimetre further left (:func:`offset_starts`): what grows is then each loop's own amplification of a
difference, free of how strongly the loop answers a reference. Per world, over the starts (:func:`compare`):

* **divergence** — the distance between the two duels' ego positions at equal times: its median over the
  starts at :data:`TIMES_S`, the share of starts and the median time at which it first exceeds 1 cm and 1 m,
  and the e-folding time of the median curve between those two levels (how fast the world amplifies a
  difference; the smaller, the more chaotic);
* **along the track and across it** (with the track): the same median split into the difference of the two
  egos' arc lengths ``|s_probe - s_bench|`` (one car ahead of the other on the same line: a time shift, which
  no racing loop restores, since a car a metre behind has no reason to catch up) and of their lateral
  offsets ``|d_probe - d_bench|`` (the two lines part), and the e-folding time of each from 1 cm to 1 m;
* **outcome** — the change of the overtake time (:func:`jaxrace.metrics.overtake_time`, censored at the
  window): mean and median of its absolute value, the share of starts changed by more than 0.5 s and by more
  than 2 s (with a 95 % Wilson interval), and the probe's mean over the benchmark's;
* the starts with a contact in either duel.

Writes ``OUT`` (JSON), the markdown table beside it (``.md``) and the divergence curves of both worlds
(``.png``). Measured figures: docs/results.md, "How far a millimetre carries".
"""

from __future__ import annotations

import math
import time

import numpy as np

from eval.stats import wilson

PROG = "python -m benchmarks.sensitivity"
WORLDS = ("jax", "ipopt")
PROBES = ("reference", "start")
#: Times at which the divergence's median is reported [s].
TIMES_S = (1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0)
#: The two divergence levels between which the e-folding time is measured [m].
LEVELS_M = (0.01, 1.0)


def _first_crossing(curve: np.ndarray, level: float, dt: float) -> float:
    """The first time [s] at which ``curve`` (T+1,) exceeds ``level`` (inf if never)."""
    above = np.flatnonzero(curve > level)
    return float(above[0] * dt) if above.size else math.inf


def _efold(curve: np.ndarray, dt: float):
    """The e-folding time [s] of ``curve`` between the two :data:`LEVELS_M` (None if it never reaches the
    upper one after the lower)."""
    t_lo, t_hi = (_first_crossing(curve, level, dt) for level in LEVELS_M)
    if math.isfinite(t_hi) and t_hi > t_lo:
        return (t_hi - t_lo) / math.log(LEVELS_M[1] / LEVELS_M[0])
    return None


def frenet_split(track, xy_b: np.ndarray, xy_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(|ds|, |dd|)`` (S, T+1): the arc-length and lateral-offset differences [m] of the probe's ego
    positions ``xy_p`` from the benchmark's ``xy_b`` (S, T+1, 2), both projected onto ``track``'s centre line
    (:func:`jaxrace.track.cartesian_to_frenet`, a global search; arc lengths wrapped on a closed track)."""
    from jaxrace import track as track_lib

    def frenet(xy):
        s, d = track_lib.cartesian_to_frenet(track, xy[..., 0], xy[..., 1], None, None)
        return np.asarray(s, np.float64), np.asarray(d, np.float64)

    (s_b, d_b), (s_p, d_p) = frenet(xy_b), frenet(xy_p)
    ds = np.abs(np.asarray(track_lib.delta_s(track, s_p, s_b), np.float64))
    return ds, np.abs(d_p - d_b)


def compare(bench: dict, probe: dict, dt: float, window_s: float, track=None) -> dict:
    """The figures of one world (module docstring) from its runs ``bench`` and ``probe``: dicts of ``xy``
    (S, T+1, 2) ego positions [m], ``rel`` (S, T+1) the opponent's progress over the ego's [m] and ``contact``
    (S, T) bool, per start ``S``, at the control step ``dt`` [s] over ``window_s`` [s]. With ``track`` the
    divergence is also split along and across it (:func:`frenet_split`)."""
    from jaxrace import metrics

    xy_b, xy_p = np.asarray(bench["xy"], np.float64), np.asarray(probe["xy"], np.float64)
    if xy_b.shape != xy_p.shape or xy_b.ndim != 3:
        raise ValueError(f"compare: xy shapes {xy_b.shape} and {xy_p.shape}: expected two equal (S, T+1, 2)")
    dist = np.linalg.norm(xy_p - xy_b, axis=-1)  # (S, T+1)
    n, steps = dist.shape[0], dist.shape[1] - 1
    median = np.median(dist, axis=0)
    at = {f"{t:g}": float(median[round(t / dt)]) for t in TIMES_S if round(t / dt) <= steps}
    crossings = {}
    for level in LEVELS_M:
        first = np.array([_first_crossing(d, level, dt) for d in dist])
        hit = np.isfinite(first)
        crossings[f"{level:g}"] = {
            "share": float(hit.mean()),
            "median_time_s": float(np.median(first[hit])) if hit.any() else None,
        }
    i1, i5 = round(1.0 / dt), round(5.0 / dt)
    growth = (
        float(np.median(dist[:, i5] / np.maximum(dist[:, i1], 1e-12))) if i5 <= steps else None
    )  # per start, so that the worlds' different first responses to the probe cancel
    efold = _efold(median, dt)
    split = {}
    if track is not None:
        for name, part in zip(("along", "across"), frenet_split(track, xy_b, xy_p)):
            med = np.median(part, axis=0)
            split[name] = {
                "median_m": {k: float(med[round(float(k) / dt)]) for k in at},
                "efold_time_s": _efold(med, dt),
                "median_curve_m": med.tolist(),
            }

    ot = {
        name: np.array(
            [metrics.overtake_time(np.asarray(r, np.float64), dt, window=window_s) for r in runs["rel"]]
        )
        for name, runs in (("benchmark", bench), ("probe", probe))
    }
    change = np.abs(ot["probe"] - ot["benchmark"])
    k2 = int(np.sum(change > 2.0))
    contact = np.asarray(bench["contact"]).any(axis=1) | np.asarray(probe["contact"]).any(axis=1)
    return {
        "starts": int(n),
        "divergence_median_m": at,
        "divergence_crossing": crossings,
        "efold_time_s": efold,
        "growth_1s_to_5s": growth,
        **({"split": split} if split else {}),
        "overtake_time_s": {k: v.tolist() for k, v in ot.items()},
        "mean_overtake_time_s": {k: float(v.mean()) for k, v in ot.items()},
        "probe_over_benchmark": float(ot["probe"].mean() / ot["benchmark"].mean()),
        "overtake_change_s": {
            "mean_abs": float(change.mean()),
            "median_abs": float(np.median(change)),
            "share_over_0.5": float(np.mean(change > 0.5)),
            "share_over_2": k2 / n,
            "share_over_2_ci95": list(wilson(k2, n)),
            "identical_share": float(np.mean(change < 1e-6)),
        },
        "starts_with_contact": int(contact.sum()),
        "divergence_median_curve_m": median.tolist(),
    }


def eval_starts(track64, track_name: str, segments, starts: int, seed: int, vp_ego, vp_opp, nominal=None):
    """``(keys, x_ego, x_opp, configs)``: per (segment, start index) key the two cars' start states (8,) and the
    :class:`eval.closed_loop.StartConfig` that made them, as ``python -m eval --starts`` draws them (around
    ``nominal``, default eval's nominal start)."""
    from eval import closed_loop
    from eval import starts as starts_lib
    from jaxrace import trackio

    segs = {int(g.id): g for g in trackio.segments_for(track_name, track64)[0]}
    ids = sorted(segs) if segments is None else list(segments)
    unknown = [g for g in ids if g not in segs]
    if unknown:
        raise ValueError(f"segments {unknown} are not segments of {track_name!r} (it has {sorted(segs)})")
    keys, xe, xo, cfgs = [], [], [], []
    for gid in ids:
        for k in range(starts):
            cfg = starts_lib.draw(seed, gid, k, nominal)
            e, o = closed_loop.start_states(track64, segs[gid].start_s, vp_ego, vp_opp, cfg)
            keys.append((gid, k))
            xe.append(np.asarray(e))
            xo.append(np.asarray(o))
            cfgs.append((segs[gid].start_s, cfg))
    return keys, np.stack(xe), np.stack(xo), cfgs


def offset_starts(track64, start_cfgs, x_ego, vp_ego, vp_opp, offset_m: float):
    """The start probe's starts: ``(x_ego_probe, probe_cfgs)``, each start configuration with the ego
    ``offset_m`` further left (:attr:`eval.closed_loop.StartConfig.ego_offset_m`) and the ego's state from it.
    Refuses a start where the edge margin clips the offset (the probe would not differ there)."""
    import dataclasses

    from eval import closed_loop

    xs, cfgs = [], []
    for (start_s, cfg), x in zip(start_cfgs, x_ego):
        moved = dataclasses.replace(cfg, ego_offset_m=cfg.ego_offset_m + offset_m)
        xp = np.asarray(closed_loop.start_states(track64, start_s, vp_ego, vp_opp, moved)[0])
        shift = float(np.linalg.norm(xp[:2] - np.asarray(x)[:2]))
        if not 0.5 * offset_m < shift < 1.5 * offset_m:
            raise ValueError(
                f"the start at s = {start_s:.1f} m moves the ego by {shift:.2e} m for an offset of {offset_m:.2e} m "
                "(the edge margin clips it): expected the offset itself"
            )
        xs.append(xp)
        cfgs.append((start_s, moved))
    return np.stack(xs), cfgs


def probe_action(env_cfg, seed: int) -> np.ndarray:
    """The probe (module docstring): the lookahead's ``jitter`` candidate of ``seed``."""
    from train import lookahead

    return lookahead.fixed_actions(
        env_cfg, ("benchmark", "jitter"), lookahead.LookaheadConfig(jitter_seed=seed)
    )[1]


def jax_world(env_cfg, track64, x_ego, x_opp, action, steps: int, solve_fn=None, x_ego_probe=None) -> dict:
    """The benchmark's and the probe's duels from every start in the JAX env (``env_cfg``), one vmapped
    rollout of ``steps`` control steps without termination: ``{"benchmark"|"probe": {"xy", "rel", "contact"}}``
    (:func:`benchmarks.duel_worlds.jax_runs`). The probe plays ``action`` with the gate open or, given
    ``x_ego_probe`` (the ego's perturbed start states), the benchmark from those starts."""
    from benchmarks import duel_worlds

    n = len(x_ego)
    zero = np.zeros_like(np.asarray(action, np.float32))
    if x_ego_probe is None:
        xe_probe, a_probe, gate_probe = x_ego, action, 1.0
    else:
        xe_probe, a_probe, gate_probe = np.asarray(x_ego_probe), zero, 0.0
    runs = duel_worlds.jax_runs(
        track64,
        np.concatenate([x_ego, xe_probe]),
        np.concatenate([x_opp, x_opp]),
        np.stack([zero] * n + [a_probe] * n),
        np.array([0.0] * n + [gate_probe] * n, np.float32),
        steps,
        solve_fn=solve_fn,
        env_cfg=env_cfg,
    )
    return {
        name: {k: v[sl] for k, v in runs.items()}
        for name, sl in (("benchmark", slice(0, n)), ("probe", slice(n, 2 * n)))
    }


def ipopt_world(cars, start_cfgs, action, duration_s: float, progress=None, probe_cfgs=None) -> dict:
    """The same two duels from every start in the evaluation world (:func:`eval.closed_loop.run_duel`, the
    probe through :class:`eval.controllers.FixedAction`, or, given ``probe_cfgs`` (the perturbed
    ``(start_s, StartConfig)`` of every start, :func:`offset_starts`), the benchmark from those)."""
    from benchmarks import common
    from eval import closed_loop
    from eval import controllers as controllers_lib
    from jaxrace import metrics

    sim = closed_loop.SimConfig(duration_s=duration_s)
    out = {name: {"xy": [], "rel": [], "contact": []} for name in ("benchmark", "probe")}
    probe_cfgs = [None] * len(start_cfgs) if probe_cfgs is None else probe_cfgs
    for (start_s, cfg), cfg_probe in zip(start_cfgs, probe_cfgs):
        for name in ("benchmark", "probe"):
            with common.x64():
                ctrl = (
                    closed_loop.make_controller("benchmark", cars)
                    if name == "benchmark" or cfg_probe is not None
                    else controllers_lib.FixedAction(
                        "probe", cars.track, cars.vp_ego, cars.cfg_ego, action=action
                    )
                )
                run_cfg = cfg if name == "benchmark" or cfg_probe is None else cfg_probe[1]
                rec = closed_loop.run_duel(cars, ctrl, start_s, sim, run_cfg)
                contact = metrics.body_overlap(rec["x_ego"][1:], rec["x_opp"][1:], cars.vp_ego, cars.vp_opp)
            out[name]["xy"].append(np.asarray(rec["x_ego"])[:, :2])
            out[name]["rel"].append(np.asarray(rec["s_opp"]) - np.asarray(rec["s_ego"]))
            out[name]["contact"].append(np.asarray(contact, bool))
            if progress is not None:
                progress()
    return {name: {k: np.stack(v) for k, v in d.items()} for name, d in out.items()}


def table(result: dict) -> str:
    """The markdown table of a result of :func:`main`."""
    lines = [
        f"# How far a millimetre carries: {result['track']}, {result['starts']} starts per segment, "
        f"{result['duration_s']:g} s",
        "",
        "| world | divergence at 1 / 2 / 5 s [m] (median) | time to 1 cm / 1 m [s] (median) | e-folding time [s] "
        "| growth 1 s → 5 s "
        "| mean OT bench. / probe [s] | mean abs. OT change [s] | changed > 0.5 s | changed > 2 s [95 % CI] "
        "| starts with contact |",
        "| --- | --- | --- | ---: | ---: | --- | ---: | ---: | --- | ---: |",
    ]
    for world in WORLDS:
        r = result["worlds"].get(world)
        if r is None:
            continue
        dv = r["divergence_median_m"]
        cr = r["divergence_crossing"]
        ch = r["overtake_change_s"]
        lo, hi = ch["share_over_2_ci95"]
        efold = "—" if r["efold_time_s"] is None else f"{r['efold_time_s']:.2f}"
        growth = "—" if r["growth_1s_to_5s"] is None else f"{r['growth_1s_to_5s']:.3g}x"
        cross = " / ".join(
            "—" if cr[f"{lv:g}"]["median_time_s"] is None else f"{cr[f'{lv:g}']['median_time_s']:.1f}"
            for lv in LEVELS_M
        )
        div = " / ".join(f"{dv[k]:.3g}" if k in dv else "—" for k in ("1", "2", "5"))
        mot = r["mean_overtake_time_s"]
        lines.append(
            f"| {world} | {div} | {cross} | {efold} | {growth} | {mot['benchmark']:.2f} / {mot['probe']:.2f} | "
            f"{ch['mean_abs']:.2f} | {100 * ch['share_over_0.5']:.0f} % | {100 * ch['share_over_2']:.0f} % "
            f"[{100 * lo:.0f}, {100 * hi:.0f}] | {r['starts_with_contact']} |"
        )
    split = [(w, result["worlds"][w]["split"]) for w in WORLDS if "split" in result["worlds"].get(w, {})]
    if split:
        lines += [
            "",
            "| world | along the track at 1 / 2 / 5 s [m] | across it at 1 / 2 / 5 s [m] | e-folding along / across [s] |",
            "| --- | --- | --- | --- |",
        ]
        for world, sp in split:
            parts = [
                " / ".join(
                    f"{sp[n]['median_m'][k]:.3g}" if k in sp[n]["median_m"] else "—" for k in ("1", "2", "5")
                )
                for n in ("along", "across")
            ]
            ef = " / ".join(
                "—" if sp[n]["efold_time_s"] is None else f"{sp[n]['efold_time_s']:.2f}"
                for n in ("along", "across")
            )
            lines.append(f"| {world} | {parts[0]} | {parts[1]} | {ef} |")
    if result.get("probe") == "start":
        probe = (
            f"Probe: the benchmark from the same starts with the ego {1e3 * result['start_offset_m']:g} mm "
            "further left"
        )
    else:
        probe = (
            f"Probe: a constant random residual action with J_ref at {result['probe_gate']:g} of its weight "
            f"(seed {result['probe_seed']}), against the benchmark from the same starts"
        )
    lines += [
        "",
        probe
        + "; OT: the overtake time, censored at the window. JAX world overrides: "
        + (", ".join(result["env_overrides"]) or "none")
        + f"; IPOPT world bound {result['solve_limit_ms']:g} ms per solve.",
    ]
    return "\n".join(lines) + "\n"


def plot(result: dict, path) -> None:
    """The median divergence against time in each world (log scale), written atomically to ``path``."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxrace import cli

    fig, ax = plt.subplots(figsize=(7, 4))
    for world, r in result["worlds"].items():
        curve = np.asarray(r["divergence_median_curve_m"])
        t = np.arange(len(curve)) * result["dt"]
        efold = "—" if r["efold_time_s"] is None else f"{r['efold_time_s']:.2f} s"
        ax.semilogy(t[1:], np.maximum(curve[1:], 1e-6), label=f"{world} (e-folding time {efold})")
    for level in LEVELS_M:
        ax.axhline(level, color="0.7", lw=0.8, ls=":")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ego distance, probe to benchmark [m]")
    ax.set_title(
        f"How far a millimetre carries: median over {result['runs_per_world']} starts, {result['track']}"
    )
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    cli.atomic_write(path, buf.getvalue())


def main(argv=None) -> int:
    """``python -m benchmarks.sensitivity`` (module docstring)."""
    import argparse
    import json
    import os
    import sys

    from jaxrace import cli

    p = argparse.ArgumentParser(
        prog=PROG,
        description="How far a millimetre's change of reference carries in the training (JAX) and the "
        "evaluation (IPOPT) world, from eval's start states.",
    )
    p.add_argument(
        "--track", default="thunderhill_west", help="a shipped circuit's name or a TUMFTM CSV path"
    )
    p.add_argument("--segments", default="1-9", help="segment ids (1-9, 1,3,5 or all)")
    p.add_argument("--starts", type=int, default=3, help="starts per segment, as python -m eval --starts")
    p.add_argument("--seed", type=int, default=0, help="the perturbed starts' seed, as python -m eval --seed")
    p.add_argument(
        "--gap",
        type=float,
        default=None,
        help="the ego's nominal lead over the opponent at the start [m] (default eval's, 15); 150 leaves each "
        "car alone for the first ~10 s, which measures each world's ego loop by itself",
    )
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per duel [s]")
    p.add_argument(
        "--probe",
        choices=PROBES,
        default="reference",
        help="reference: the lookahead's jitter action (J_ref at 0.003 of its weight); start: the benchmark "
        "itself from a start whose ego is --start-offset-mm further left (each loop's own amplification, free "
        "of how strongly it answers a reference)",
    )
    p.add_argument(
        "--start-offset-mm", type=float, default=1.0, help="the start probe's lateral offset of the ego [mm]"
    )
    p.add_argument("--probe-seed", type=int, default=1, help="seed of the probe's random residual")
    p.add_argument("--worlds", default="jax,ipopt", help="comma-separated, of jax and ipopt")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="replace a field of the JAX world's env config (dotted, as python -m train.score --env); repeatable",
    )
    p.add_argument(
        "--solve-limit-ms",
        type=float,
        default=5000.0,
        help="CPU bound of each IPOPT solve [ms]; the default lifts the real-time bound so both duels are "
        "deterministic",
    )
    p.add_argument(
        "--out",
        default="results/sensitivity/sensitivity.json",
        help="the JSON result; .md and .png go beside it",
    )
    args = p.parse_args(argv)

    def body() -> int:
        worlds = [w.strip() for w in args.worlds.split(",") if w.strip()]
        if not worlds or any(w not in WORLDS for w in worlds):
            raise cli.UsageError(f"--worlds {args.worlds!r}: expected some of {', '.join(WORLDS)}")
        if args.starts < 1:
            raise cli.UsageError(f"--starts {args.starts}: expected >= 1")
        if not 0 < args.duration <= 60:
            raise cli.UsageError(f"--duration {args.duration}: expected 0 < seconds <= 60")
        if args.gap is not None and not 5.0 <= args.gap <= 500.0:
            raise cli.UsageError(f"--gap {args.gap}: expected 5 <= metres <= 500")
        if not 0 < args.start_offset_mm <= 100:
            raise cli.UsageError(f"--start-offset-mm {args.start_offset_mm}: expected 0 < mm <= 100")
        if args.solve_limit_ms <= 0:
            raise cli.UsageError(f"--solve-limit-ms {args.solve_limit_ms}: expected > 0")
        cli.check_out_file(args.out, "--out")
        from benchmarks import common
        from eval import closed_loop
        from jaxrace import env as env_lib
        from jaxrace import jitcache, trackio
        from train import lookahead
        from train import score as score_lib

        try:
            env_cfg = score_lib.env_overrides(env_lib.EnvConfig(), args.env)
        except (ValueError, TypeError) as e:
            raise cli.UsageError(str(e)) from None
        try:
            with common.x64():
                track64 = trackio.load(args.track)
        except (OSError, ValueError) as e:
            raise cli.UsageError(f"--track {args.track!r}: {e}") from None
        from eval import __main__ as eval_main

        sim = closed_loop.SimConfig(duration_s=args.duration)
        available = [int(g.id) for g in trackio.segments_for(args.track, track64)[0]]
        segments = eval_main.parse_segments(args.segments, available)  # the ids python -m eval would run
        with common.x64():
            nominal = (
                closed_loop.StartConfig() if args.gap is None else closed_loop.StartConfig(gap_m=args.gap)
            )
            keys, xe, xo, cfgs = eval_starts(
                track64,
                args.track,
                segments,
                args.starts,
                args.seed,
                env_cfg.ego_vehicle,
                env_cfg.opp_vehicle,
                nominal,
            )
        action = probe_action(env_cfg, args.probe_seed)
        xe_probe = cfgs_probe = None
        if args.probe == "start":
            with common.x64():
                try:
                    xe_probe, cfgs_probe = offset_starts(
                        track64,
                        cfgs,
                        xe,
                        env_cfg.ego_vehicle,
                        env_cfg.opp_vehicle,
                        1e-3 * args.start_offset_mm,
                    )
                except ValueError as e:
                    raise cli.UsageError(f"--start-offset-mm {args.start_offset_mm:g}: {e}") from None
        jitcache.enable("")
        result = {
            "track": args.track,
            "segments": sorted({k[0] for k in keys}),
            "starts": args.starts,
            "runs_per_world": len(keys),
            "seed": args.seed,
            "gap_m": closed_loop.StartConfig().gap_m if args.gap is None else args.gap,
            "duration_s": args.duration,
            "dt": sim.dt,
            "probe": args.probe,
            "start_offset_m": 1e-3 * args.start_offset_mm if args.probe == "start" else None,
            "probe_seed": args.probe_seed,
            "probe_gate": lookahead.LookaheadConfig().jitter_gate,
            "probe_action": np.asarray(action).tolist(),
            "env_overrides": list(args.env),
            "solve_limit_ms": args.solve_limit_ms,
            "keys": [list(k) for k in keys],
            "worlds": {},
            "wall_s": {},
        }
        for world in worlds:
            t0 = time.time()
            if world == "jax":
                runs = jax_world(env_cfg, track64, xe, xo, action, sim.steps, x_ego_probe=xe_probe)
            else:
                from tqdm import tqdm

                with common.x64():
                    cars = closed_loop.build_cars(track64, closed_loop.solver_options(args.solve_limit_ms))
                with tqdm(total=2 * len(cfgs), desc="ipopt duels", unit="duel", file=sys.stderr) as bar:
                    runs = ipopt_world(
                        cars, cfgs, action, args.duration, progress=bar.update, probe_cfgs=cfgs_probe
                    )
            with common.x64():
                result["worlds"][world] = compare(
                    runs["benchmark"], runs["probe"], sim.dt, args.duration, track=track64
                )
            result["wall_s"][world] = round(time.time() - t0, 1)
            print(f"{world}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
        md = table(result)
        stem = os.path.splitext(args.out)[0]
        cli.atomic_write(args.out, json.dumps(result, indent=1) + "\n")
        cli.atomic_write(stem + ".md", md)
        plot(result, stem + ".png")
        print(md)
        return 0

    return cli.run_main(PROG, body)


if __name__ == "__main__":
    raise SystemExit(main())
