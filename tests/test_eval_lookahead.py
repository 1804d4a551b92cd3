"""The exact-MPC rollout lookahead (``python -m eval.lookahead``): forks that share no state, a one-candidate
search that is the benchmark's duel, a played duel that is its chosen candidates' duel, the branch value."""

import types

import jax
import numpy as np
import pytest

from eval import closed_loop, controllers, ocp
from eval import lookahead as la
from jaxrace import metrics, trackio
from jaxrace import references as refs_lib

# No time bound and CasADi's virtual machine: the runs are deterministic.
DETERMINISTIC = ocp.SolverOptions(codegen=False, max_wall_time_s=60.0, init_wall_time_s=60.0)
RESIDUAL = refs_lib.ReferenceConfig(nominal="plan")


@pytest.fixture(scope="module")
def world():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        seg = {g.id: g for g in trackio.load_segments("thunderhill_west")}[7]
        cars = closed_loop.build_cars(track, DETERMINISTIC)
        yield cars, seg.start_s


def _same(a: dict, b: dict, keys=("x_ego", "x_opp", "s_ego", "s_opp", "u_ego", "u_opp")):
    for k in keys:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_one_candidate_is_the_benchmarks_duel_and_forks_share_nothing(world):
    cars, start_s = world
    sim = closed_loop.SimConfig(duration_s=0.4)
    with jax.enable_x64(True):
        ref = closed_loop.run_duel(cars, controllers.Benchmark(), start_s, sim)
        out = la.run(cars, start_s, ("benchmark",), [controllers.Benchmark()], sim, closed_loop.StartConfig(),
                     la.LookaheadConfig(every=2, horizon=2))  # fmt: skip
        _same(out["record"], ref)
        assert out["decisions"] == []
        # A fork stepped on its own leaves its parent where it was, and steps as the parent would.
        duel = closed_loop.Duel(cars, start_s, sim)
        duel.step(controllers.Benchmark())
        child = duel.fork()
        child.step(controllers.Benchmark())
        assert duel.t == 1 and len(duel.rec["x_ego"]) == 2 and child.t == 2
        duel.step(controllers.Benchmark())
        _same(duel.record(), child.record())


def test_the_played_duel_is_the_duel_of_its_chosen_candidates(world):
    cars, start_s = world
    sim = closed_loop.SimConfig(duration_s=0.6)
    lcfg = la.LookaheadConfig(every=2, horizon=3)
    names = ("benchmark", "left", "brake")
    with jax.enable_x64(True):
        ctrls = la.make_candidates(names, cars, RESIDUAL, lcfg)
        out = la.run(cars, start_s, names, ctrls, sim, closed_loop.StartConfig(), lcfg)
        assert [d["t"] for d in out["decisions"]] == [0, 2, 4]
        for d in out["decisions"]:
            assert d["choice"] == names[int(np.argmax(d["values"]))] and len(d["values"]) == 3
        # Replaying the choices from a fresh duel gives the played record bit for bit: no branch leaked state.
        duel = closed_loop.Duel(cars, start_s, sim)
        for d in out["decisions"]:
            for _ in range(lcfg.every):
                duel.step(ctrls[names.index(d["choice"])])
        _same(duel.record(), out["record"])
        # The lateral candidate asks for something the benchmark does not: its branch differs.
        assert len({round(v, 9) for v in out["decisions"][0]["values"]}) > 1


def test_branch_value_counts_the_pass_the_lead_and_the_penalties():
    dt, mcfg = 0.1, metrics.MetricConfig()
    n = 31
    x_e = np.zeros((n, 8))
    x_o = np.zeros((n, 8))
    x_e[:, 0] = np.arange(n) * 2.0 + 20.0
    x_o[:, 0] = np.arange(n) * 2.0  # 20 m behind, parallel, never touching
    d = np.zeros(n)
    rec = {"x_ego": list(x_e), "x_opp": list(x_o), "s_ego": list(x_e[:, 0]), "s_opp": list(x_o[:, 0]),
           "d_ego": list(d), "wl_ego": list(d + 5), "wr_ego": list(d + 5)}  # fmt: skip
    from jaxrace import vehicle

    cars = types.SimpleNamespace(vp_ego=vehicle.ego_params(), vp_opp=vehicle.opponent_params())
    duel = types.SimpleNamespace(rec=rec, cars=cars, sim=types.SimpleNamespace(dt=dt), t=n - 1, lead_m=20.0)
    lcfg = la.LookaheadConfig(lead_value=0.5, contact_penalty_s=20.0, off_track_penalty_s=1.0)
    v, c, off = la.branch_value(duel, 10, lcfg, mcfg)
    assert (c, off) == (0, 0) and v == pytest.approx(3.0 + 0.5 * 20.0)
    # Off the track for 5 of the branch's states, in contact on 2 of them.
    rec["d_ego"] = list(np.where(np.arange(n) >= 26, 6.0, 0.0))
    x_o2 = x_e.copy()
    x_o2[:-2, 0] -= 20.0
    rec["x_opp"] = list(x_o2)
    v, c, off = la.branch_value(duel, 10, lcfg, mcfg)
    assert (c, off) == (2, 5) and v == pytest.approx(3.0 + 10.0 - 40.0 - 5.0)
    # A confirmed pass is valued at its overtake time, whatever the lead.
    rec["s_opp"] = list(x_e[:, 0] + np.where(np.arange(n) >= 12, 10.0, -20.0))
    v, _, _ = la.branch_value(duel, 10, lcfg, mcfg)
    assert v == pytest.approx(1.2 - 40.0 - 5.0)


def test_bad_flags_are_refused_before_any_work(tmp_path, capsys):
    assert la.main(["--sets", "left,nosuch", "--out", str(tmp_path / "o")]) == 2
    assert "nosuch" in capsys.readouterr().err
    assert la.main(["--every", "5", "--horizon", "3", "--out", str(tmp_path / "o")]) == 2
    assert "horizon (3) must be >= every (5)" in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("a user's file")
    assert la.main(["--out", str(tmp_path / "mine")]) == 2
    assert (tmp_path / "mine" / "notes.txt").read_text() == "a user's file"
