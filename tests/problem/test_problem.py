"""Tests of torchikkt.problem: terms, k-order windows, block-sparse Jacobians, Problem."""

from __future__ import annotations

import pytest
import torch
from helpers import F32, F64, TOL, assert_close, check_term_jacobian

from torchikkt.errors import ConfigError, ConstraintViolationError, ShapeError
from torchikkt.problem import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    Problem,
    StateTarget,
    Term,
    Velocity,
    resolve_times,
    window_index,
)

T, N, P, B = 5, 3, 3, 2
GEN = torch.Generator().manual_seed(1234)
C0 = torch.randn(2, N, generator=GEN, dtype=F64)
C1 = torch.randn(2, 2 * N, generator=GEN, dtype=F64)
C2 = torch.randn(1, 3 * N, generator=GEN, dtype=F64)
OFF = torch.randn(2, generator=GEN, dtype=F64)


def _fn0(xw, y):
    return torch.sin(xw[0]) * y + xw[0, :2].pow(2).sum()


def _fn1(xw, y, t):
    return torch.stack([(xw[1] - xw[0]).pow(2).sum() * t, torch.tanh(xw[1, 0] * xw[0, 2])])


def _fn2(xw, y):
    acc = xw[2] - 2.0 * xw[1] + xw[0]
    return torch.cat([acc.pow(2).sum().reshape(1), torch.cos(acc[1:]) * y[0]])


# (id, factory) — every built-in term and user Function terms of orders 0, 1, 2 and times
# "all", "final", lists (with a step where the window is clamped at x_0), negative steps.
TERMS = [
    ("velocity", lambda: Velocity()),
    ("velocity_idx_list", lambda: Velocity("v", indices=[1], times=[1, 3])),
    ("acceleration", lambda: Acceleration(from_rest=True)),
    (
        "acceleration_idx_neg",
        lambda: Acceleration("a", indices=[0, 2], times=[1, 2, -1], from_rest=True),
    ),
    ("state_target_scene", lambda: StateTarget("s", indices=[0, 1], target=(1, 3), times="all")),
    ("state_target_fixed", lambda: StateTarget("s", indices=[2], target=[0.5], times=-2)),
    ("state_target_scaled", lambda: StateTarget("s", [0], [0.2], times=[2, 4], scale=-2.0)),
    ("final_state", lambda: FinalState("fin", target=[0.1, -0.2, 0.3])),
    ("linear_order0", lambda: Linear("l0", C0, OFF, order=0, times="all")),
    ("linear_order1", lambda: Linear("l1", C1, order=1, times="final")),
    ("linear_order2", lambda: Linear("l2", C2, [0.7], order=2, times=[1, 2, 4])),
    ("function_order0_all", lambda: Function("f0", _fn0, dim=N, order=0, times="all")),
    ("function_order1_time", lambda: Function("f1", _fn1, dim=2, order=1, times=[-1, -3])),
    ("function_order2_final", lambda: Function("f2", _fn2, dim=3, order=2, times="final")),
    ("function_order2_clamped", lambda: Function("f2c", _fn2, dim=3, order=2, times=[1, 2])),
    ("function_slice", lambda: Function("fs", _fn1, dim=2, order=1, times=slice(None, None, 2))),
]
TERM_IDS = [t[0] for t in TERMS]
TERM_FACTORIES = [t[1] for t in TERMS]


def batch(dtype=F64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T + 1, N, generator=gen, dtype=F64)
    y = torch.randn(B, P, generator=gen, dtype=F64)
    return x.to(dtype), y.to(dtype)


# --------------------------------------------------------------------------------------------
# Jacobians
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", TERM_FACTORIES, ids=TERM_IDS)
def test_jacobian_matches_finite_differences(make):
    x, y = batch()
    dense = check_term_jacobian(make(), x, y)
    assert dense.abs().max() > 0  # the check compared something


@pytest.mark.parametrize("make", TERM_FACTORIES, ids=TERM_IDS)
def test_to_scipy_equals_to_dense(make):
    x, y = batch()
    jac = make().evaluate(x, y).jacobian
    dense = jac.to_dense()
    for b in range(B):
        sparse = jac.to_scipy(b)
        assert sparse.shape == tuple(dense.shape[1:])
        assert_close(torch.as_tensor(sparse.toarray()), dense[b], rtol=0, atol=0)


@pytest.mark.parametrize("make", TERM_FACTORIES, ids=TERM_IDS)
def test_matvec_and_rmatvec_equal_dense_products(make):
    x, y = batch()
    tv = make().evaluate(x, y)
    jac, dense = tv.jacobian, tv.jacobian.to_dense()
    gen = torch.Generator().manual_seed(5)
    u = torch.randn(B, T, N, generator=gen, dtype=F64)
    v = torch.randn(*tv.values.shape, generator=gen, dtype=F64)
    ju = jac.matvec(u)
    assert ju.shape == tv.values.shape
    assert_close(ju.reshape(B, -1), torch.einsum("bij,bj->bi", dense, u.reshape(B, -1)))
    jtv = jac.rmatvec(v)
    assert jtv.shape == (B, T, N)
    assert_close(jtv.reshape(B, -1), torch.einsum("bij,bi->bj", dense, v.reshape(B, -1)))


@pytest.mark.parametrize("make", TERM_FACTORIES, ids=TERM_IDS)
@pytest.mark.parametrize("with_jacobian", [False, True])
def test_values_gradcheck_in_x(make, with_jacobian):
    x, y = batch()
    term = make()
    x = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda xx: term.evaluate(xx, y, jacobian=with_jacobian).values, (x,)
    )


def test_values_gradcheck_in_scene():
    x, y = batch()
    y = y.clone().requires_grad_(True)
    for term in (
        StateTarget("s", indices=[0, 1], target=(1, 3), times="all"),
        dict(TERMS)["function_order0_all"](),
    ):
        assert torch.autograd.gradcheck(lambda yy, t=term: t.evaluate(x, yy).values, (y,))


def test_jacobian_never_depends_on_x0():
    x, y = batch()
    term = Acceleration(from_rest=True)
    shifted = x.clone()
    shifted[:, 0] += 3.0
    # The value of a linear term moves with x_0 but its Jacobian w.r.t. x_{1:T} does not,
    # and the dense Jacobian has exactly T*n columns (no x_0 column).
    a, b = term.evaluate(x, y), term.evaluate(shifted, y)
    assert not torch.allclose(a.values, b.values)
    assert a.jacobian.to_dense().shape[-1] == T * N
    assert_close(a.jacobian.to_dense(), b.jacobian.to_dense(), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# values against their definitions
# --------------------------------------------------------------------------------------------


def _clamped(x, s):
    return x[:, max(s, 0)]


@pytest.mark.parametrize(
    "term, ref",
    [
        (Velocity(), lambda x, y, s: x[:, s] - x[:, s - 1]),
        (
            Acceleration(from_rest=True),
            lambda x, y, s: x[:, s] - 2 * _clamped(x, s - 1) + _clamped(x, s - 2),
        ),
        (
            StateTarget("s", indices=[0, 2], target=(1, 3), times="all"),
            lambda x, y, s: x[:, s][:, [0, 2]] - y[:, 1:3],
        ),
        (FinalState("f", indices=[1], target=[2.0]), lambda x, y, s: x[:, s][:, [1]] - 2.0),
        (
            StateTarget("s", indices=[1], target=[0.5], times="all", scale=-3.0),
            lambda x, y, s: -3.0 * (x[:, s][:, [1]] - 0.5),
        ),
        (
            Linear("l", C1, OFF, order=1),
            lambda x, y, s: torch.cat([x[:, s - 1], x[:, s]], dim=1) @ C1.T + OFF,
        ),
        (
            Function("f", _fn1, dim=2, order=1),
            lambda x, y, s: torch.stack(
                [
                    _fn1(torch.stack([x[b, s - 1], x[b, s]]), y[b], torch.tensor(float(s)))
                    for b in range(B)
                ]
            ),
        ),
    ],
    ids=[
        "velocity",
        "acceleration_clamped",
        "state_target",
        "final_state",
        "state_target_scaled",
        "linear",
        "function",
    ],
)
def test_values_match_definition(term, ref):
    x, y = batch()
    tv = term.evaluate(x, y)
    assert tv.values.shape == (B, len(tv.steps), term.output_dim(N))
    for r, s in enumerate(tv.steps.tolist()):
        assert_close(tv.values[:, r], ref(x, y, s), msg=f"step {s}")


def test_acceleration_at_step_one_reads_x0_twice():
    x, y = batch()
    tv = Acceleration(times=[1], from_rest=True).evaluate(x, y)
    assert tv.jacobian.index.tolist() == [[0, 0, 1]]
    assert_close(tv.values[:, 0], x[:, 1] - x[:, 0])


def test_window_index_clamps_at_zero():
    steps = torch.tensor([1, 2, 5])
    assert window_index(steps, 2).tolist() == [[0, 0, 1], [0, 1, 2], [3, 4, 5]]
    assert window_index(steps, 0).tolist() == [[1], [2], [5]]


def test_empty_times_give_empty_values_and_jacobian():
    x, y = batch()
    tv = Velocity(times=[]).evaluate(x, y)
    assert tv.values.shape == (B, 0, N)
    assert tv.jacobian.to_dense().shape == (B, 0, T * N)
    assert tv.jacobian.rmatvec(tv.values).abs().sum() == 0


@pytest.mark.parametrize("jacobian", [True, False])
def test_empty_batch_gives_empty_values_for_every_term_kind(jacobian):
    # The planner evaluates subsets of its scenes; a subset may be empty. A user Function
    # (traced by vmap) used to fail there with a reshape error.
    x, y = batch()
    fn = Function("user", lambda xw, y: (xw[0] ** 2).sum().reshape(1), dim=1, times=[2, 3])
    for term in (fn, Velocity(), StateTarget("s", target=(0, N), times="all")):
        tv = term.evaluate(x[:0], y[:0], jacobian=jacobian)
        r = len(term.steps(T))
        assert tv.values.shape == (0, r, term.output_dim(N))
        if jacobian:
            assert tv.jacobian.values.shape == (0, r, term.output_dim(N), term.order + 1, N)
        else:
            assert tv.jacobian is None


# --------------------------------------------------------------------------------------------
# times
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "times, expected",
    [
        ("all", [1, 2, 3, 4, 5]),
        ("final", [5]),
        (3, [3]),
        (-1, [5]),
        (-5, [1]),
        ([4, 2, 2, -1], [2, 4, 5]),
        ((1,), [1]),
        (range(2, 5), [2, 3, 4]),
        (range(-3, 0), [3, 4, 5]),
        (slice(None, None, 2), [1, 3, 5]),
        (slice(-2, None), [4, 5]),
        ([], []),
    ],
)
def test_resolve_times(times, expected):
    steps = resolve_times(times, T)
    assert steps.dtype == torch.long
    assert steps.tolist() == expected


@pytest.mark.parametrize("times", [0, 6, -6, [1, 0], [2, 7], range(0, 3), "first", "ALL"])
def test_resolve_times_errors(times):
    with pytest.raises(ConfigError, match=r"outside 1\.\.5|times must be"):
        resolve_times(times, T)


def test_term_steps_follow_horizon():
    term = Velocity(times=-2)
    assert term.steps(4).tolist() == [3]
    assert term.steps(10).tolist() == [9]


# --------------------------------------------------------------------------------------------
# Problem
# --------------------------------------------------------------------------------------------


def small_problem(**kw):
    args = dict(
        horizon=T,
        state_dim=N,
        features=[Velocity(), Acceleration(from_rest=True)],
        equalities=[Linear("pin", [[1.0, 0.0, 0.0]], [-0.5], times=[2, 3])],
        inequalities=[Function("wall", lambda xw, y: xw[0, 1:2] - y[0:1], dim=1, times=[4])],
        scene_dim=P,
    )
    args.update(kw)
    return Problem(**args)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (
            dict(features=[Velocity("a"), Acceleration("a", from_rest=True)]),
            ConfigError,
            "repeated",
        ),
        (dict(equalities=[Linear("velocity", [[1.0, 0, 0]])]), ConfigError, "repeated"),
        (dict(horizon=0), ConfigError, "horizon"),
        (dict(features=[Linear("l", [[1.0, 0.0]])]), ShapeError, "columns"),
        (dict(equalities=[Linear("l", [[1.0] * 5], order=1)]), ShapeError, "columns"),
        (dict(inequalities=[Linear("l", [[1.0] * 3], order=2)]), ShapeError, "columns"),
        (dict(features=[Velocity(indices=[0, 3])]), ShapeError, "out of range"),
        (dict(features=[Velocity(times=[T + 1])]), ConfigError, "outside"),
        (dict(features=[Acceleration(times=0)]), ConfigError, "outside"),
    ],
)
def test_problem_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        small_problem(**kwargs)


def test_problem_rejects_non_terms_with_config_error():
    with pytest.raises(ConfigError, match="Term"):
        small_problem(features=["velocity"])
    with pytest.raises(ConfigError, match="Term"):
        small_problem(inequalities=[object()])


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Linear("l", [1.0, 2.0]), "matrix"),
        (lambda: Linear("l", [[1.0, 2.0]], c=[1.0, 2.0]), r"shape \(1,\)"),
    ],
)
def test_linear_term_shape_errors(make, match):
    with pytest.raises(ShapeError, match=match):
        make()


def test_term_config_errors():
    with pytest.raises(ConfigError, match="order"):
        Term("t", order=-1, dim=1)
    with pytest.raises(ConfigError, match="takes 1"):
        Function("f", lambda xw: xw[0], dim=N)
    with pytest.raises(NotImplementedError):
        Term("t", order=0, dim=None).output_dim(N)


def test_function_wrong_output_size_is_a_shape_error():
    x, y = batch()
    term = Function("f", lambda xw, y: xw[0], dim=N + 1)
    with pytest.raises(ShapeError, match=f"dim={N + 1}"):
        term.evaluate(x, y)
    with pytest.raises(ShapeError, match=f"dim={N + 1}"):
        term.evaluate(x, y, jacobian=False)


@pytest.mark.parametrize(
    "x_shape, y_shape",
    [
        ((B, T, N), (B, P)),  # one state too few
        ((B, T + 1, N + 1), (B, P)),  # wrong n
        ((T + 1, N), (B, P)),  # no batch axis
        ((B, T + 1, N), (B + 1, P)),  # y rows differ
        ((B, T + 1, N), (B, P + 1)),  # scene_dim differs
        ((B, T + 1, N), (P,)),  # y not 2-D
    ],
)
def test_problem_input_shape_errors(x_shape, y_shape):
    problem = small_problem()
    x, y = torch.zeros(x_shape, dtype=F64), torch.zeros(y_shape, dtype=F64)
    for call in (problem.check_inputs, problem.evaluate_features, problem.evaluate_constraints):
        with pytest.raises(ShapeError):
            call(x, y)


def test_problem_evaluates_all_terms():
    problem = small_problem()
    x, y = batch()
    assert problem.has_constraints and not Problem(T, N, [Velocity()]).has_constraints
    assert [t.name for t in problem.terms] == ["velocity", "acceleration", "pin", "wall"]
    feats = problem.evaluate_features(x, y)
    assert [f.values.shape for f in feats] == [(B, T, N), (B, T, N)]
    cons = problem.evaluate_constraints(x, y)
    assert cons.equalities[0].values.shape == (B, 2, 1)
    assert cons.inequalities[0].values.shape == (B, 1, 1)
    expected = torch.maximum(
        (x[:, [2, 3], 0] - 0.5).abs().amax(dim=1), (x[:, 4, 1] - y[:, 0]).clamp(min=0)
    )
    assert_close(cons.max_violation(), expected)


def test_state_target_scene_slice_and_float_pair():
    x, y = batch()
    term = StateTarget("s", indices=[0, 1], target=(0, 2))
    assert_close(term.evaluate(x, y).values[:, 0], x[:, T, :2] - y[:, 0:2])
    # a pair of floats is a fixed target, not a slice of the scene
    fixed = StateTarget("f", indices=[0, 1], target=(1.0, 2.0))
    assert_close(fixed.evaluate(x, y).values[:, 0], x[:, T, :2] - torch.tensor([1.0, 2.0]))


@pytest.mark.parametrize(
    "make",
    [
        lambda: StateTarget("s", indices=[0, 1], target=(0, 3)),
        lambda: StateTarget("s", target=[1.0, 2.0]),
    ],
    ids=["slice_too_wide", "fixed_too_short"],
)
def test_state_target_width_mismatch_is_a_shape_error(make):
    x, y = batch()
    with pytest.raises(ShapeError, match="entries"):
        make().evaluate(x, y)
    with pytest.raises(ShapeError, match="entries"):
        small_problem(features=[make()])


# --------------------------------------------------------------------------------------------
# feasibility checks
# --------------------------------------------------------------------------------------------


def feasible_batch(count=3):
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(count, T + 1, N, generator=gen, dtype=F64)
    y = torch.randn(count, P, generator=gen, dtype=F64)
    x[:, [2, 3], 0] = 0.5  # pin
    x[:, 4, 1] = y[:, 0] - 0.1  # strictly inside the wall
    return x, y


def test_check_feasible_accepts_feasible_demos():
    problem = small_problem()
    x, y = feasible_batch()
    problem.check_feasible(x, y)
    x[:, 4, 1] = y[:, 0]  # touching the wall is feasible
    x[1, 2, 0] += 1e-8  # within the tolerance
    problem.check_feasible(x, y)


def test_check_feasible_names_demo_constraint_and_step():
    problem = small_problem()
    x, y = feasible_batch()
    x[0, 2, 0] += 1e-3
    x[2, 3, 0] -= 0.1  # the worst violation: demo 2, step 3
    with pytest.raises(ConstraintViolationError) as info:
        problem.check_feasible(x, y, names=["a", "b", "c"])
    msg = str(info.value)
    assert "demo 2" in msg and "(c)" in msg
    assert "equality constraint 'pin'" in msg
    assert "step 3" in msg and "0.1" in msg
    with pytest.raises(ConstraintViolationError, match="demo 2 violates"):
        problem.check_feasible(x, y)
    # a looser tolerance lets it through
    problem.check_feasible(x, y, tol=0.2)


def test_check_feasible_reports_inequalities():
    problem = small_problem()
    x, y = feasible_batch()
    x[1, 4, 1] = y[1, 0] + 0.25
    with pytest.raises(ConstraintViolationError) as info:
        problem.check_feasible(x, y)
    msg = str(info.value)
    assert "demo 1" in msg and "inequality constraint 'wall'" in msg and "step 4" in msg
    assert "0.25" in msg


# --------------------------------------------------------------------------------------------
# float32
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", TERM_FACTORIES, ids=TERM_IDS)
def test_float32_path_evaluates(make):
    x64, y64 = batch()
    x32, y32 = x64.to(F32), y64.to(F32)
    term = make()
    tv32, tv64 = term.evaluate(x32, y32), term.evaluate(x64, y64)
    assert tv32.values.dtype == F32 and tv32.jacobian.values.dtype == F32
    assert_close(tv32.values, tv64.values, F32)
    assert_close(tv32.jacobian.to_dense(), tv64.jacobian.to_dense(), F32)
    check_term_jacobian(term, x32, y32)


def test_float32_problem_and_feasibility():
    problem = small_problem()
    x, y = feasible_batch()
    x, y = x.to(F32), y.to(F32)
    feats = problem.evaluate_features(x, y)
    assert all(f.values.dtype == F32 for f in feats)
    cons = problem.evaluate_constraints(x, y)
    assert float(cons.max_violation().max()) <= TOL[F32].atol
    problem.check_feasible(x, y, tol=TOL[F32].atol)


@pytest.mark.parametrize("make", [lambda: StateTarget("s"), lambda: FinalState()])
def test_state_target_needs_a_target(make):
    with pytest.raises(ConfigError, match="give a target"):
        make()


def test_term_steps_are_resolved_once_and_follow_edits():
    from torchikkt.problem import Velocity

    term = Velocity("v", times=[2, 4])
    first = term.steps(6)
    first[0] = 99  # callers get their own copy
    assert term.steps(6).tolist() == [2, 4]
    assert term.steps(6) is not term.steps(6)
    term.times.append(5)  # a list edited in place is seen
    assert term.steps(6).tolist() == [2, 4, 5]
    term.times = range(1, 4)
    assert term.steps(6).tolist() == [1, 2, 3]
    term.times = "all"
    assert term.steps(3).tolist() == [1, 2, 3] and term.steps(5).tolist() == [1, 2, 3, 4, 5]
    term.times = [7]
    with pytest.raises(ConfigError, match="outside"):
        term.steps(5)


def test_window_data_is_cached_and_follows_edits():
    cpu = torch.device("cpu")
    term = Velocity("v", times=[2, 4])
    steps, index, t = term.window_data(6, cpu, F64)
    assert steps.tolist() == [2, 4] and t.dtype == F64 and t.tolist() == [2.0, 4.0]
    assert torch.equal(index, window_index(steps, 1))
    assert term.window_data(6, cpu, F64)[1] is index  # shared, not recomputed
    assert term.window_data(6, cpu, F32)[2].dtype == F32
    term.times.append(5)  # a list edited in place is seen
    assert term.window_data(6, cpu, F64)[0].tolist() == [2, 4, 5]
    term.order = 2  # so is the order
    assert term.window_data(6, cpu, F64)[1].tolist() == [[0, 1, 2], [2, 3, 4], [3, 4, 5]]

    # a subclass that overrides steps() is asked every time
    class EveryOther(Velocity):
        def steps(self, horizon):
            return super().steps(horizon)[::2]

    other = EveryOther("o", times="all")
    assert other.window_data(4, cpu, F64)[0].tolist() == [1, 3]
    assert other.window_data(4, cpu, F64)[1] is not other.window_data(4, cpu, F64)[1]
    # the acceleration's steps are cached by its times and from_rest
    acc = Acceleration("a", from_rest=False)
    assert acc.window_data(4, cpu, F64)[0].tolist() == [2, 3, 4]
    assert acc.window_data(4, cpu, F64)[1] is acc.window_data(4, cpu, F64)[1]
    acc.from_rest = True
    assert acc.window_data(4, cpu, F64)[0].tolist() == [1, 2, 3, 4]


def test_last_input_memo_keeps_keys_by_reference_and_sees_writes():
    from torchikkt.problem.reuse import LastInputMemo, evaluation_scope

    memo = LastInputMemo()
    x = torch.arange(12, dtype=F64).reshape(4, 3)
    with evaluation_scope():
        memo.put((x,), "four")
        assert memo.get((x,)) == "four" and memo.get((x.clone(),)) == "four"
        assert memo.get((x + 1,)) is None
        index, got = memo.rows((x[[2, 0]].clone(),))
        assert got == "four" and index.tolist() == [2, 0]
        assert memo.rows((x,)) is None  # as many rows: not a subset (get answers that)
        x[1:][0, 0] += 1.0  # written in place through a view: the stored result is stale
        assert memo.get((x,)) is None and memo.get((x.clone(),)) is None
        with torch.inference_mode():
            z = torch.ones(2, 3, dtype=F64)  # no version counter: a private copy is kept
            memo.put((z,), "copied")
        assert memo.get((torch.ones(2, 3, dtype=F64),)) == "copied"
    with evaluation_scope():  # a new scope starts empty
        assert memo.get((torch.ones(2, 3, dtype=F64),)) is None


def test_repeat_and_tile_rows_match_torch():
    from torchikkt.problem.windows import repeat_rows, tile_rows

    y = torch.randn(3, 4, dtype=F64)
    t = torch.arange(1.0, 4.0, dtype=F64)
    for r in (1, 2, 5):
        assert torch.equal(repeat_rows(y, r), y.repeat_interleave(r, dim=0))
        assert torch.equal(tile_rows(t, r), t.repeat(r))
        assert torch.equal(tile_rows(y, r), y.repeat(r, 1))
    assert repeat_rows(y[:0], 3).shape == (0, 4) and tile_rows(t, 0).shape == (0,)


def test_a_scaled_term_reads_the_scene_slices_of_the_term_it_wraps():
    from torchikkt.errors import ShapeError
    from torchikkt.problem import Problem, Scaled, StateTarget

    inner = StateTarget("via", indices=[0, 1], target=(2, 4), times=[3])  # y[2:4]
    scaled = Scaled(inner, 100.0)
    assert scaled.scene_slices() == [(2, 4)]
    with pytest.raises(ShapeError, match=r"reads y\[2:4\] but the scenes have p=3"):
        Problem(5, 2, [], [scaled], [], scene_dim=3)
    Problem(5, 2, [], [scaled], [], scene_dim=4)
    fixed = StateTarget("via", indices=[0, 1], target=[0.1, 0.2], times=[3])
    wrapped = Scaled(fixed, 100.0)
    assert wrapped.scene_slices() == [] and wrapped.scene_free
    fixed.y_slice, fixed.target = (0, 2), None  # set after it was made: the scene's now
    assert wrapped.scene_slices() == [(0, 2)]
