"""The docs' formulas are MathML, made when the site is built (docs/hooks.py); the site loads
nothing from the network (no KaTeX from a CDN, no Google Fonts)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _hooks():
    pytest.importorskip("latex2mathml")
    pytest.importorskip("mkdocs")
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PAGE = SimpleNamespace(file=SimpleNamespace(src_uri="concepts/x.md"))


def test_inline_and_display_formulas_become_mathml():
    hooks = _hooks()
    html = (
        '<p>a <span class="arithmatex">\\(x_t &lt; y\\)</span> b</p>\n'
        '<div class="arithmatex">\\[\n\\sum_t w_t \\phi_t(x)\n\\]</div>'
    )
    out = hooks.on_page_content(html, PAGE, {}, None)
    assert 'arithmatex">\\(' not in out and "\\[" not in out  # no TeX left for a script
    inline, block = re.findall(r'<math [^>]*display="(\w+)"', out)
    assert (inline, block) == ("inline", "block")
    assert "<mo>&#x0003C;</mo>" in out  # the escaped < is the TeX's <, not markup
    assert out.startswith("<p>a <span") and out.count("<math ") == 2


def test_a_formula_that_cannot_be_converted_fails_the_build_naming_it():
    from mkdocs.exceptions import PluginError

    hooks = _hooks()
    with pytest.raises(PluginError, match=r"concepts/x\.md: cannot render the formula .*x\^"):
        hooks.on_page_content('<span class="arithmatex">\\(x^\\)</span>', PAGE, {}, None)
    # a command it does not know would be drawn as its name: refused too
    with pytest.raises(PluginError, match=r"\\arg is no command latex2mathml knows"):
        hooks.on_page_content('<div class="arithmatex">\\[\\arg\\min_x f\\]</div>', PAGE, {}, None)
    hooks.on_page_content('<span class="arithmatex">\\(\\argmin_x f\\)</span>', PAGE, {}, None)


def _markdown_extensions() -> tuple[list, dict]:
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text().split("\nplugins:")[0])
    names, options = [], {}
    for entry in config["markdown_extensions"]:
        name, opts = next(iter(entry.items())) if isinstance(entry, dict) else (entry, None)
        names.append(name)
        if opts:
            options[name] = opts
    return names, options


def test_every_formula_of_the_docs_converts():
    """Each page through the site's markdown extensions and the hook: every formula
    arithmatex finds becomes MathML (the build would fail on one that does not)."""
    import markdown

    hooks = _hooks()
    names, options = _markdown_extensions()
    total = 0
    for page in sorted((ROOT / "docs").rglob("*.md")):
        html = markdown.markdown(page.read_text(), extensions=names, extension_configs=options)
        found = len(hooks.MATH.findall(html))
        out = hooks.on_page_content(html, PAGE, {}, None)
        assert out.count("<math ") == found, page
        total += found
    assert total > 100  # the concept pages' formulas: the walk saw them


def test_the_site_loads_nothing_from_the_network():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text().split("\nplugins:")[0])
    assert config["theme"].get("font") is False  # Material's default loads Google Fonts
    for key in ("extra_javascript", "extra_css"):
        for item in config.get(key) or []:
            assert not re.match(r"(https?:)?//", str(item)), (key, item)
    assert not (ROOT / "docs" / "javascripts" / "katex.js").exists()
