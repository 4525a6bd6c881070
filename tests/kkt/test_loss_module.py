"""KKTLoss as a torch loss module: buffers, device/dtype moves, state dicts, grad modes,
reductions, Lightning steps, user costs on problems without features, the gradient hook.

The reference for every value is the same loss computed in the plain way (float64, grad on,
demos passed to the call), which tests/test_kkt.py checks against explicit least squares.
"""

from __future__ import annotations

import pytest
import torch
from helpers import F64, HORIZON, STATE_DIM, assert_close, point_equalities, point_problem
from test_multipliers_and_loss import QuadraticFormCost, random_demos, squared_cost

from torchikkt.costs import KernelCost, SquaredFeatureCost
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.kkt import KKTLoss, active_sets
from torchikkt.problem import Problem


def _setup(nonneg: bool = False):
    problem = point_problem("ineq")
    x, y = random_demos()
    return problem, x, y, KKTLoss(problem, x, y, nonneg=nonneg)


# --------------------------------------------------------------------------------------------
# buffers, state dicts, moves
# --------------------------------------------------------------------------------------------


def test_demos_are_buffers_in_the_state_dict():
    _, x, y, fn = _setup()
    state = fn.state_dict()
    assert set(state) == {"x", "y"}
    assert_close(state["x"], x, rtol=0, atol=0)
    assert_close(state["y"], y, rtol=0, atol=0)
    assert {n for n, _ in fn.named_buffers()} == {"x", "y"}
    assert "demos=(4, 7, 2)" in repr(fn)


def test_load_state_dict_restores_demos_into_an_empty_loss():
    problem, x, y, fn = _setup()
    cost = squared_cost()
    ref = fn(cost).loss
    empty = KKTLoss(problem)
    assert empty.state_dict() == {}
    with pytest.raises(ShapeError, match="no demos"):
        empty(cost)
    empty.load_state_dict(fn.state_dict())
    assert_close(empty(cost).loss, ref, rtol=0, atol=0)
    # a state dict with a different number of demos replaces them (and the active sets)
    two = KKTLoss(problem, x[:2], y[:2])
    fn.load_state_dict(two.state_dict())
    assert fn.x.shape[0] == 2
    assert_close(fn(cost).loss, KKTLoss(problem)(cost, x[:2], y[:2]).loss, rtol=0, atol=0)


def test_load_state_dict_checks_the_demos_against_the_problem():
    problem, x, y, fn = _setup()
    bad = {"x": x[:, :3], "y": y}
    with pytest.raises(ShapeError, match="expected trajectories"):
        fn.load_state_dict(bad)


def test_dtype_move_casts_demos_and_recomputes_active_sets():
    problem, x, y, fn = _setup(nonneg=True)
    cost = squared_cost()
    ref = fn(cost).loss
    fn32 = fn.to(torch.float32)
    assert fn32 is fn and fn.x.dtype == torch.float32 and fn.y.dtype == torch.float32
    cost32 = squared_cost().to(torch.float32)
    out = fn(cost32)
    assert out.loss.dtype == torch.float32
    assert all(m.dtype == torch.float32 for m in out.multipliers)
    assert_close(out.loss, ref, torch.float32)
    fn.double()  # back to float64 (demos rounded to float32 on the way)
    rounded = KKTLoss(problem, x.float().double(), y.float().double(), nonneg=True)
    assert fn.x.dtype == F64
    assert_close(fn(cost).loss, rounded(cost).loss, rtol=0, atol=0)


def test_device_move_takes_the_demos_along():
    """``.to(device)`` moves the buffers (the meta device stands in for an accelerator)."""
    _, _, _, fn = _setup()
    fn.to("meta")
    assert fn.x.device.type == "meta" and fn.y.device.type == "meta"


def test_in_place_change_of_the_demos_refreshes_the_active_sets():
    problem, x, y, _ = _setup()
    fn = KKTLoss(problem, x.clone(), y)
    cost = squared_cost()
    fn(cost)
    with torch.no_grad():
        fn.x.mul_(1.5)
    assert_close(fn(cost).loss, KKTLoss(problem)(cost, 1.5 * x, y).loss, rtol=0, atol=0)


def test_set_demos_replaces_and_checks():
    problem, x, y, fn = _setup()
    cost = squared_cost()
    fn.set_demos(x[1:], y[1:])
    assert_close(fn(cost).loss, KKTLoss(problem)(cost, x[1:], y[1:]).loss, rtol=0, atol=0)
    with pytest.raises(ShapeError):
        fn.set_demos(x[:, :, :1], y)
    with pytest.raises(ShapeError, match="no demos x"):
        KKTLoss(problem, y=y)


def test_created_tensors_follow_the_input_device():
    """The row-kind mask of the active sets lives on the Jacobian's device, and the kernel
    cost's initial guess is built on the start states' device (meta: shapes only)."""
    problem = point_problem("ineq")
    x, y = random_demos()
    for aset in active_sets(problem, x, y):
        assert aset.inequality.device == aset.jacobian.device
    kernel = KernelCost(x, y, width=1.0).to("meta")
    guess = kernel.initial_guess(x[:, 0].to("meta"), y.to("meta"))
    assert guess.device.type == "meta" and tuple(guess.shape) == tuple(x.shape)


# --------------------------------------------------------------------------------------------
# grad modes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["inference_mode", "no_grad"])
@pytest.mark.parametrize("nonneg", [False, True])
def test_value_without_gradients_under_inference_mode_and_no_grad(mode, nonneg):
    _, x, y, fn = _setup(nonneg=nonneg)
    cost = QuadraticFormCost()
    ref = fn(cost)
    context = torch.inference_mode() if mode == "inference_mode" else torch.no_grad()
    with context:
        held = fn(cost)
        passed = fn(cost, x.clone(), y.clone())  # inference tensors under inference_mode
    for out in (held, passed):
        assert not out.loss.requires_grad and out.loss.grad_fn is None
        assert not out.stationarity.requires_grad
        assert_close(out.loss, ref.loss, rtol=0, atol=0)
        assert_close(out.residuals, ref.residuals, rtol=0, atol=0)
        for a, b in zip(out.multipliers, ref.multipliers):
            assert_close(a, b, rtol=0, atol=0)


def test_demos_set_inside_inference_mode_still_work():
    _, x, y, fn = _setup()
    cost = squared_cost()
    ref = fn(cost).loss
    with torch.inference_mode():
        fn.set_demos(x.clone(), y.clone())  # the buffers are now inference tensors
        assert fn.x.is_inference()
        assert_close(fn(cost).loss, ref, rtol=0, atol=0)
    assert_close(fn(cost).loss, ref, rtol=0, atol=0)  # and outside it, with gradients
    assert fn(cost).loss.requires_grad


# --------------------------------------------------------------------------------------------
# reductions and the output mapping
# --------------------------------------------------------------------------------------------


def test_reductions():
    problem, x, y, _ = _setup()
    cost = squared_cost()
    outs = {r: KKTLoss(problem, x, y, reduction=r)(cost) for r in ("sum", "mean", "none")}
    per = outs["none"].loss
    assert per.shape == (4,)
    assert_close(per, outs["sum"].residuals, rtol=0, atol=0)
    assert_close(outs["sum"].loss, per.sum(), rtol=0, atol=0)
    assert_close(outs["mean"].loss, per.mean(), rtol=0, atol=0)
    # "none" is differentiable per demo
    (g,) = torch.autograd.grad(per[2], [next(cost.parameters())])
    assert g.abs().max() > 0
    with pytest.raises(ConfigError, match="reduction must be one of"):
        KKTLoss(problem, reduction="avg")


def test_output_is_a_mapping_with_a_loss_key():
    _, _, _, fn = _setup()
    out = fn(squared_cost())
    assert list(out) == [
        "loss",
        "residuals",
        "stationarity",
        "multipliers",
        "labels",
        "feasibility",
    ]
    assert out["loss"] is out.loss and len(out) == 6 and dict(out)["residuals"] is out.residuals
    with pytest.raises(KeyError):
        out["nothing"]


def test_returning_the_output_from_a_lightning_training_step(tmp_path):
    """Lightning accepts the output (a mapping with ``loss``), trains on it, and validates
    under its default ``inference_mode=True``."""
    import lightning.pytorch as pl
    from torch.utils.data import DataLoader, TensorDataset

    problem, x, y, fn = _setup()

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.cost = QuadraticFormCost()
            self.loss = fn

        def training_step(self, batch, _):
            return self.loss(self.cost)

        def validation_step(self, batch, _):
            out = self.loss(self.cost)
            self.log("val_loss", out.loss)
            return out

        def configure_optimizers(self):
            return torch.optim.Adam(self.cost.parameters(), lr=1e-2)

    module = Module()
    before = module.loss(module.cost).loss.item()
    loader = DataLoader(TensorDataset(torch.zeros(1)), batch_size=1)
    trainer = pl.Trainer(
        max_steps=3,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        accelerator="cpu",
    )
    trainer.fit(module, loader)
    after = module.loss(module.cost).loss.item()
    assert after < before
    (metrics,) = trainer.validate(module, loader, verbose=False)
    assert metrics["val_loss"] == pytest.approx(after, rel=1e-6)
    # the loss module travels in the checkpointed state dict
    assert {"loss.x", "loss.y"} <= set(module.state_dict())


# --------------------------------------------------------------------------------------------
# user costs, problems without features, the gradient hook
# --------------------------------------------------------------------------------------------


def test_a_problem_without_features_serves_a_users_cost():
    x, y = random_demos()
    bare = Problem(HORIZON, STATE_DIM, [], point_equalities())
    full = point_problem("eq")
    cost = QuadraticFormCost()
    assert_close(KKTLoss(bare, x, y)(cost).loss, KKTLoss(full, x, y)(cost).loss, rtol=0, atol=0)
    with pytest.raises(ConfigError, match="at least one feature"):
        SquaredFeatureCost.from_problem(bare)


class _AnalyticCost(QuadraticFormCost):
    """The quadratic form with its gradient written out (the ``gradient()`` hook)."""

    calls = 0

    def gradient(self, x, y, *, create_graph=False):
        type(self).calls += 1
        v = x[:, 1:] - x[:, :-1]  # v_t = x_t - x_{t-1}, t = 1..T
        gv = 2.0 * v @ (self.L @ self.L.T)  # ∂/∂v_t; symmetric matrix
        g = gv.clone()
        g[:, :-1] -= gv[:, 1:]  # x_t also enters v_{t+1} with a minus sign
        g[:, -1] += 2.0 * self.s**2 * (x[:, -1] - y[:, :2])
        return g


def test_gradient_hook_replaces_autograd_and_is_checked():
    _, _, _, fn = _setup()
    auto, hooked = QuadraticFormCost(), _AnalyticCost()
    a, b = fn(auto), fn(hooked)
    assert _AnalyticCost.calls == 1
    assert_close(b.loss, a.loss)
    ga = torch.autograd.grad(a.loss, list(auto.parameters()))
    gb = torch.autograd.grad(b.loss, list(hooked.parameters()))
    for u, v in zip(ga, gb):
        assert_close(u, v)

    class Wrong(QuadraticFormCost):
        def gradient(self, x, y, *, create_graph=False):
            return x

    with pytest.raises(ShapeError, match="cost.gradient"):
        fn(Wrong())


def test_from_problem_takes_the_features_once():
    problem = point_problem("ineq")
    cost = SquaredFeatureCost.from_problem(problem, {"acc": "shared"}, default="direct")
    assert [f.name for f in cost.features] == [f.name for f in problem.features]
    assert cost.horizon == problem.horizon
    assert cost.weight_map("acc").rho.numel() == 1
    assert cost.weight_map("vel").rho.numel() == HORIZON
    assert next(cost.parameters()).dtype == F64
