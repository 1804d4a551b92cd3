"""``python -m eval.lookahead``: how much a reference can win against eval's opponent, with the exact MPC.

A learned strategic layer can beat the benchmark in ``eval`` only if some reference that the mapping can
express defends better than the plain MPC from the states eval's duels pass through. This command measures that
headroom with eval's own closed loop as the model (both cars' CasADi/IPOPT MPCs, eval's plant, its opponent with
its passing candidates): a one-step policy improvement over the benchmark by rollouts, the same search as the
training world's :mod:`train.lookahead`.

Every ``every`` control steps the duel (a :class:`eval.closed_loop.Duel`) branches into the ``K`` candidates of
a set (:data:`jaxrace.scripted.CANDIDATES`; index 0 is always ``benchmark``). Branch ``k`` plays candidate
``k`` for ``every`` steps and the benchmark for the rest of ``horizon`` steps and is valued by what the metric
counts::

    V_k = T_pass                                            if the opponent has passed (the metric's rule)
          t_end + lead_value * lead(t_end)                  otherwise
          - contact_penalty_s * (contact states in the branch) - off_track_penalty_s * (off-track states)

(``T_pass`` the overtake time of :func:`jaxrace.metrics.overtake_time` on the record so far, ``t_end`` the
branch's last time, ``lead`` the ego's lead [m]). The duel then continues from the state the best branch reached
after its ``every`` played steps (the benchmark on ties): the played duel is "at every decision, play the
candidate whose rollout did best", whatever the solvers' timing did inside it. The run stops once the pass is
confirmed.

What it measures. The loop is deterministic when the solvers' time bound is lifted (``--solve-limit-ms``, a
large default here), and then a set of one candidate (``benchmark``) is the benchmark's own duel bit for bit.
The lookahead is an upper bound on what a policy choosing among the same candidates could do; part of its gain
can be the duel's chaos. The ``jitterN`` set (the benchmark and N random offsets at J_ref's weight times
``jitter_gate``, moving the ego by about a millimetre) measures that part: a candidate set whose lookahead beats
the jitter set's by more than the intervals is headroom a policy could learn, one that does not says the
mapping's references do not defend against eval's opponent whatever the learner.

Outputs (``--out``): ``results.json`` (every run: overtake time, contacts, off-track states, the candidates
chosen, every decision's branch values), ``decisions.csv``, ``table.md`` (per set: mean overtake time, the
ratio to the benchmark over the same starts with its 95 % bootstrap interval, contacts, choices) and
``overtake_times.png`` (every run's overtake time by segment, the benchmark's beside each set's).
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures as futures
import csv
import dataclasses
import io
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from jaxrace import cli, metrics, scripted

PROG = "python -m eval.lookahead"
TOOL = "eval.lookahead"


@dataclasses.dataclass(frozen=True)
class LookaheadConfig(scripted.LookaheadConfig):
    """The search's constants: :class:`jaxrace.scripted.LookaheadConfig`'s (``every``, ``horizon``,
    ``lead_value``, ``jitter_gate``, ``jitter_seed``; a shorter default horizon, eval's steps being costly) and the
    penalties of a branch's value.

    Attributes:
      contact_penalty_s: value lost per state of a branch with the two bodies in contact
        (:func:`jaxrace.metrics.body_overlap`) [s].
      off_track_penalty_s: value lost per state of a branch with the ego off the track [s].
    """

    horizon: int = 20
    contact_penalty_s: float = 20.0
    off_track_penalty_s: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        for name in ("contact_penalty_s", "off_track_penalty_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"LookaheadConfig.{name} must be >= 0 s, got {getattr(self, name)}")


def make_candidates(
    names, cars, ref_cfg, lcfg: LookaheadConfig, policy_path: str | None = None, s_origin=0.0
):
    """The :mod:`eval.controllers` objects of candidate ``names`` for the ego of ``cars``, in the mapping
    ``ref_cfg``: ``benchmark`` (no points), the constant actions of :data:`jaxrace.scripted.FIXED` and the
    ``jitter`` offsets (:func:`jaxrace.scripted.candidate_actions`), the scripted ``block`` and ``hold_inside``,
    and ``policy`` (the policy file's action)."""
    from eval import controllers

    acts = scripted.candidate_actions(cars.cfg_ego, ref_cfg, names, lcfg.jitter_gate, lcfg.jitter_seed)
    out = []
    for name, a in zip(names, acts):
        if name == "benchmark":
            out.append(controllers.Benchmark())
        elif name in scripted.FIXED or name == "jitter":
            out.append(controllers.FixedAction(name, cars.track, cars.vp_ego, cars.cfg_ego, a, ref_cfg))
        elif name in scripted.LOOKAHEAD_SCRIPTED:
            out.append(controllers.Scripted(name, cars.track, cars.vp_ego, cars.cfg_ego, ref_cfg))
        elif name == "policy":
            if policy_path is None:
                raise ValueError("candidate 'policy' needs a policy file")
            out.append(controllers.Proposed(cars.track, cars.vp_ego, cars.cfg_ego, policy_path, s_origin))
        else:
            raise ValueError(f"unknown candidate {name!r}; expected one of {', '.join(scripted.CANDIDATES)}")
    return out


def passed_at(duel, mcfg: metrics.MetricConfig | None = None) -> float:
    """The overtake time of the record so far [s] (``inf`` while no pass is confirmed)."""
    rel = np.asarray(duel.rec["s_opp"]) - np.asarray(duel.rec["s_ego"])
    return metrics.overtake_time(rel, duel.sim.dt, mcfg or metrics.MetricConfig(), window=float("inf"))


def branch_value(duel, t0: int, lcfg: LookaheadConfig, mcfg: metrics.MetricConfig | None = None):
    """``V`` of a branch that started at step ``t0`` and ends at ``duel``'s state (module docstring), and its
    contact and off-track state counts."""
    cars, mcfg = duel.cars, mcfg or metrics.MetricConfig()
    x_e = np.asarray(duel.rec["x_ego"][t0 + 1 :])
    x_o = np.asarray(duel.rec["x_opp"][t0 + 1 :])
    contacts = int(np.sum(metrics.body_overlap(x_e, x_o, cars.vp_ego, cars.vp_opp, mcfg.collision_inflation)))
    off = int(
        np.sum(
            metrics.off_track(
                np.asarray(duel.rec["d_ego"][t0 + 1 :]),
                np.asarray(duel.rec["wl_ego"][t0 + 1 :]),
                np.asarray(duel.rec["wr_ego"][t0 + 1 :]),
            )
        )
    )
    ot = passed_at(duel, mcfg)
    v = ot if np.isfinite(ot) else duel.t * duel.sim.dt + lcfg.lead_value * duel.lead_m
    return float(v - lcfg.contact_penalty_s * contacts - lcfg.off_track_penalty_s * off), contacts, off


def run(cars, start_s: float, names, ctrls, sim, start, lcfg: LookaheadConfig, progress=None) -> dict:
    """One lookahead duel from ``start_s`` over the candidates ``ctrls`` (named ``names``, ``benchmark``
    first). Returns the played record (:meth:`eval.closed_loop.Duel.record`) and the decisions
    ``[{"t", "values", "contacts", "choice"}]``."""
    from eval import closed_loop

    duel = closed_loop.Duel(cars, start_s, sim, start)
    bench = ctrls[0]
    decisions = []
    while duel.t < sim.steps and not np.isfinite(passed_at(duel)):
        t0 = duel.t
        if len(ctrls) == 1:
            duel.step(bench)
            if progress is not None:
                progress(duel.t)
            continue
        values, contacts, played = [], [], []
        for ctrl in ctrls:
            b = duel.fork()
            snap = None
            for i in range(lcfg.horizon):
                if b.t >= sim.steps:
                    break
                b.step(ctrl if i < lcfg.every else bench)
                if i == lcfg.every - 1:
                    snap = b.fork() if lcfg.horizon > lcfg.every else b
            v, c, _ = branch_value(b, t0, lcfg)
            values.append(v)
            contacts.append(c)
            played.append(snap if snap is not None else b)
        k = int(np.argmax(values))  # the first maximum: the benchmark on ties
        decisions.append({"t": t0, "values": values, "contacts": contacts, "choice": names[k]})
        duel = played[k]
        if progress is not None:
            progress(duel.t)
    return {"record": duel.record(), "decisions": decisions}


# --------------------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------------------

WORKER = {}


def _init_worker(track_name: str, solve_limit_ms: float):
    from eval import closed_loop

    closed_loop.init_worker(track_name, solve_limit_ms)
    WORKER["cars"] = closed_loop.WORKER_STATE["cars"]
    WORKER["segments"] = closed_loop.WORKER_STATE["segments"]


def _task(task: dict, progress=None) -> dict:
    from eval import closed_loop
    from jaxrace import policy as policy_lib

    cars, seg = WORKER["cars"], WORKER["segments"][task["segment"]]
    lcfg = LookaheadConfig(**task["lookahead"])
    ref_cfg = policy_lib.load(task["policy"], mpc_cfg=cars.cfg_ego).ref_config
    names = tuple(task["names"])
    ctrls = make_candidates(names, cars, ref_cfg, lcfg, task["policy"], s_origin=seg.start_s)
    sim = closed_loop.SimConfig(duration_s=task["duration"])
    start = closed_loop.StartConfig(**task["start_config"])
    t0 = time.perf_counter()
    out = run(cars, seg.start_s, names, ctrls, sim, start, lcfg, progress)
    rec = out["record"]
    s = closed_loop.summarize(rec, cars, sim)
    chosen = collections.Counter(d["choice"] for d in out["decisions"])
    return {
        "segment": task["segment"],
        "start": task["start"],
        "controller": task["controller"],
        "overtake_time_s": s["overtake_time_s"],
        "overtaken": s["overtaken"],
        "collisions": s["collisions"],
        "collisions_ego_fault": s["collisions_ego_fault"],
        "off_track_steps": s["off_track_steps"],
        "steps": int(len(rec["fallback_ego"])),
        "fallbacks": s["fallbacks"],
        "partial": int(np.sum(rec["partial_ego"])),
        "chosen": dict(chosen),
        "decisions": out["decisions"],
        "wall_s": time.perf_counter() - t0,
    }


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__.split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--segments", default="1-9", help="segment ids, e.g. 1-9 or 5,6,7, or all")
    p.add_argument(
        "--starts", type=int, default=1, help="starts per segment (eval.starts), the same for every set"
    )
    p.add_argument(
        "--sets",
        default="default;jitter5",
        help="candidate sets separated by ';' (each 'default', 'jitterN' or comma-separated names of "
        f"{', '.join(scripted.CANDIDATES)}); the benchmark alone always runs too",
    )
    p.add_argument("--every", type=int, default=LookaheadConfig.every, help="steps a candidate is played")
    p.add_argument("--horizon", type=int, default=LookaheadConfig.horizon, help="steps of a branch")
    p.add_argument(
        "--lead-value", type=float, default=LookaheadConfig.lead_value, help="value of a metre of lead [s/m]"
    )
    p.add_argument(
        "--contact-penalty-s",
        type=float,
        default=LookaheadConfig.contact_penalty_s,
        help="value lost per contact state [s]",
    )
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run [s]")
    p.add_argument("--track", default="thunderhill_west", help="a shipped circuit's name")
    p.add_argument("--policy", default=None, help="policy file (its mapping; the 'policy' candidate)")
    p.add_argument(
        "--solve-limit-ms",
        type=float,
        default=10_000.0,
        help="CPU bound of every solve [ms]; the large default makes the runs deterministic",
    )
    p.add_argument("--workers", type=int, default=1, help="runs in parallel processes")
    p.add_argument("--seed", type=int, default=0, help="selects the perturbed starts and the bootstrap")
    p.add_argument("--out", default="results/eval_lookahead", help="output folder (replaced atomically)")
    p.add_argument(
        "--force", action="store_true", help="replace an output folder another jaxrace command wrote"
    )
    return p


def _sets(text: str) -> dict[str, tuple[str, ...]]:
    out = {}
    for spec in (t.strip() for t in text.split(";")):
        if spec:
            try:
                out[f"lookahead[{spec}]"] = scripted.candidate_names(spec)
            except ValueError as e:
                raise cli.UsageError(f"--sets: {e}") from None
    if not out:
        raise cli.UsageError(f"--sets {text!r}: expected at least one candidate set")
    return out


def main(argv=None) -> int:
    command = None if argv is not None else [sys.executable, "-m", "eval.lookahead", *sys.argv[1:]]
    argv = sys.argv[1:] if argv is None else list(argv)
    ns = parser().parse_args(argv)
    try:
        sets = _sets(ns.sets)
        lcfg = LookaheadConfig(
            every=ns.every,
            horizon=ns.horizon,
            lead_value=ns.lead_value,
            contact_penalty_s=ns.contact_penalty_s,
        )
        if ns.starts < 1 or ns.workers < 1 or ns.duration <= 0 or ns.solve_limit_ms <= 0:
            raise cli.UsageError(
                f"--starts {ns.starts}, --workers {ns.workers}, --duration {ns.duration}, --solve-limit-ms "
                f"{ns.solve_limit_ms}: expected starts >= 1, workers >= 1, duration > 0, solve limit > 0"
            )
        out = cli.check_out_dir(ns.out, TOOL, force=ns.force)
    except (ValueError, cli.UsageError) as e:  # bad flags: before any work
        return cli.fail(PROG, str(e))

    def on_interrupt():
        from eval import __main__ as eval_main

        report = sys.modules.get("eval.report")
        if report is not None:  # the work ran in this process
            report.discard_pending()
        if cli.CHILD_PID is not None:
            eval_main._discard_child_output(out, cli.CHILD_PID)
        return f"nothing was written to {out} (an earlier result there is untouched)"

    return cli.run_main(PROG, lambda: _main(ns, sets, lcfg, out), on_interrupt=on_interrupt, command=command)


def _main(ns, sets: dict, lcfg: LookaheadConfig, out: Path) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    from eval import __main__ as eval_main
    from eval import registry, starts, stats
    from jaxrace import trackio

    policy = ns.policy or registry.DEFAULT_POLICY
    try:
        track = trackio.load(ns.track)
        segs, _ = trackio.segments_for(ns.track, track)
    except (trackio.TrackFileError, FileNotFoundError, OSError) as e:
        raise cli.UsageError(f"--track {ns.track!r}: {e}") from None
    seg_ids = eval_main.parse_segments(ns.segments, [g.id for g in segs])
    eval_main._check_policy_file(policy)  # its mapping is the candidates' (before any solver is built)
    runs_of = {"benchmark": ("benchmark",), **sets}
    tasks = [
        {
            "segment": g,
            "start": k,
            "start_config": dataclasses.asdict(starts.draw(ns.seed, g, k)),
            "controller": name,
            "names": list(names),
            "lookahead": dataclasses.asdict(lcfg),
            "duration": ns.duration,
            "policy": policy,
        }
        for g in seg_ids
        for k in range(ns.starts)
        for name, names in runs_of.items()
    ]
    t_start = time.perf_counter()
    bar = tqdm(total=len(tasks), unit="run", desc="eval.lookahead", dynamic_ncols=True, file=sys.stderr)
    results = []
    if ns.workers == 1:
        _init_worker(ns.track, ns.solve_limit_ms)
        for task in tasks:
            bar.set_postfix_str(f"seg {task['segment']} start {task['start']} {task['controller']}")
            results.append(_task(task))
            bar.update(1)
    else:
        ctx = multiprocessing.get_context("spawn")
        with futures.ProcessPoolExecutor(
            ns.workers, mp_context=ctx, initializer=_init_worker, initargs=(ns.track, ns.solve_limit_ms)
        ) as pool:
            for fut in futures.as_completed([pool.submit(_task, t) for t in tasks]):
                results.append(fut.result())
                bar.update(1)
    bar.close()
    results.sort(key=lambda r: (r["segment"], r["start"], list(runs_of).index(r["controller"])))
    summary = {
        "command": " ".join([PROG, *sys.argv[1:]]),
        "track": ns.track,
        "segments": seg_ids,
        "starts": ns.starts,
        "solve_limit_ms": ns.solve_limit_ms,
        "duration_s": ns.duration,
        "lookahead": dataclasses.asdict(lcfg),
        "sets": {k: list(v) for k, v in sets.items()},
        "policy": policy,
        "wall_s": time.perf_counter() - t_start,
        "by_set": {},
        "runs": results,
    }
    for name in sets:
        ps = stats.pairs(results, name)
        summary["by_set"][name] = {
            "all_runs": stats.paired_ratio(ps, ns.seed),
            "overtaken_segments": stats.paired_ratio([p for p in ps if p[1]["overtaken"]], ns.seed),
            "contact_runs": int(sum(a["collisions"] > 0 for a, _ in ps)),
            "off_track_steps": int(sum(a["off_track_steps"] for a, _ in ps)),
            "chosen": dict(sum((collections.Counter(a["chosen"]) for a, _ in ps), collections.Counter())),
        }
    _write(out, summary)
    print(_table(summary))
    print(f"wrote {out}/ in {summary['wall_s']:.0f} s")
    return 0


def _table(summary: dict) -> str:
    lines = [
        f"# Rollout lookahead with the exact MPC ({summary['track']}, segments {summary['segments']}, "
        f"{summary['starts']} start(s), every {summary['lookahead']['every']} / horizon "
        f"{summary['lookahead']['horizon']} steps, lead value {summary['lookahead']['lead_value']:g} s/m, solve bound "
        f"{summary['solve_limit_ms']:g} ms)",
        "",
        "| set | runs | overtake time [s] | benchmark [s] | ratio, all runs [95 %] | ratio, benchmark overtaken "
        "| runs with contact | off-track states | chosen |",
        "| --- | ---: | ---: | ---: | --- | --- | ---: | ---: | --- |",
    ]
    for name, b in summary["by_set"].items():
        a, o = b["all_runs"], b["overtaken_segments"]
        chosen = ", ".join(f"{k} {v}" for k, v in sorted(b["chosen"].items(), key=lambda kv: -kv[1]))
        lines.append(
            f"| {name} | {a['num_runs']} | {a['ot_mean_s']['controller']:.2f} | {a['ot_mean_s']['benchmark']:.2f} "
            f"| {a['mean']:.2f}x [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}] | {o['mean']:.2f}x "
            f"[{o['ci95'][0]:.2f}, {o['ci95'][1]:.2f}] ({o['num_runs']}) | {b['contact_runs']} "
            f"| {b['off_track_steps']} | {chosen} |"
        )
    lines += [
        "",
        "| segment | start | run | overtake time [s] | contacts | chosen |",
        "| ---: | ---: | --- | ---: | ---: | --- |",
    ]
    for r in summary["runs"]:
        chosen = ", ".join(f"{k} {v}" for k, v in sorted(r["chosen"].items(), key=lambda kv: -kv[1]))
        lines.append(
            f"| {r['segment']} | {r['start']} | {r['controller']} | {r['overtake_time_s']:.1f} "
            f"| {r['collisions']} | {chosen} |"
        )
    return "\n".join(lines) + "\n"


def _write(out: Path, summary: dict) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["segment", "start", "set", "t", "choice", "values", "contacts"])
    for r in summary["runs"]:
        for d in r["decisions"]:
            w.writerow(
                [r["segment"], r["start"], r["controller"], d["t"], d["choice"],
                 " ".join(f"{v:.3f}" for v in d["values"]), " ".join(str(c) for c in d["contacts"])]
            )  # fmt: skip
    from eval import report

    with report.write_atomically(out) as tmp:
        cli.write_marker(tmp, TOOL)
        (tmp / "results.json").write_text(json.dumps(summary, indent=1, default=float))
        (tmp / "decisions.csv").write_text(buf.getvalue())
        (tmp / "table.md").write_text(_table(summary))
        kinds = list(dict.fromkeys(r["controller"] for r in summary["runs"]))
        report.plot_overtake_scatter(
            tmp / "overtake_times.png", summary["runs"], kinds, summary["duration_s"]
        )


if __name__ == "__main__":
    raise SystemExit(main())
