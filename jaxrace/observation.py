"""The policy's observation ξ_t — the paper's Sec. III-C, eq. (8) — one builder for training and evaluation.

Two layouts (:attr:`ObsConfig.layout`):

``"seed"`` — exactly the paper's 12 entries, in its order (for the ablation)::

    ξ = [s_e, d_e, Δψ_e, v_s^e, v_d^e, s_o, d_o, Δψ_o, v_s^o, v_d^o, Δs, Δd]            (12,)

``"preview"`` (default) — the paper's entries less the two absolute arc lengths, plus the road ahead::

    ξ = [d_e, Δψ_e, v_s^e, v_d^e, d_o, Δψ_o, v_s^o, v_d^o, Δs, Δd,                    (10,)
         w_l(s_e), w_r(s_e),                                                           (2,)
         κ(s_e + p_j), w_l(s_e + p_j), w_r(s_e + p_j)  for j = 1..K]                   (3 K,)

with ``Δs = wrap(s_e - s_o)`` (ego ahead > 0, the paper's Δs_rel of eq. (13)), ``Δd = d_e - d_o``, and
``p_j`` the :attr:`ObsConfig.preview_distances`. ξ alone cannot see a hairpin coming; the preview can.

**Normalisation.** Every entry is divided by a fixed, documented scale (``ObsConfig.*_scale``) so that it
is O(1) on any track; the trainer's running mean/std normaliser comes on top. Absolute arc length means
nothing across tracks (a car at s = 900 m on one track is in no way like one at s = 900 m on another), so
the paper's layout measures ``s_e`` and ``s_o`` from a per-episode origin ``s_origin`` (the ego's arc length at
the start of the episode / evaluation segment: "distance covered since the start"), over ``s_scale``. The
default layout drops them: Δs carries all the longitudinal interaction the policy can use.

Frenet quantities come from :func:`jaxrace.track.frenet_state` (``d`` positive to the left, ``κ > 0`` for
left bends). The builder is single-sample JAX; ``jax.vmap`` it for batches.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxrace import track as track_lib

LAYOUTS = ("seed", "preview")
SEED_NAMES = ("s_e", "d_e", "dpsi_e", "vs_e", "vd_e", "s_o", "d_o", "dpsi_o", "vs_o", "vd_o", "ds", "dd")


@dataclasses.dataclass(frozen=True)
class ObsConfig:
    """Layout and scales of the observation (frozen, hashable).

    Attributes:
      layout: ``"preview"`` (default: ξ without s_e, s_o, plus the road preview) or ``"seed"`` (the paper's
        exact 12 entries).
      preview_distances: arc-length offsets ahead of the ego at which curvature and half-widths are
        sampled [m] ("preview" layout only). The default reaches 160 m, beyond the farthest reference point
        (3 s at 35 m/s plus the 25 m shift) so the policy sees what its references land on.
      s_scale: scale of ``s - s_origin`` in the paper's layout [m].
      d_scale: scale of lateral offsets ``d`` and of ``Δd`` [m] (about a half-width).
      dpsi_scale: scale of heading errors [rad].
      vs_scale: scale of arc-length speeds ``v_s`` [m/s] (the speed limit, 35 m/s).
      vd_scale: scale of lateral speeds ``v_d`` [m/s].
      ds_scale: scale of the gap ``Δs`` [m].
      w_scale: scale of the half-widths [m].
      kappa_scale: scale of curvature [1/m] (0.05: a 20 m hairpin reads 1).
      clip: entries are clipped to ``[-clip, clip]`` after scaling (NaN stays NaN, so faults stay visible).
    """

    layout: str = "preview"
    preview_distances: tuple[float, ...] = (10.0, 25.0, 40.0, 60.0, 80.0, 105.0, 130.0, 160.0)
    s_scale: float = 100.0
    d_scale: float = 5.0
    dpsi_scale: float = 0.5
    vs_scale: float = 35.0
    vd_scale: float = 5.0
    ds_scale: float = 50.0
    w_scale: float = 7.0
    kappa_scale: float = 0.05
    clip: float = 10.0

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"ObsConfig.layout={self.layout!r}: expected one of {LAYOUTS}")
        for f in dataclasses.fields(self):
            if f.name.endswith("_scale") or f.name == "clip":
                if not getattr(self, f.name) > 0:
                    raise ValueError(f"ObsConfig.{f.name} must be > 0, got {getattr(self, f.name)}")
        if self.layout == "preview":
            p = self.preview_distances
            if len(p) < 1 or min(p) <= 0 or any(b <= a for a, b in zip(p, p[1:])):
                raise ValueError(
                    f"ObsConfig.preview_distances={p!r}: expected at least one positive, strictly increasing "
                    "distance [m]"
                )

    @property
    def size(self) -> int:
        """Length of ξ."""
        if self.layout == "seed":
            return 12
        return 12 + 3 * len(self.preview_distances)

    @property
    def names(self) -> tuple[str, ...]:
        """Entry names, in order (for logs and plots)."""
        if self.layout == "seed":
            return SEED_NAMES
        base = tuple(n for n in SEED_NAMES if n not in ("s_e", "s_o")) + ("wl_e", "wr_e")
        prev = tuple(f"{q}@{p:g}" for p in self.preview_distances for q in ("kappa", "wl", "wr"))
        return base + prev


def build(track: track_lib.Track, ego_frenet: dict, opp_frenet: dict, cfg: ObsConfig, s_origin=0.0):
    """Observation ξ of one duel, shape ``(cfg.size,)``, normalised (see module docstring).

    Args:
      track: the track both cars are on.
      ego_frenet, opp_frenet: :func:`jaxrace.track.frenet_state` of the ego and the opponent (scalars
        ``s, d, dpsi, v_s, v_d, w_left, w_right``).
      cfg: layout and scales.
      s_origin: arc length [m] the paper's layout measures ``s_e`` and ``s_o`` from (the ego's arc length at
        the start of the episode or evaluation segment); unused by the preview layout.
    Returns:
      ξ (cfg.size,), float dtype of the inputs.
    """
    with jax.named_scope("observation_build"):
        e, o = ego_frenet, opp_frenet
        gap = track_lib.delta_s(track, e["s"], o["s"])
        common = [
            e["d"] / cfg.d_scale,
            e["dpsi"] / cfg.dpsi_scale,
            e["v_s"] / cfg.vs_scale,
            e["v_d"] / cfg.vd_scale,
            o["d"] / cfg.d_scale,
            o["dpsi"] / cfg.dpsi_scale,
            o["v_s"] / cfg.vs_scale,
            o["v_d"] / cfg.vd_scale,
            gap / cfg.ds_scale,
            (e["d"] - o["d"]) / cfg.d_scale,
        ]
        if cfg.layout == "seed":
            s_e = track_lib.delta_s(track, e["s"], s_origin) / cfg.s_scale
            s_o = track_lib.delta_s(track, o["s"], s_origin) / cfg.s_scale
            parts = [s_e, *common[:4], s_o, *common[4:]]
            xi = jnp.stack(jnp.broadcast_arrays(*parts))
        else:
            head = jnp.stack(
                jnp.broadcast_arrays(*common, e["w_left"] / cfg.w_scale, e["w_right"] / cfg.w_scale)
            )
            p = jnp.asarray(cfg.preview_distances, head.dtype)
            c = track_lib.interp(track, e["s"] + p)
            prev = jnp.stack(
                [c["kappa"] / cfg.kappa_scale, c["w_left"] / cfg.w_scale, c["w_right"] / cfg.w_scale], axis=-1
            ).reshape(-1)
            xi = jnp.concatenate([head, prev])
        return jnp.clip(xi, -cfg.clip, cfg.clip)


def observe(
    track: track_lib.Track, x_ego, x_opp, cfg: ObsConfig, s_guess_ego=None, s_guess_opp=None, s_origin=0.0
):
    """Convenience: Frenet states of both cars from their vehicle states (8,) and :func:`build`.

    Returns ``(xi, ego_frenet, opp_frenet)``. ``s_guess_*`` seed the windowed projection (the previous arc
    lengths); None searches the whole track.
    """
    fr_e = track_lib.frenet_state(track, x_ego, s_guess_ego)
    fr_o = track_lib.frenet_state(track, x_opp, s_guess_opp)
    return build(track, fr_e, fr_o, cfg, s_origin), fr_e, fr_o
