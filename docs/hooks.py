"""mkdocs hooks: the figures of data/figures/ are served under figures/ without a copy, and
the math is MathML, rendered when the site is built.

``pymdownx.arithmatex`` (``generic: true``) leaves each formula of a page as
``<span class="arithmatex">\\(...\\)</span>`` (inline) or ``<div class="arithmatex">\\[...\\]
</div>`` (display); :func:`on_page_content` replaces each by the MathML that ``latex2mathml``
converts it to, which browsers draw natively. So the site loads no script, style or font
from anywhere (it once loaded KaTeX from a CDN), and a formula ``latex2mathml`` cannot
convert fails the build, naming the page and the formula.
"""

from __future__ import annotations

import html
import re
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]

MATH = re.compile(r'<(?P<tag>span|div) class="arithmatex">(?P<tex>.*?)</(?P=tag)>', re.DOTALL)
"""A formula as arithmatex writes it (its TeX HTML-escaped, with its delimiters)."""

DELIMITERS = (("\\(", "\\)", "inline"), ("\\[", "\\]", "block"), ("$$", "$$", "block"))
"""The delimiters arithmatex keeps around the TeX, and how each is displayed."""


UNKNOWN = re.compile(r">[^<]*?(\\[A-Za-z]+)[^<]*<")
"""A TeX command left as text in the MathML (one the converter passed through)."""


def to_mathml(tex: str) -> str:
    """The MathML of one arithmatex formula (``tex`` with its delimiters, HTML-escaped)."""
    from latex2mathml.converter import convert

    text = html.unescape(tex).strip()
    for left, right, display in DELIMITERS:
        if text.startswith(left) and text.endswith(right) and len(text) >= len(left + right):
            body = text[len(left) : len(text) - len(right)].strip()
            mathml = convert(body, display=display)
            # a command latex2mathml does not know comes out as its own text ("\arg")
            unknown = UNKNOWN.search(html.unescape(mathml))
            if unknown:
                raise ValueError(f"{unknown[1]} is no command latex2mathml knows")
            return mathml
    raise ValueError(f"no math delimiters around {text[:60]!r}")


def on_page_content(html_text, page, config, files):
    def render(m: re.Match) -> str:
        try:
            mathml = to_mathml(m["tex"])
        except Exception as err:  # latex2mathml's own errors: the page and the formula
            raise PluginError(
                f"{page.file.src_uri}: cannot render the formula {html.unescape(m['tex'])!r} "
                f"as MathML ({type(err).__name__}: {err}); write it in the TeX subset "
                f"latex2mathml converts"
            ) from None
        if m["tag"] == "div":
            return f'<div class="arithmatex">{mathml}</div>'
        return f'<span class="arithmatex">{mathml}</span>'

    return MATH.sub(render, html_text)


def on_files(files, config):
    for png in sorted((ROOT / "data" / "figures").glob("*.png")):
        files.append(
            File(
                f"figures/{png.name}",
                src_dir=str(ROOT / "data"),
                dest_dir=config["site_dir"],
                use_directory_urls=config["use_directory_urls"],
            )
        )
    return files
