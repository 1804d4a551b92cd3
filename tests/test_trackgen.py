"""Tests of jaxrace.trackgen: 10,000 generated tracks are valid, varied and smooth; the validator can fail;
determinism, batching, the fallback, and the curvature / layout pieces against NumPy and track.py references."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import track as track_lib
from jaxrace import trackgen

CFG = trackgen.TrackGenConfig()
N_TRACKS = 10_000
CHUNK = 2_000
# Jitted once each (one compile per function and shape keeps the tier fast).
validate = jax.jit(lambda t: trackgen.validate(t, CFG))
generate_one = jax.jit(lambda k: trackgen.generate_with_info(k, CFG))


def _summary(track, info):
    """Per-track scalars checked below (the 10k tracks themselves are not kept)."""
    return {
        "valid": trackgen.validate(track, CFG),
        "max_dkappa": jnp.max(jnp.abs(jnp.diff(track.kappa))),
        "max_abs_kappa": jnp.max(jnp.abs(track.kappa)),
        "w_min": jnp.minimum(jnp.min(track.w_left), jnp.min(track.w_right)),
        "w_max": jnp.maximum(jnp.max(track.w_left), jnp.max(track.w_right)),
        "length": track.length,
        "n": jnp.asarray(track.n),
        "finite": jnp.all(jnp.isfinite(track.x) & jnp.isfinite(track.y) & jnp.isfinite(track.psi)),
        # A fingerprint for "different keys give different tracks".
        "end_xy": jnp.stack([track.x[-1], track.y[-1], jnp.sum(track.kappa)]),
        **info,
    }


@jax.jit
def _chunk(keys):
    tracks, info = trackgen.generate_batch(keys, CFG, with_info=True)
    head = jax.tree_util.tree_map(lambda v: v[:3], (tracks, info))
    return head, jax.vmap(_summary)(tracks, info)


@pytest.fixture(scope="module")
def batch():
    """10,000 tracks from 10,000 keys, generated and summarised in jitted chunks (one compile)."""
    keys = jax.random.split(jax.random.key(2024), N_TRACKS)
    parts, head = [], None
    for i in range(0, N_TRACKS, CHUNK):
        h, summ = _chunk(keys[i : i + CHUNK])
        head = h if head is None else head
        parts.append(jax.tree_util.tree_map(np.asarray, summ))
    summary = jax.tree_util.tree_map(lambda *v: np.concatenate(v), *parts)
    return keys, head, summary


def test_all_tracks_valid_and_fallback_rare(batch):
    _, _, s = batch
    fallback_rate = float(np.mean(s["fallback"]))
    rejected = s["n_rejected"]
    print(
        f"\n{N_TRACKS} tracks: fallback rate {fallback_rate:.4%}, mean rejected candidates "
        f"{rejected.mean():.4f}, max {rejected.max()} (K = {CFG.n_candidates})"
    )
    assert s["valid"].all(), f"{np.sum(~s['valid'])} invalid tracks"
    assert s["finite"].all()
    assert fallback_rate < 0.01
    assert np.all((rejected >= 0) & (rejected <= CFG.n_candidates))
    np.testing.assert_array_equal(rejected == CFG.n_candidates, s["fallback"])


def test_every_primitive_occurs(batch):
    _, _, s = batch
    counts = s["primitive_counts"].sum(axis=0)
    print("\nprimitive counts over the batch:", dict(zip(trackgen.PRIMITIVES, counts.tolist(), strict=True)))
    # Each type appears in a good fraction of the tracks, not just somewhere.
    per_track = (s["primitive_counts"] > 0).mean(axis=0)
    assert np.all(per_track > 0.2), dict(zip(trackgen.PRIMITIVES, per_track.round(3).tolist(), strict=True))
    # The counts are the used slots of each type.
    used = s["slot_used"]
    np.testing.assert_array_equal(s["primitive_counts"].sum(axis=1), used.sum(axis=1))


def test_primitive_types_match_the_curvature(batch):
    """The reported types are recoverable from the geometry: a track with a complete hairpin has a
    curvature of at least 1 / (max hairpin radius); one made only of straights and large curves never
    bends tighter than the smallest large-curve radius."""
    _, _, s = batch
    types, complete = s["slot_types"], s["slot_end"] <= CFG.length
    on_track = s["slot_used"]
    tight = np.isin(types, [trackgen.HAIRPIN, trackgen.DOUBLE_HAIRPIN])
    has_hairpin = np.any(tight & complete, axis=1)
    assert has_hairpin.sum() > 1000
    assert np.all(s["max_abs_kappa"][has_hairpin] >= (1.0 - 1e-5) / CFG.hairpin_radius_range[1])
    gentle = np.isin(types, [trackgen.STRAIGHT, trackgen.LARGE_CURVE])
    only_gentle = np.all(gentle | ~on_track, axis=1)
    assert only_gentle.sum() > 0
    assert np.all(s["max_abs_kappa"][only_gentle] <= (1.0 + 1e-5) / CFG.large_curve_radius_range[0])


def test_length_widths_and_curvature_continuity(batch):
    _, _, s = batch
    assert np.all(s["n"] == CFG.n_samples)
    assert np.all(s["length"] >= 1200.0)
    lo, hi = CFG.half_width_range
    assert s["w_min"].min() >= lo - 1e-5 and s["w_max"].max() <= hi + 1e-5
    # Widths are randomised per track across the whole range.
    assert s["w_min"].min() < lo + 0.2 and s["w_max"].max() > hi - 0.2
    # kappa is continuous: no step larger than the steepest clothoid ramp allows over one sample.
    bound = CFG.max_kappa_slope() * CFG.ds
    print(f"\nmax |dkappa| per sample {s['max_dkappa'].max():.5f} 1/m, bound {bound:.5f} 1/m")
    assert s["max_dkappa"].max() <= bound * (1.0 + 1e-4) + 1e-7


def test_different_keys_give_different_tracks(batch):
    _, _, s = batch
    own = ~s["fallback"]  # fallbacks share a centre line by design
    fingerprints = np.round(s["end_xy"][own], 3)
    assert len(np.unique(fingerprints, axis=0)) == own.sum()


def test_same_key_same_track_bitwise_and_batched_equals_unbatched(batch):
    keys, (head_tracks, head_info), _ = batch
    for i in range(3):
        one, info = generate_one(keys[i])
        again, _ = generate_one(keys[i])
        for name in ("x", "y", "psi", "kappa", "w_left", "w_right"):
            a, b = np.asarray(getattr(one, name)), np.asarray(getattr(again, name))
            assert np.array_equal(a, b), name
            # The batched generator (vmapped, inside a bigger jit) gives the very same track.
            np.testing.assert_array_equal(np.asarray(getattr(head_tracks, name)[i]), a, err_msg=name)
        np.testing.assert_array_equal(np.asarray(head_info["slot_types"][i]), np.asarray(info["slot_types"]))
        assert int(head_info["n_rejected"][i]) == int(info["n_rejected"])
    assert not np.array_equal(np.asarray(head_tracks.kappa[0]), np.asarray(head_tracks.kappa[1]))


def _open_track(kappa, w=6.0):
    w = jnp.full(len(kappa), w, jnp.float32)
    return track_lib.from_curvature(jnp.asarray(kappa, jnp.float32), 1.0, w, w)


def test_validator_rejects_a_loop_and_a_tight_bend():
    n = CFG.n_samples
    # A circle of radius 30 m (radius check passes: 30 > 6 + margin) run for 1.5 laps overlaps itself.
    loop = np.zeros(n)
    loop[100:383] = 1.0 / 30.0
    assert not bool(validate(_open_track(loop)))
    # The same arc stopped after 180 degrees is a valid U-turn (the straights end up 60 m apart).
    uturn = np.zeros(n)
    uturn[100 : 100 + round(math.pi * 30)] = 1.0 / 30.0
    assert bool(validate(_open_track(uturn)))
    # A 60 degree bend of radius 8 m: the inner edge (6 m) comes within 2 m of the centre of curvature.
    tight = np.zeros(n)
    tight[100:108] = 1.0 / 8.0
    assert not bool(validate(_open_track(tight)))
    # The same bend is fine on the narrow side: a right-hand bend with a 1 m right half-width.
    narrow = track_lib.from_curvature(
        jnp.asarray(-tight, jnp.float32), 1.0, jnp.full(n, 6.0), jnp.full(n, 1.0)
    )
    assert bool(validate(narrow))
    # Parallel straights 15 m apart, joined by a 7.5 m semicircle (built from points, curvature 0, so only
    # the overlap check sees it): edges 3 m apart pass the 2 m clearance (half-width 6), 1.8 m do not (6.6).
    leg = (n - 24) // 2
    bend = np.linspace(0, np.pi, 24)
    x = np.concatenate([np.arange(leg, dtype=float), leg + 7.5 * np.sin(bend), np.arange(leg, 0, -1.0)])
    y = np.concatenate([np.zeros(leg), 7.5 - 7.5 * np.cos(bend), np.full(leg, 15.0)])
    assert bool(validate(_points_track(x, y, 6.0)))
    assert not bool(validate(_points_track(x, y, 6.6)))


def _points_track(x, y, w):
    n = len(x)
    return track_lib.Track(
        x=jnp.asarray(x, jnp.float32),
        y=jnp.asarray(y, jnp.float32),
        psi=jnp.zeros(n, jnp.float32),
        kappa=jnp.zeros(n, jnp.float32),
        w_left=jnp.full(n, w, jnp.float32),
        w_right=jnp.full(n, w, jnp.float32),
        length=jnp.asarray(n - 1.0, jnp.float32),
        ds=1.0,
        closed=False,
    )


@jax.jit
def _fallback_and_validity(w_left, w_right):
    track, _ = trackgen._build(*trackgen.fallback_kappa(CFG), w_left, w_right, CFG)
    return track, trackgen.validate(track, CFG)


@pytest.mark.parametrize("w", [5.0, 7.0])
def test_fallback_is_valid(w):
    track, ok = _fallback_and_validity(jnp.full(CFG.n_samples, w), jnp.full(CFG.n_samples, w))
    assert bool(ok)
    assert float(track.length) >= 1200.0
    psi = np.asarray(track.psi)
    assert psi.min() >= -1e-6 and psi.max() <= math.radians(CFG.fallback_angle_deg) + 1e-5
    assert psi.max() >= math.radians(CFG.fallback_angle_deg) - 0.02  # it does bend


def _fake(k, n=5):
    track = _points_track(np.arange(n) + 100.0 * k, np.zeros(n), 6.0)
    slots = {
        "slot_types": jnp.full(3, k),
        "slot_start": jnp.array([0.0, 10.0, 1e4]),
        "slot_end": jnp.zeros(3),
    }
    return track, slots


@pytest.mark.parametrize("valid, chosen", [([True, True], 0), ([False, True], 1), ([False, False], None)])
def test_select_takes_the_first_valid_candidate_else_the_fallback(valid, chosen):
    cands = [_fake(k) for k in range(2)]
    tracks, slots = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *cands)
    fb_track, fb_slots = _fake(9)
    track, info = trackgen.select(jnp.array(valid), tracks, slots, fb_track, fb_slots, CFG)
    expect = 9 if chosen is None else chosen
    np.testing.assert_array_equal(np.asarray(track.x), np.arange(5) + 100.0 * expect)
    assert bool(info["fallback"]) == (chosen is None)
    assert int(info["n_rejected"]) == (2 if chosen is None else chosen)
    np.testing.assert_array_equal(np.asarray(info["slot_used"]), [True, True, False])
    assert int(info["primitive_counts"].sum()) == (0 if expect >= trackgen.N_PRIMITIVES else 2)


def test_fallbacks_in_the_batch_are_the_fallback(batch):
    _, _, s = batch
    fb = s["fallback"]
    # Only checkable when the seed produced some; the selection itself is tested above.
    if fb.any():
        assert np.all(s["n_rejected"][fb] == CFG.n_candidates)
        used = s["slot_used"][fb]
        assert np.all(s["slot_types"][fb][used] == trackgen.LARGE_CURVE)
        assert np.all(s["max_abs_kappa"][fb] <= (1.0 + 1e-5) / CFG.fallback_radius)


def test_info_pieces_reproduce_the_curvature_and_match_numpy_interp(batch):
    keys, _, _ = batch
    track, info = generate_one(keys[5])
    lengths, k0, k1 = info["piece_lengths"], info["piece_kappa0"], info["piece_kappa1"]
    kappa, starts = trackgen.kappa_on_grid(lengths, k0, k1, CFG)
    np.testing.assert_allclose(np.asarray(kappa), np.asarray(track.kappa), rtol=1e-6, atol=1e-9)
    lengths, k0, k1 = (np.asarray(v, np.float64) for v in (lengths, k0, k1))
    ends = np.cumsum(lengths)
    # The profile is continuous (every piece starts where the previous ended), so np.interp over the
    # breakpoints is an exact reference.
    np.testing.assert_allclose(k0[1:], k1[:-1], atol=1e-7)
    s_break = np.concatenate([[0.0], ends])
    k_break = np.concatenate([k0[:1], k1])
    s = np.arange(CFG.n_samples) * CFG.ds
    ref = np.where(s <= ends[-1], np.interp(s, s_break, k_break), 0.0)
    np.testing.assert_allclose(np.asarray(kappa), ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(starts), ends - lengths, atol=1e-3)
    np.testing.assert_allclose(np.asarray(info["slot_start"]), (ends - lengths)[::8], atol=1e-3)


def test_turn_heading_change_is_the_drawn_angle():
    """A clothoid-ramped turn turns by its angle (to the grid snapping, ds / (2 R))."""
    for radius, angle_deg, ramp in [(11.0, 180.0, 8.0), (30.0, 175.0, 20.0), (300.0, 30.0, 40.0)]:
        lengths, k0, k1 = trackgen._turn_pieces(radius, math.radians(angle_deg), ramp, 1.0, CFG.ds)
        turned = float(jnp.sum(0.5 * (k0 + k1) * lengths))
        assert abs(turned - math.radians(angle_deg)) <= CFG.ds / (2 * radius) + 1e-6
        assert float(lengths[0]) == float(lengths[2]) == round(ramp)


def test_layout_geometry_matches_from_curvature(batch):
    """The scan's coarse layout (what the self-avoidance sees) follows the integrated track to < 1.5 m."""
    keys, _, _ = batch
    track, info = generate_one(keys[7])
    lengths, k0, k1 = info["piece_lengths"], info["piece_kappa0"], info["piece_kappa1"]
    pose = (0.0, 0.0, 0.0)
    s0 = 0.0
    for L, a, b in zip(*(np.asarray(v).reshape(CFG.n_slots, -1) for v in (lengths, k0, k1)), strict=True):
        xy, t, psi_end = trackgen.slot_geometry(jnp.asarray(L), jnp.asarray(a), jnp.asarray(b), pose, 12)
        i = np.round((s0 + np.asarray(t)) / CFG.ds).astype(int)
        inside = i < CFG.n_samples
        if not inside.any():
            break
        err = np.hypot(
            np.asarray(track.x)[i[inside]] - xy[inside, 0], np.asarray(track.y)[i[inside]] - xy[inside, 1]
        )
        assert err.max() < 1.5, (s0, err.max())
        pose, s0 = (float(xy[-1, 0]), float(xy[-1, 1]), float(psi_end)), s0 + float(t[-1])


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="hairpin_radius_range"):
        trackgen.TrackGenConfig(hairpin_radius_range=(20.0, 11.0))
    with pytest.raises(ValueError, match="primitive_weights"):
        trackgen.TrackGenConfig(primitive_weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="fallback_angle_deg"):
        trackgen.TrackGenConfig(fallback_angle_deg=80.0)
    # Frozen and hashable, so it can be a static jit argument or a field of another config.
    assert hash(trackgen.TrackGenConfig()) == hash(CFG) and trackgen.TrackGenConfig() == CFG
    with pytest.raises(ValueError, match="closed"):
        trackgen.validate(_points_track(np.arange(8.0), np.zeros(8), 6.0).replace(closed=True), CFG)
