"""jaxrace.profiling: FLOPs counted per named scope with loop trip counts, time per scope from XLA's trace."""

import jax
import jax.numpy as jnp
import pytest

from jaxrace import profiling

PARTS = (("inner", "inner part"), ("outer", "outer part"))


def _program(x, a):
    """50 batched matrix-vector products with tanh (scope ``outer/inner``), then a Cholesky factor of
    ``a a^T + I`` (scope ``outer``), then an unscoped sum."""
    with jax.named_scope("outer"):

        def body(x, _):
            with jax.named_scope("inner"):
                return jnp.tanh(jnp.einsum("bij,bj->bi", a, x)), None

        x = jax.lax.scan(body, x, None, length=50)[0]
        gram = jnp.einsum("bij,bkj->bik", a, a) + jnp.eye(a.shape[-1])
        chol = jax.lax.linalg.cholesky(gram, symmetrize_input=False)
    return x, chol, jnp.sum(x)


@pytest.fixture(scope="module")
def inputs():
    b, n = 8, 24
    a = jax.random.normal(jax.random.PRNGKey(0), (b, n, n)) / n
    return jnp.ones((b, n)), a


def test_flops_count_every_scan_iteration_and_split_by_the_innermost_listed_scope(inputs):
    x, a = inputs
    b, n = x.shape
    got = profiling.count_flops(_program, x, a, parts=PARTS)
    inner = 50 * (2 * b * n * n + b * n)  # matvec multiply-adds + tanh, 50 times
    gram = 2 * b * n**3 + b * n * n + 2 * n * n  # a a^T, + I (jnp.eye: an iota offset and a compare)
    chol = (
        b * n**3 / 3 + 2 * n * n + b * n * n
    )  # the factor, then its lower-triangle mask (iota compare, select)
    assert got["parts"]["inner part"] == inner
    assert got["parts"]["outer part"] == pytest.approx(gram + chol)
    assert got["parts"]["other"] == b * n  # the final sum
    assert got["total"] == pytest.approx(inner + gram + chol + b * n)
    assert (got["while_loops"], got["conds"]) == (0, 0)


def test_xla_cost_analysis_counts_a_loop_body_once(inputs):
    """The reason count_flops exists: XLA's figure misses 49 of the 50 iterations."""
    x, a = inputs
    counted = profiling.count_flops(_program, x, a, parts=PARTS)
    xla = profiling.xla_flops(jax.jit(_program).lower(x, a).compile())
    assert xla is not None and xla < 0.5 * counted["total"]


def test_cond_counts_its_dearest_branch_and_while_loops_are_flagged():
    def f(p, x):
        y = jax.lax.cond(p, lambda v: v @ v, lambda v: v + 1.0, x)
        z = jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2.0), (0, x))[1]
        return y, z

    x = jnp.ones((10, 10))
    got = profiling.count_flops(f, True, x)
    assert got["conds"] == 1 and got["while_loops"] == 1
    # the matmul branch (2,000) and the loop body once (100 mul + 1 add) and its condition (1 compare)
    assert got["total"] == 2 * 10**3 + 100 + 1 + 1


def test_part_of_takes_the_first_listed_scope_that_is_a_whole_component():
    parts = (("sqp_qp", "QP"), ("sqp_solve", "solver"))
    assert profiling.part_of("jit(f)/sqp_solve/while/body/sqp_qp/dot_general", parts) == "QP"
    assert profiling.part_of("jit(f)/sqp_solve/add", parts) == "solver"
    assert profiling.part_of("jit(f)/sqp_qpx/add", parts) == profiling.OTHER  # no partial matches
    assert profiling.part_of("jit(f)/vmap(jvp(sqp_solve))/mul", parts) == "solver"  # under transformations


def test_profile_time_splits_the_run_by_scope(inputs):
    x, a = inputs
    compiled = jax.jit(_program).lower(x, a).compile()
    got = profiling.profile_time(compiled, (x, a), PARTS, runs=2)
    assert set(got["parts"]) == {"inner part", "outer part", "other"}
    assert got["events"] > 100  # 50 iterations' operations per run, at least
    assert got["parts"]["inner part"] > 0 and got["parts"]["outer part"] > 0
    assert 0 < got["op_s"] <= got["wall_s"]
    assert got["unattributed_s"] == pytest.approx(got["wall_s"] - got["op_s"])


def test_hlo_op_names_reads_the_metadata():
    text = (
        'HloModule jit_f\n  %add.5 = f32[3]{0} add(f32[3]{0} %a, f32[3]{0} %b), metadata={op_name="jit(f)/x/add"}\n'
        "  ROOT %tuple.1 = (f32[3]{0}) tuple(f32[3]{0} %add.5)\n"
    )
    assert profiling.hlo_op_names(text) == {"add.5": "jit(f)/x/add"}


def test_matmul_rates_are_positive_rates():
    got = profiling.matmul_rates(batch=4, n=8, rows=16, large=64, repeats=3)
    for k in ("batched_matmul_gflops", "batched_matvec_gflops", "large_matmul_gflops"):
        assert got[k] > 0
