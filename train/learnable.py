"""Can a policy learn what the lookahead found? Out-of-fold predictability of its gains from the observation.

:mod:`train.lookahead` beats the benchmark by choosing, at every decision, the candidate whose rollout did best:
an oracle that sees the duel's future. A policy sees only its observation. This module asks, from a lookahead's
``_decisions.npz``, how much of the oracle's choice the observation predicts.

For each decision ``n`` of a live episode it takes the observation at the decision step ``o_n`` (36 entries in
the default layout) and each candidate's value gain over the benchmark branch ``g_nk = V_nk - V_n0`` [s]
(:mod:`train.lookahead`'s values). It fits, with the episodes split into ``folds`` groups (all decisions of an
episode in one group, so a duel never sits on both sides), a ridge regression ``g_k ~ o`` per candidate on the
other groups and predicts the held-out group:

- per candidate: out-of-fold R² of ``g_k`` and the AUC of its score for ``g_k > win_s`` (0.5 = no better
  than chance);
- per chooser, the mean realised gain per decision [s], with a 95 % bootstrap interval over episodes: the
  benchmark (0), the candidate with the best mean gain on the training groups (a constant policy), the
  candidate with the largest *predicted* gain (a policy that learned what the observation says), and the
  oracle (the lookahead's own choice, the ceiling).

If the predicted chooser recovers nothing beyond the constant one, the lookahead's headroom is out of reach of
any policy that sees this observation, however it is trained: the gains are the duel's chaos as far as the
observation can tell. Features: the standardised observation (``linear``) and, in addition, fixed random tanh
features of it (``random``, a cheap nonlinear regressor with the same ridge). Pure NumPy, deterministic.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import numpy as np


@dataclasses.dataclass(frozen=True)
class Decisions:
    """The decisions of live episodes in a lookahead's ``_decisions.npz``.

    Attributes:
      obs: (n, obs) observation at each decision step.
      gains: (n, K) value gain of each candidate over the benchmark branch [s]; column 0 is the benchmark (0).
      episode: (n,) the episode (lane) of each decision.
      names: (K,) candidate names.
    """

    obs: np.ndarray
    gains: np.ndarray
    episode: np.ndarray
    names: tuple[str, ...]


def read(path: str, plans: bool = False) -> Decisions:
    """The :class:`Decisions` of ``path`` (a :mod:`train.lookahead` ``_decisions.npz`` written with the
    demonstrations). ``plans``: append to each observation the two cars' warm-start plans at the decision
    (the file's ``plans``, (arc length ahead of the ego, d) at each reference node: what the MPCs intend, which
    the policy does not see). Raises ``ValueError`` naming the file and what it lacks."""
    try:
        data = np.load(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npz ({e})") from None
    need = ("names", "alive", "values", "demo_obs", "demo_live") + (("plans",) if plans else ())
    missing = [k for k in need if k not in data.files]
    if missing:
        raise ValueError(
            f"{path}: no {', '.join(missing)} (expected a train.lookahead _decisions.npz with its demonstrations)"
        )
    alive = data["alive"].astype(bool)  # (D, B)
    values = data["values"]  # (D, B, K)
    obs = data["demo_obs"][:, 0]  # (D, B, obs): the decision step is the first of the ones it plays
    live0 = data["demo_live"][:, 0].astype(bool)
    names = tuple(str(n) for n in data["names"])
    if names[0] != "benchmark":
        raise ValueError(f"{path}: candidate 0 is {names[0]!r}, expected 'benchmark'")
    use = alive & live0
    if not use.any():
        raise ValueError(f"{path}: no live decision")
    episode = np.broadcast_to(np.arange(alive.shape[1])[None, :], alive.shape)
    v = values[use].astype(np.float64)
    x = obs[use].astype(np.float64)
    if plans:
        p = data["plans"][use].astype(np.float64)
        x = np.concatenate([x, p.reshape(len(p), -1)], axis=1)
    return Decisions(obs=x, gains=v - v[:, :1], episode=episode[use].copy(), names=names)


def _features(x: np.ndarray, kind: str, mean, std, proj) -> np.ndarray:
    z = (x - mean) / std
    z = np.concatenate([z, np.ones((len(z), 1))], axis=1)
    return z if kind == "linear" else np.concatenate([z, np.tanh(z @ proj)], axis=1)


def predict_out_of_fold(
    d: Decisions, folds: int = 4, ridge: float = 30.0, kind: str = "linear", seed: int = 0
) -> np.ndarray:
    """(n, K) out-of-fold predictions of ``d.gains`` by a ridge regression on the observation.

    Episodes go to fold ``episode % folds``; each fold's rows are predicted by the fit on the others, with the
    standardisation taken from those others. ``ridge`` multiplies the identity (the features are standardised,
    so it is in units of rows; the intercept is not penalised). ``kind``: ``linear`` or ``random`` (256 fixed random tanh features beside the
    linear ones)."""
    if kind not in ("linear", "random"):
        raise ValueError(f"kind {kind!r}: expected 'linear' or 'random'")
    groups = d.episode % folds
    if len(np.unique(groups)) < 2:
        raise ValueError(f"folds {folds}: the decisions come from too few episodes to split")
    proj = np.random.default_rng(seed).normal(size=(d.obs.shape[1] + 1, 256)) / math.sqrt(d.obs.shape[1] + 1)
    out = np.zeros_like(d.gains)
    for f in np.unique(groups):
        train, test = groups != f, groups == f
        mean, std = d.obs[train].mean(0), d.obs[train].std(0) + 1e-6
        a = _features(d.obs[train], kind, mean, std, proj)
        penalty = ridge * np.eye(a.shape[1])
        penalty[d.obs.shape[1], d.obs.shape[1]] = 0.0  # the intercept is not shrunk
        w = np.linalg.solve(a.T @ a + penalty, a.T @ d.gains[train])
        out[test] = _features(d.obs[test], kind, mean, std, proj) @ w
    out[:, 0] = 0.0  # the benchmark's gain over itself
    return out


def auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for the boolean ``labels`` (ties count half); NaN with one class."""
    labels = labels.astype(bool)
    n1, n0 = int(labels.sum()), int((~labels).sum())
    if n1 == 0 or n0 == 0:
        return math.nan
    from scipy.stats import rankdata

    r = rankdata(scores)
    return float((r[labels].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _episode_ci(x: np.ndarray, episode: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of the mean of ``x`` resampling whole episodes."""
    eps = np.unique(episode)
    sums = np.array([x[episode == e].sum() for e in eps])
    counts = np.array([(episode == e).sum() for e in eps])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(eps), size=(reps, len(eps)))
    means = sums[idx].sum(1) / np.maximum(counts[idx].sum(1), 1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def analyse(d: Decisions, folds: int = 4, ridge: float = 30.0, win_s: float = 0.05) -> dict:
    """The predictability table of :class:`Decisions` ``d`` (see the module docstring), as a JSON-able dict."""
    rows = {"candidates": [], "choosers": []}
    preds = {kind: predict_out_of_fold(d, folds, ridge, kind) for kind in ("linear", "random")}
    for k, name in enumerate(d.names[1:], start=1):
        g = d.gains[:, k]
        row = {"candidate": name, "oracle_share": float(np.mean(d.gains.argmax(1) == k))}
        row["win_rate"] = float(np.mean(g > win_s))
        row["gain_mean_s"] = float(g.mean())
        for kind, p in preds.items():
            ss_tot = float(((g - g.mean()) ** 2).sum())
            row[f"r2_{kind}"] = 1.0 - float(((g - p[:, k]) ** 2).sum()) / ss_tot if ss_tot > 0 else math.nan
            row[f"auc_{kind}"] = auc(g > win_s, p[:, k])
        rows["candidates"].append(row)

    n = np.arange(len(d.gains))
    groups = d.episode % folds
    constant = np.zeros(
        len(d.gains), int
    )  # the best mean gain on the other folds (0 if none beats the benchmark)
    for f in np.unique(groups):
        constant[groups == f] = int(np.argmax(d.gains[groups != f].mean(0)))
    picks = {
        "benchmark": np.zeros(len(d.gains), int),
        "constant": constant,
        **{f"predicted_{kind}": p.argmax(1) for kind, p in preds.items()},
        "oracle": d.gains.argmax(1),
    }
    for name, pick in picks.items():
        realised = d.gains[n, pick]
        lo, hi = _episode_ci(realised, d.episode)
        rows["choosers"].append(
            {
                "chooser": name,
                "gain_mean_s": float(realised.mean()),
                "ci95_s": [lo, hi],
                "agrees_with_oracle": float(np.mean(pick == d.gains.argmax(1))),
            }
        )
    rows.update(
        decisions=int(len(d.gains)),
        episodes=int(len(np.unique(d.episode))),
        folds=folds,
        ridge=ridge,
        win_s=win_s,
    )
    return rows


def table(result: dict) -> str:
    """A markdown rendering of :func:`analyse`'s result."""
    lines = [
        f"{result['decisions']} decisions of {result['episodes']} episodes, {result['folds']} folds by episode, "
        f"ridge {result['ridge']:g}, features: {result.get('features', 'observation')}.",
        "",
        "| candidate | oracle's choice | wins (gain > "
        f"{result['win_s']:g} s) | mean gain [s] | out-of-fold R², linear / random | AUC of a win, linear / random |",
        "| --- | ---: | ---: | ---: | --- | --- |",
    ]
    for r in result["candidates"]:
        lines.append(
            f"| {r['candidate']} | {r['oracle_share']:.2f} | {r['win_rate']:.2f} | {r['gain_mean_s']:+.3f} | "
            f"{r['r2_linear']:+.3f} / {r['r2_random']:+.3f} | {r['auc_linear']:.2f} / {r['auc_random']:.2f} |"
        )
    lines += [
        "",
        "| chooser | mean realised gain per decision [s] [95 % CI, episodes] | agrees with the oracle |",
        "| --- | --- | ---: |",
    ]
    for r in result["choosers"]:
        lo, hi = r["ci95_s"]
        lines.append(
            f"| {r['chooser']} | {r['gain_mean_s']:+.3f} [{lo:+.3f}, {hi:+.3f}] | {r['agrees_with_oracle']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from jaxrace import cli

    p = argparse.ArgumentParser(
        prog="python -m train.learnable",
        description="How much of a lookahead's choices its observation predicts (out of fold, by episode).",
    )
    p.add_argument(
        "decisions", nargs="+", help="train.lookahead _decisions.npz files (their decisions pooled)"
    )
    p.add_argument("--folds", type=int, default=4, help="episode folds")
    p.add_argument("--ridge", type=float, default=30.0, help="ridge penalty on standardised features")
    p.add_argument(
        "--plans",
        action="store_true",
        help="add the two cars' warm-start plans (the file's 'plans') to the observation: would a policy that "
        "saw the MPCs' intentions do better?",
    )
    p.add_argument("--win_s", type=float, default=0.05, help="a gain above this [s] counts as a win")
    p.add_argument("--out", default="", help="write the JSON result here (and .md beside it)")

    def body() -> int:
        if args.folds < 2:
            raise cli.UsageError(f"--folds {args.folds}: expected >= 2")
        if args.ridge < 0:
            raise cli.UsageError(f"--ridge {args.ridge}: expected >= 0")
        if args.out:
            cli.check_out_file(args.out, "--out")
        parts = []
        for path in args.decisions:
            try:
                parts.append(read(path, plans=args.plans))
            except ValueError as e:
                raise cli.UsageError(str(e)) from None
        if len({q.names for q in parts}) > 1:
            raise cli.UsageError("the decision files have different candidate lists")
        offset, merged = 0, []
        for q in parts:  # episodes of different files are different episodes
            merged.append(dataclasses.replace(q, episode=q.episode + offset))
            offset += int(q.episode.max()) + 1
        d = Decisions(
            obs=np.concatenate([q.obs for q in merged]),
            gains=np.concatenate([q.gains for q in merged]),
            episode=np.concatenate([q.episode for q in merged]),
            names=parts[0].names,
        )
        result = analyse(d, args.folds, args.ridge, args.win_s)
        result["inputs"] = list(args.decisions)
        result["features"] = "observation + plans" if args.plans else "observation"
        md = table(result)
        print(md, end="")
        if args.out:
            cli.atomic_write(args.out, json.dumps(result, indent=2) + "\n")
            cli.atomic_write(args.out.rsplit(".", 1)[0] + ".md", md)
        return 0

    args = p.parse_args(argv)
    return cli.run_main("python -m train.learnable", body)


if __name__ == "__main__":
    sys.exit(main())
