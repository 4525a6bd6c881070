"""The README's and the docs' Python examples run as written (from the repository root),
and what they print is what the pages say. Reference pages are checked against the code
in tests/test_docs_reference.py."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SNIPPET = re.compile(r'^--8<-- "([^"]+)"$', flags=re.M)


def python_blocks(path: Path, section: str | None = None) -> list[str]:
    """The ```python blocks of a Markdown file (of one ``## section`` if given), with
    pymdownx.snippets lines (``--8<-- "file"``) replaced by the file, as mkdocs does."""
    text = path.read_text()
    if section is not None:
        start = text.index(section)
        end = text.find("\n## ", start + len(section))
        text = text[start : end if end > 0 else None]
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    return [SNIPPET.sub(lambda m: (ROOT / m.group(1)).read_text(), b) for b in blocks]


def run_blocks(path: Path, monkeypatch, section: str | None = None) -> dict:
    blocks = python_blocks(path, section)
    assert blocks, f"{path.relative_to(ROOT)} has no python blocks"
    monkeypatch.chdir(ROOT)
    scope: dict = {"__name__": "__docs__"}
    for code in blocks:
        exec(compile(code, str(path.relative_to(ROOT)), "exec"), scope)  # noqa: S102
    return scope


def guide(name: str) -> Path:
    return DOCS / "guides" / f"{name}.md"


def _check_point2d_fit(scope: dict) -> None:
    result = scope["result"]
    # the features, constraints and maps recover the hidden point2d weights
    assert result.relevant_features == ["acceleration", "goal", "via"]
    via = result.feature_weights["via"]
    torch.testing.assert_close(via / via.sum(), torch.tensor([0.25, 0.5, 0.25], dtype=via.dtype))


# --- README ----------------------------------------------------------------------------


def test_readme_example_runs(monkeypatch):
    scope = run_blocks(ROOT / "README.md", monkeypatch, "## Python")
    _check_point2d_fit(scope)
    plans, demos = scope["plans"], scope["demos"]
    assert plans.all_converged
    assert float((plans.x - demos.x).abs().max()) > 0.1  # the new goals moved the plans
    initial = scope["loss_fn"](scope["MyCost"](2)).loss.detach()
    assert float(scope["out"].loss.detach()) < 0.5 * float(initial)


def test_readme_links_to_files_that_exist():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?:data|recipes|tests|torchikkt|docs|benchmarks)/[^)\s#]+)", text)
    assert len(links) >= 5
    missing = [link for link in links if not (ROOT / link).exists()]
    assert not missing, missing


def test_readme_stays_the_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    # .ci/run runs the README's test command verbatim
    command = re.search(r"## Tests\n\n```bash\n(python -m pytest[^\n]*)\n```", text)
    assert command is not None, "the README's Tests section shows one pytest command"
    ci_lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert command.group(1) in ci_lines
    assert "mkdocs serve" in text


# --- guides ----------------------------------------------------------------------------


def test_every_guide_has_examples_that_this_file_runs():
    names = {p.stem for p in (DOCS / "guides").glob("*.md")}
    tested = {
        n[len("test_guide_") :].replace("_", "-") for n in globals() if n.startswith("test_guide_")
    }
    assert names <= tested, f"guides without a test here: {sorted(names - tested)}"
    for name in names:
        assert python_blocks(guide(name)), f"docs/guides/{name}.md has no python block"


def test_guide_reliability(monkeypatch, capsys):
    scope = run_blocks(guide("reliability"), monkeypatch)
    assert "earlier fit run" in scope["refused"]
    assert sorted(scope["read_manifest"](scope["out"])) == ["table.txt"]
    assert "pickled objects outside" in capsys.readouterr().out


def test_guide_fit(monkeypatch):
    scope = run_blocks(guide("fit"), monkeypatch)
    _check_point2d_fit(scope)
    assert scope["lam_contact"].shape == (3, 3, 1)
    assert scope["ident"].identifiable
    assert os.path.exists(ROOT / "data" / "point2d" / "demos.npz")


def test_guide_cli(monkeypatch):
    scope = run_blocks(guide("cli"), monkeypatch)
    assert scope["err"] < 1e-6  # FitResult.compare against the point2d truth
    assert scope["tagged"].y_field("goal").shape == (2, 2)


def test_guide_plan(monkeypatch):
    scope = run_blocks(guide("plan"), monkeypatch)
    plans, again, demos = scope["plans"], scope["again"], scope["demos"]
    # new goals converge with non-negative inequality multipliers, and the demo scenes
    # give the demos back (they were planned with the weights the fit recovered)
    assert plans.all_converged and again.all_converged
    assert float(scope["lam_above"].min()) >= 0.0
    assert scope["contact_forces"].shape[:2] == (demos.x.shape[0], 3)
    assert float(plans.violation.max()) <= 1e-10 and float(plans.stationarity.max()) <= 1e-9
    assert float((plans.x - demos.x).abs().max()) > 0.1
    torch.testing.assert_close(again.x, demos.x, rtol=0, atol=1e-7)
    torch.testing.assert_close(scope["warm"].x, demos.x, rtol=0, atol=1e-7)
    # made demos with hidden weights come back
    back = scope["back"].rho
    want = torch.tensor([1.0, 50.0, 5.0], dtype=back.dtype)
    torch.testing.assert_close(back / back[0], want, rtol=1e-6, atol=0)
    assert scope["CountingBackend"].calls > 0 and scope["counted"].all_converged
    bad = scope["bad"]  # the Statuses section: two targets on one step
    assert bad.status == ("infeasible",)
    assert "here (step 5)" in bad.messages[0] and "there (step 5)" in bad.messages[0]


def test_guide_kkt_loss(monkeypatch):
    scope = run_blocks(guide("kkt-loss"), monkeypatch)
    initial = scope["loss_fn"](scope["MyCost"](2)).loss.detach()
    assert float(scope["out"].loss.detach()) < 0.5 * float(initial)
    assert scope["per_demo"].shape == (3,) and not scope["per_demo"].requires_grad


def test_guide_dynamics(monkeypatch):
    scope = run_blocks(guide("dynamics"), monkeypatch)
    joint = scope["joint"]
    torch.testing.assert_close(joint.theta, torch.tensor([1.5, 2.0, 0.3]).to(joint.theta))
    assert joint.identifiability.identifiable and joint.objective <= 1e-20


def test_guide_robot(monkeypatch):
    scope = run_blocks(guide("robot"), monkeypatch)
    result, demos, y = scope["result"], scope["demos"], scope["y"]
    per_step = torch.stack(
        [result.feature_weights[k][0] for k in ("acceleration", "velocity", "hover")]
    )
    want = torch.tensor([1.0, 0.1, 20.0], dtype=per_step.dtype)
    torch.testing.assert_close(per_step / per_step.sum(), want / want.sum(), rtol=0, atol=1e-9)
    assert result.feature_weights["acceleration"].numel() == scope["T"] - 1  # from_rest=False
    # the touch equality holds on the demos: the tool tip is at y[0:3] at T
    pose = scope["arm"].link_pose(demos.x[:, -1], "ee")
    tip = pose[:, :3, :3] @ torch.tensor(scope["tool"], dtype=pose.dtype) + pose[:, :3, 3]
    torch.testing.assert_close(tip, y[:, :3], rtol=0, atol=1e-9)


def test_guide_lerobot(monkeypatch, capsys):
    pytest.importorskip("pyarrow")
    scope = run_blocks(guide("lerobot"), monkeypatch)
    try:
        printed = capsys.readouterr().out
        text = (DOCS / "guides" / "lerobot.md").read_text()
        shown = "".join(re.findall(r"```text\n(.*?)```", text, flags=re.S))
        assert printed == shown  # the page shows what the examples print
        assert scope["demos"].x.shape == (3, 21, 3) and scope["back"].y_fields == (("goal", 2),)
    finally:
        import shutil

        shutil.rmtree(scope["out"].parent, ignore_errors=True)


def test_guide_viewer(monkeypatch):
    scope = run_blocks(guide("viewer"), monkeypatch)
    view, mine = scope["view"], scope["mine"]
    assert view.links == [f"link_{i}" for i in range(8)]
    assert view.active[0] == {"touch": [16], "joint_limits": []}
    assert "MeshCat.Viewer" in scope["page"] and len(mine.tracks) == 1
    assert (ROOT / "docs" / "assets" / "viewer.png").stat().st_size > 20000


def test_guide_lightning(monkeypatch):
    pytest.importorskip("lightning")
    scope = run_blocks(guide("lightning"), monkeypatch)
    report = scope["report"]
    assert report["front_end"] == "lightning"
    assert report["truth_rel_error"] < 1e-10
    assert max(report["plans"]["rmse"]) < 1e-10


# --- other pages with examples ---------------------------------------------------------


@pytest.mark.parametrize(
    "page",
    sorted(
        str(p.relative_to(DOCS))
        for p in DOCS.rglob("*.md")
        if p.parent.name != "guides"
        and p.name != "architecture.md"  # test_architecture_worked_examples
        and "```python" in p.read_text()
    ),
)
def test_other_pages_examples_run(page, monkeypatch):
    run_blocks(DOCS / page, monkeypatch)


def test_architecture_worked_examples(monkeypatch):
    from torchikkt.problem.registry import TERM_TYPES

    try:
        scope = run_blocks(DOCS / "architecture.md", monkeypatch)
    finally:  # the example registers a recipe term type: leave the registry as it was
        registered = TERM_TYPES.pop("height_above", None)
    assert registered is scope["height_term"]
    # the ramp map: weights linear over the via steps, fitted exactly
    via = scope["by_ramp"].feature_weights["via"]
    torch.testing.assert_close(via[1], (via[0] + via[2]) / 2)
    assert scope["by_ramp"].status.startswith("optimal")
    # the robot feature equals Position's z coordinate minus y[0], value and Jacobian
    ours, ref = scope["ours"], scope["ref"]
    torch.testing.assert_close(ours.values, ref.values, rtol=0, atol=1e-12)
    torch.testing.assert_close(ours.jacobian.values, ref.jacobian.values, rtol=0, atol=1e-10)
    # the backend plans what the LAPACK one plans
    dense, lapack = scope["dense"], scope["lapack"]
    assert dense.all_converged and lapack.all_converged
    torch.testing.assert_close(dense.x, lapack.x, rtol=0, atol=1e-8)
