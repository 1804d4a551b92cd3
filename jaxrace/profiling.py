"""Where a jitted JAX program's work goes, part by part, and what the machine could do instead.

A program's parts are named by its :func:`jax.named_scope` scopes; a *parts* spec is an ordered tuple of
``(scope, label)`` pairs, and an operation belongs to the first pair whose scope is a component of its name
stack (so a spec lists the inner scopes before the outer ones), to ``"other"`` if none is.

* :func:`count_flops` — floating-point operations counted from the program's jaxpr, with every ``lax.scan``
  body counted ``length`` times. XLA's own cost analysis (:func:`xla_flops`) counts a loop's body once, so on a
  program made of loops (an SQP whose QP runs a fixed number of ADMM iterations) it reports a small fraction of
  the work; both are given. The count is of the traced program: XLA may fuse or drop some of it (a
  ``jnp.where`` evaluates both of its branches here as there). A ``while_loop`` (trip count unknown when
  tracing) is counted once and reported in ``while_loops``; a ``lax.cond`` as its dearest branch, reported
  in ``conds``.
* :func:`profile_time` — the time of each part from XLA:CPU's per-operation trace (:func:`jax.profiler.trace`),
  the optimised HLO's instructions mapped to their scopes by the ``op_name`` metadata. A fusion takes the scope
  of the operation it was built around. The per-operation events are summed; the rest of the run's wall
  time (dispatch, the gaps between operations) is ``unattributed_s``.
* :func:`matmul_rates` — the machine's float32 rates, measured where the program runs: a batched small
  matmul (the roofline of a batched solver whose matrices are that small), a batched matrix-vector product
  and a large matmul.
"""

from __future__ import annotations

import collections
import glob
import math
import re
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence

import jax
import jax.extend.core
import jax.numpy as jnp

OTHER = "other"

# Elementwise primitives: one operation per output element (``integer_pow``: |y| - 1 multiplications).
_ELEMENTWISE = frozenset(
    """add sub mul div rem max min neg abs sign exp exp2 log log1p expm1 tanh logistic sin cos tan asin acos
    atan atan2 sinh cosh asinh acosh atanh sqrt rsqrt cbrt pow square floor ceil round nextafter select_n
    clamp lt le gt ge eq ne and or not xor erf erfc erf_inv is_finite integer_pow""".split()
)
# Reductions and scans over an axis: one operation per input element.
_REDUCTIONS = frozenset(
    """reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin cumsum cumprod cummax
    cummin cumlogsumexp reduce_precision""".split()
)


def _size(aval) -> int:
    return math.prod(getattr(aval, "shape", ()) or ())


def eqn_flops(eqn) -> float:
    """Floating-point operations of one jaxpr equation, sub-jaxprs excluded (those :func:`count_flops`
    visits): ``dot_general`` 2 per multiply-add, elementwise and reductions one per element, the dense
    factorisations by their textbook counts; data movement (reshape, gather, slice, ...) none."""
    name = eqn.primitive.name
    out = sum(_size(v.aval) for v in eqn.outvars)
    if name == "dot_general":
        (lhs_contract, _), _ = eqn.params["dimension_numbers"]
        shape = eqn.invars[0].aval.shape
        k = math.prod(shape[d] for d in lhs_contract)
        return 2.0 * _size(eqn.outvars[0].aval) * k
    if name == "integer_pow":
        return float(out * max(1, abs(int(eqn.params["y"])) - 1))
    if name in _ELEMENTWISE:
        return float(out)
    if name in _REDUCTIONS:
        return float(sum(_size(v.aval) for v in eqn.invars))
    if name == "cholesky":
        shape = eqn.invars[0].aval.shape
        n = shape[-1]
        return math.prod(shape[:-2]) * n**3 / 3.0
    if name == "triangular_solve":
        a, b = (v.aval.shape for v in eqn.invars[:2])
        m = a[-1]
        return float(math.prod(b) * m)
    if name == "lu":
        shape = eqn.invars[0].aval.shape
        return math.prod(shape[:-2]) * 2.0 * shape[-1] ** 3 / 3.0
    if name == "eigh":
        shape = eqn.invars[0].aval.shape
        return math.prod(shape[:-2]) * 9.0 * shape[-1] ** 3
    if name == "sort":
        n = _size(eqn.invars[0].aval)
        return float(n * max(1.0, math.log2(max(n, 2))))
    return 0.0


_TRANSFORM = re.compile(r"[\w\-]+\((.*)\)")


def scope_names(name_stack: str) -> set[str]:
    """The scope names of a name stack ``"a/vmap(b)/c"``: its components, each without the transformations
    that wrap it (``vmap(jvp(b))`` is ``b``)."""
    out = set()
    for c in name_stack.split("/"):
        while (m := _TRANSFORM.fullmatch(c)) is not None:
            c = m.group(1)
        out.add(c)
    return out


def part_of(name_stack: str, parts: Sequence[tuple[str, str]]) -> str:
    """The label of the first ``(scope, label)`` of ``parts`` whose scope is a component of ``name_stack``
    (``"a/b/c"``; a component's transformations ignored, :func:`scope_names`), else :data:`OTHER`."""
    components = scope_names(name_stack)
    for scope, label in parts:
        if scope in components:
            return label
    return OTHER


def _sub_jaxprs(value):
    """The jaxprs held by an equation parameter (a ClosedJaxpr, a Jaxpr, or a tuple of them)."""
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        return [value.jaxpr]
    if isinstance(value, jax.extend.core.Jaxpr):
        return [value]
    if isinstance(value, (tuple, list)):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def count_flops(fn: Callable, *args, parts: Sequence[tuple[str, str]] = ()) -> dict:
    """FLOPs of ``fn(*args)`` as traced (module docstring): :func:`count_jaxpr_flops` of its jaxpr."""
    return count_jaxpr_flops(jax.make_jaxpr(fn)(*args), parts)


def count_jaxpr_flops(closed, parts: Sequence[tuple[str, str]] = ()) -> dict:
    """FLOPs of a traced program ``closed`` (a ClosedJaxpr, e.g. ``jax.jit(f).trace(*args).jaxpr``; module
    docstring).

    Returns:
      ``{"total", "parts": {label: flops}, "while_loops", "conds"}``: the labels of ``parts`` in their order,
      then :data:`OTHER`; ``while_loops`` and ``conds`` are the numbers of loops counted once and of
      conditionals counted at their dearest branch in the traced program (each where it is written, whatever
      the trip counts around it).
    """
    totals = collections.Counter({label: 0.0 for _, label in parts})
    totals[OTHER] = 0.0
    flags = collections.Counter(while_loops=0, conds=0)

    def visit(jaxpr, prefix: str, mult: float, into: collections.Counter):
        for eqn in jaxpr.eqns:
            stack = str(eqn.source_info.name_stack)
            full = f"{prefix}/{stack}" if prefix and stack else (prefix or stack)
            name = eqn.primitive.name
            if name == "scan":
                visit(eqn.params["jaxpr"].jaxpr, full, mult * eqn.params["length"], into)
                continue
            if name == "cond":
                flags["conds"] += 1
                best = None
                for branch in eqn.params["branches"]:
                    c = collections.Counter()
                    visit(branch.jaxpr, full, mult, c)
                    if best is None or sum(c.values()) > sum(best.values()):
                        best = c
                into.update(best or {})
                continue
            if name == "while":
                flags["while_loops"] += 1
            subs = [j for v in eqn.params.values() for j in _sub_jaxprs(v)]
            if subs:
                for sub in subs:
                    visit(sub, full, mult, into)
                continue
            into[part_of(full, parts)] += mult * eqn_flops(eqn)

    visit(closed.jaxpr, "", 1.0, totals)
    return {
        "total": float(sum(totals.values())),
        "parts": {k: float(v) for k, v in totals.items()},
        "while_loops": int(flags["while_loops"]),
        "conds": int(flags["conds"]),
    }


def xla_flops(compiled) -> float | None:
    """The ``flops`` of XLA's cost analysis of a compiled program (a loop's body counted once), or None where
    the backend gives none."""
    try:
        analysis = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else {}
    value = (analysis or {}).get("flops")
    return float(value) if value is not None else None


_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """``{instruction name: op_name metadata}`` of an HLO module's text (instructions without metadata are
    left out)."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _leaf_events(events):
    """The events of one trace line that contain no other event of it (a ``while`` or ``call`` thunk spans
    the thunks of its body, which are what is counted)."""
    evs = sorted(events, key=lambda e: (e.start_ns, -e.duration_ns))
    leaves = []
    for i, e in enumerate(evs):
        nxt = evs[i + 1] if i + 1 < len(evs) else None
        if nxt is not None and nxt.start_ns < e.start_ns + e.duration_ns:
            continue  # e starts before the next event ends its own span: a container
        leaves.append(e)
    return leaves


def profile_time(compiled, args: Sequence, parts: Sequence[tuple[str, str]] = (), runs: int = 1) -> dict:
    """Run ``compiled(*args)`` ``runs`` times under :func:`jax.profiler.trace` and split its time by part
    (module docstring).

    Returns:
      ``{"wall_s", "op_s", "unattributed_s", "parts": {label: seconds}, "events"}``, totals over the runs:
      the profiled wall time, the summed per-operation time, their difference, the time per label (the
      labels of ``parts``, then :data:`OTHER`), and the number of operation events counted.
    """
    text = compiled.as_text()
    names = hlo_op_names(text)
    first = text.splitlines()[0] if text else ""
    module = first.split()[1].rstrip(",") if first.startswith("HloModule") else None
    seconds = collections.Counter({label: 0.0 for _, label in parts})
    seconds[OTHER] = 0.0
    n_events = 0
    with tempfile.TemporaryDirectory(prefix="jaxrace-profile-") as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            for _ in range(runs):
                jax.block_until_ready(compiled(*args))
            wall = time.perf_counter() - t0
        files = glob.glob(f"{d}/**/*.xplane.pb", recursive=True)
        if not files:
            raise RuntimeError("jax.profiler.trace wrote no .xplane.pb trace")
        data = jax.profiler.ProfileData.from_file(files[0])
        for plane in data.planes:
            for line in plane.lines:
                ops = []
                for e in line.events:
                    stats = dict(e.stats)
                    if "hlo_op" in stats and (module is None or stats.get("hlo_module") == module):
                        ops.append((e, stats["hlo_op"]))
                if not ops:
                    continue
                op_of = {id(e): op for e, op in ops}
                for e in _leaf_events([e for e, _ in ops]):
                    seconds[part_of(names.get(op_of[id(e)], ""), parts)] += e.duration_ns * 1e-9
                    n_events += 1
    op_s = float(sum(seconds.values()))
    return {
        "wall_s": wall,
        "op_s": op_s,
        "unattributed_s": wall - op_s,
        "parts": {k: float(v) for k, v in seconds.items()},
        "events": n_events,
    }


def _median_time(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_rates(batch: int = 64, n: int = 60, rows: int = 420, large: int = 1024, repeats: int = 20) -> dict:
    """The machine's float32 GFLOP/s (medians of ``repeats`` timed calls, jitted, after a warm-up call):
    ``batched_matmul`` ``batch`` products of ``n x n`` matrices, ``batched_matvec`` ``batch`` products of a
    ``rows x n`` matrix with a vector, ``large_matmul`` one ``large x large`` product."""
    key = jax.random.PRNGKey(0)
    ka, kb, kc = jax.random.split(key, 3)
    a = jax.random.normal(ka, (batch, n, n), jnp.float32)
    b = jax.random.normal(kb, (batch, n, n), jnp.float32)
    m = jax.random.normal(kc, (batch, rows, n), jnp.float32)
    x = b[:, :, 0]
    big = jax.random.normal(ka, (large, large), jnp.float32)
    mm = jax.jit(lambda p, q: jnp.einsum("bij,bjk->bik", p, q))
    mv = jax.jit(lambda p, q: jnp.einsum("bij,bj->bi", p, q))
    lg = jax.jit(lambda p: p @ p)
    return {
        "batched_matmul_gflops": 2.0 * batch * n**3 / _median_time(mm, (a, b), repeats) / 1e9,
        "batched_matvec_gflops": 2.0 * batch * rows * n / _median_time(mv, (m, x), repeats) / 1e9,
        "large_matmul_gflops": 2.0 * large**3 / _median_time(lg, (big,), max(3, repeats // 4)) / 1e9,
        "batch": batch,
        "n": n,
        "rows": rows,
        "large": large,
    }
