"""Nested frozen config dataclasses <-> JSON-able dicts, and the fields where two configs differ.

Standard library only, so that a command can compare a stored configuration (a checkpoint record, a policy
file's ``meta``) with the one it was asked for before JAX loads. :mod:`jaxrace.policy` and the training CLI
share these helpers.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing

ABSENT = "<absent>"


def to_dict(cfg) -> dict:
    """A (nested) dataclass as a JSON-able dict (tuples become lists, NumPy scalars Python numbers)."""

    def conv(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        if type(v).__module__ == "numpy" and hasattr(v, "item"):
            return v.item()
        return v

    return conv(cfg)


def _coerce(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a sequence, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        if len(value) != len(args):
            raise TypeError(f"{where}: expected {len(args)} entries, got {value!r}")
        return tuple(_coerce(a, v, where) for a, v in zip(args, value))
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp in (int, float) and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise TypeError(f"{where}: expected a number, got {value!r}")
    if tp is float:
        return float(value)
    if tp is int:
        if isinstance(value, float) and not value.is_integer():
            raise TypeError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if tp is str and not isinstance(value, str):
        raise TypeError(f"{where}: expected a string, got {value!r}")
    return value


def from_dict(cls, data: dict, where: str = ""):
    """Rebuild a (nested) config dataclass ``cls`` from :func:`to_dict` output. Unknown keys and values of
    the wrong type raise ``TypeError`` naming the dotted field; missing keys take the class default (so
    records written before a field was added still load); the classes' own checks raise ``ValueError``."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise TypeError(f"{where or cls.__name__}: unknown field(s) {unknown} for {cls.__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(hints[f.name], data[f.name], f"{where}.{f.name}" if where else f.name)
    return cls(**kwargs)


def flatten(tree: dict, prefix: str = "") -> dict:
    """``{"env": {"obs": {"layout": ...}}}`` -> ``{"env.obs.layout": ...}`` (leaves: anything but a dict)."""
    out = {}
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def same(a, b) -> bool:
    """Equal as config values: numbers by value (1 == 1.0, NaN == NaN), sequences entry by entry."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def differences(a, b) -> list[tuple[str, object, object]]:
    """``(dotted name, value in a, value in b)`` of every field where two configs (dataclasses, nested dicts
    or flat dotted dicts) differ, sorted by name; a field one of them lacks has the value :data:`ABSENT`."""
    fa = flatten(a if isinstance(a, dict) else to_dict(a))
    fb = flatten(b if isinstance(b, dict) else to_dict(b))
    out = []
    for k in sorted(set(fa) | set(fb)):
        va, vb = fa.get(k, ABSENT), fb.get(k, ABSENT)
        if not same(va, vb):
            out.append((k, va, vb))
    return out


def diff(a, b, prefix: str = "") -> list[str]:
    """``"name: a vs b"`` for each of :func:`differences` (names prefixed with ``prefix``)."""
    return [f"{prefix}{k}: {va!r} vs {vb!r}" for k, va, vb in differences(a, b)]


# What a field added since a policy file or checkpoint record was written meant when it was written: records
# without ``refs.mapping`` were trained with the paper's mapping, without ``reward.kind`` with its reward,
# without ``reward.opp_contact_penalty`` they blamed the ego for every contact, and without
# ``refs.gate_threshold`` the gate opened from a raw action of 0, and without ``refs.nominal`` the residual
# points were offsets from the shifted previous plan.
LEGACY_VALUES = {
    ("refs", "mapping"): "paper",
    ("reward", "kind"): "paper",
    ("reward", "opp_contact_penalty"): 20.0,
    ("refs", "gate_threshold"): 0.0,
    ("refs", "nominal"): "plan",
    ("refs", "decision_steps"): 1,
    # records written before MPCConfig.avoid_smoothing existed had the plain hinge
    ("ego_mpc", "avoid_smoothing"): 0.0,
    ("opp_mpc", "avoid_smoothing"): 0.0,
}


def upgrade_env(env: dict) -> dict:
    """An ``EnvConfig`` dict (a policy file's or a checkpoint record's) in today's layout: files written before
        the opponent's settings became one :class:`jaxrace.duel.OpponentConfig` (``EnvConfig.opponent``) had
        ``opp_preview_s``, ``opp_attack``, ``opp_choose`` and ``passing`` at the top level; a field of
        :data:`LEGACY_VALUES` that a record lacks gets the value it had when the record was written, and a record without
    ``opp_guard`` had no guard (``enabled: False``), one without ``ego_guided_solves`` one guided solve a
    step. Returns a new
        dict; one already in today's layout comes back equal."""
    if not isinstance(env, dict):
        return env
    env = _legacy_fields(env)
    if "ego_mpc" in env:
        # Written before EnvConfig.ego_guided_solves existed: one guided solve a step.
        env.setdefault("ego_guided_solves", 1)
    if "opponent" in env or "opp_preview_s" in env:
        # Written before the training opponent's brake guard (EnvConfig.opp_guard) existed: it had none.
        env.setdefault("opp_guard", {"enabled": False})
    old = ("opp_preview_s", "opp_attack", "opp_choose", "passing")
    if not any(k in env for k in old):
        return env
    out = {k: v for k, v in env.items() if k not in old}
    attack, choose = env.get("opp_attack", True), env.get("opp_choose", True)
    opponent = dict(out.get("opponent", {}))
    opponent.setdefault("preview_s", env.get("opp_preview_s", 1.0))
    opponent.setdefault("candidates", "follow" if not attack else ("follow+side" if choose else "side"))
    if "passing" in env:
        opponent.setdefault("passing", env["passing"])
    out["opponent"] = opponent
    return out


def _legacy_fields(env: dict) -> dict:
    """``env`` with every :data:`LEGACY_VALUES` field it lacks (in a section it has) set to its old meaning."""
    out = dict(env)
    for (section, field), value in LEGACY_VALUES.items():
        sub = out.get(section)
        if isinstance(sub, dict) and field not in sub:
            out[section] = {**sub, field: value}
    return out
