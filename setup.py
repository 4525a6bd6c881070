"""Build step that carries the shipped recipes and demo data into the wheel.

It also writes the long description the package index shows (the README without its
repository-relative images). The repository keeps the recipes and data at its root (``recipes/*.yaml``, ``data/NAME/…``), where the README
and the recipes' relative paths use them; the wheel gets copies under
``torchikkt/resources/`` (the selection is ``torchikkt/resources/manifest.py``). Everything
else is configured in pyproject.toml.
"""

import importlib.util
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _manifest():
    spec = importlib.util.spec_from_file_location(
        "_torchikkt_manifest", ROOT / "torchikkt" / "resources" / "manifest.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildWithResources(build_py):
    """``build_py`` plus copies of ``recipes/`` and ``data/`` into the package."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads the checkout's folders directly
        manifest = _manifest()
        target = Path(self.build_lib) / "torchikkt" / "resources"
        for kind, files in (("recipes", manifest.recipe_files), ("data", manifest.data_files)):
            for rel in files(ROOT / kind):
                out = target / kind / rel
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(ROOT / kind / rel, out)


setup(
    cmdclass={"build_py": BuildWithResources},
    # The index page cannot show the README's repository-relative images (see
    # manifest.package_readme); pyproject.toml declares the readme dynamic for this.
    long_description=_manifest().package_readme((ROOT / "README.md").read_text()),
    long_description_content_type="text/markdown",
)
