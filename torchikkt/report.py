"""``report.json``: one layout for both front ends (``torchikkt fit`` on an exact-fit recipe
and on a LightningCLI recipe), with a schema version.

Every key is always present; a key that does not apply to a run is ``null``. Readers should
check ``schema`` and refuse a ``schema_version`` newer than they know. The keys
(:data:`REPORT_KEYS`, documented in the docs' report.json reference):

``schema``
    always ``"torchikkt.report"``.
``schema_version``
    :data:`REPORT_VERSION` (an integer; bumped when a key changes meaning or is removed).
``recipe``
    the recipe's name (exact-fit: its ``name``; Lightning: the logger's run name, with
    ``--output DIR`` the name of ``DIR``).
``front_end``
    ``"exact"`` or ``"lightning"``.
``cost``
    the learned cost's class (``SquaredFeatureCost``, ``KernelCost``, ``NeuralCost``).
``demos``
    ``{"D", "T", "n", "p"}`` of the training demos.
``params``
    number of learned parameters.
``fit``
    the fit's facts: exact-fit recipes :meth:`~torchikkt.kkt.FitResult.to_dict` (status,
    method, loss, seconds, residuals, relevant_features, QP checks, polished, curvature, rho,
    feature_weights, steps); Lightning recipes the exact solve before training (``width``,
    ``cv``, ``sign`` of the kernel; the QP's status of the linear module) or ``null``.
``feature_weights``
    feature name -> weights over its active steps, normalized to ``Σ w = 1`` (squared-
    feature costs), else ``null``.
``truth_rel_error``
    ``‖w − w_true‖ / ‖w_true‖`` against the recipe's hidden ``truth`` weights (both
    normalized), or ``null`` without them.
``identifiability``
    :meth:`~torchikkt.kkt.Identifiability.to_dict` when asked for (``fit.identifiability``),
    else ``null``.
``kkt_loss``
    ``{"train", "val", "initial_train"}``: mean per-demo ``‖∇ₓL‖²`` on the training demos,
    on the held-out demos (``null`` without), and before training (``null`` where there is
    no training loop).
``plans``
    ``{"on", "rmse", "status", "initial_guess_rmse", "baseline_rmse", "messages"}``: plans
    of the held-out (else the training) demos' scenes with the learned cost, their RMSE to
    the demos, the planner's status per scene, the RMSE of the planner's start and of the
    initial cost's plans (``null`` where there is none), and per scene the planner's
    message (:attr:`~torchikkt.plan.PlanResult.messages`: why it stopped where the status
    alone does not say, e.g. the conflicting constraints of an ``infeasible`` scene; ``""``
    elsewhere); ``null`` when not evaluated. An
    exact fit's report gets it from ``torchikkt plan`` (with the default cost, the fit's
    ``cost.npz``): ``on: "scenes"`` (the recipe's ``scenes``), ``status`` and ``messages``
    per scene (as ``plan.json``'s ``message``), the
    RMSEs ``null`` (new scenes have no demos), and the plan's files join ``files`` as
    ``plan_trajectories``, ``plan_report``, ``plan_plot``; before a plan it is ``null``.
    Keys are never dropped: a value that does not apply is ``null``.
``training``
    ``{"global_step", "checkpoint", "plot_error"}`` of a Lightning run (``plot_error``:
    ``null`` unless writing the plots failed), else ``null``.
``files``
    name -> path of every file the run wrote (``report`` included).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import SchemaError

__all__ = ["REPORT_KEYS", "REPORT_SCHEMA", "REPORT_VERSION", "new_report", "read_report"]

REPORT_SCHEMA = "torchikkt.report"
REPORT_VERSION = 1
REPORT_KEYS = (
    "schema",
    "schema_version",
    "recipe",
    "front_end",
    "cost",
    "demos",
    "params",
    "fit",
    "feature_weights",
    "truth_rel_error",
    "identifiability",
    "kkt_loss",
    "plans",
    "training",
    "files",
)
"""The keys of every ``report.json``, in their order."""


def new_report(
    front_end: str, recipe: str, cost: str, demos: dict[str, int], **values: Any
) -> dict[str, Any]:
    """A report with every key of :data:`REPORT_KEYS` (``null`` unless given).

    Args:
        front_end: ``"exact"`` or ``"lightning"``.
        recipe: the recipe's name.
        cost: the learned cost's class name.
        demos: ``{"D", "T", "n", "p"}`` of the training demos.
        values: the other keys.

    Raises:
        SchemaError: a key that is not in :data:`REPORT_KEYS`.
    """
    unknown = sorted(set(values) - set(REPORT_KEYS))
    if unknown:
        raise SchemaError(f"report keys {unknown} are not in the schema; known: {REPORT_KEYS}")
    rep: dict[str, Any] = dict.fromkeys(REPORT_KEYS)
    rep.update(
        schema=REPORT_SCHEMA,
        schema_version=REPORT_VERSION,
        recipe=recipe,
        front_end=front_end,
        cost=cost,
        demos=dict(demos),
        kkt_loss={"train": None, "val": None, "initial_train": None},
        files={},
    )
    rep.update(values)
    return rep


def read_report(path: str | Path) -> dict[str, Any]:
    """Read a ``report.json`` and check its schema.

    Raises:
        SchemaError: not a torchikkt report, or a newer schema version than this torchikkt.
    """
    rep = json.loads(Path(path).read_text())
    if not isinstance(rep, dict) or rep.get("schema") != REPORT_SCHEMA:
        raise SchemaError(f"{path}: not a torchikkt report (schema {REPORT_SCHEMA!r})")
    if int(rep.get("schema_version", 0)) > REPORT_VERSION:
        raise SchemaError(
            f"{path}: report schema_version {rep['schema_version']} is newer than this "
            f"torchikkt's ({REPORT_VERSION}); upgrade torchikkt"
        )
    return rep
