"""Sphinx configuration of myocal's documentation (``make docs`` builds it into ``build/docs/``).

Why Sphinx: it is the generator of the scientific Python projects this field learns from
(SciPy, MNE, scikit-learn), sphinx-gallery runs the worked examples as part of the build and
shows their figures, autodoc reads the numpydoc-style docstrings (numpydoc), and MyST lets
the guide pages be Markdown like the README. ``make docs`` copies this folder to
``build/docs_src/`` first, so the gallery's generated pages never land in the repository.
"""

import os
import sys
from pathlib import Path


def _repository() -> Path:
    """The clone: the first folder above this file that holds pyproject.toml (this folder or its copy)."""
    here = Path(os.environ.get("MYOCAL_ROOT", Path(__file__).resolve().parent))
    for folder in (here, *here.parents):
        if (folder / "pyproject.toml").is_file():
            return folder
    raise RuntimeError(f"no pyproject.toml above {here}: build the docs with `make docs`")


ROOT = _repository()
sys.path.insert(0, str(ROOT / "src"))

import myocal  # noqa: E402



def _parameter_tables(folder: Path) -> None:
    """Markdown tables of every registered muscle model's parameters and states, from the records
    themselves (``myocal.muscle.model``), so the pages cannot drift from the code."""
    import myocal.muscle  # noqa: F401  (registers the shipped models)
    from myocal.muscle.model import registered

    folder.mkdir(exist_ok=True)
    for model in registered().values():
        rows = ["| name | unit | default | limits | file key | what |", "|---|---|---|---|---|---|"]
        for p in model.parameters:
            limits = "" if p.limits is None else f"{p.limits[0]:g} .. {p.limits[1]:g}"
            default = "given per muscle" if p.default is None else f"{p.default:g}"
            rows.append(f"| `{p.name}` | {p.unit} | {default} | {limits} | `{p.key or p.name}` | {p.description} |")
        states = ["| state | unit | at rest | row |", "|---|---|---|---|"]
        for x in model.states:
            rest = "from the force balance" if x.rest is None else f"{x.rest:g}"
            states.append(f"| `{x.name}` | {x.unit} | {rest} | {'force balance' if x.algebraic else 'ODE'} |")
        (folder / f"{model.family}{'_' + model.element if model.element else ''}_parameters.md").write_text(
            "\n".join(rows) + "\n")
        (folder / f"{model.family}{'_' + model.element if model.element else ''}_states.md").write_text(
            "\n".join(states) + "\n")


_parameter_tables(Path(__file__).resolve().parent / "_generated")

project = "myocal"
author = "the myocal developers"
copyright = "2026, the myocal developers"
release = myocal.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
templates_path = ["_templates"]
exclude_patterns = ["_build", "_generated", "README.md", "**/README.md", "auto_examples/*.ipynb", "auto_examples/*.py"]
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
suppress_warnings = []

# API reference: one page per module, members in source order, the numpydoc-style sections
# (Parameters, Returns) read by numpydoc
autosummary_generate = True
autodoc_default_options = {"members": True, "member-order": "bysource", "undoc-members": False}
autodoc_typehints = "description"
autodoc_typehints_format = "short"
numpydoc_show_class_members = False
numpydoc_xref_param_type = False
# the OpenSim worker runs in its own process and must never be imported beside CasADi
autodoc_mock_imports = ["opensim"]

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "within_subsection_order": "FileNameSortKey",
    "download_all_examples": False,
    "remove_config_comments": True,
    "abort_on_example_error": True,
    "only_warn_on_example_error": False,
    "matplotlib_animations": False,
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "show_memory": False,
    "plot_gallery": "True",
}

html_theme = "furo"
html_title = f"myocal {release}"
html_static_path = []
html_show_sourcelink = False
# no math extension: nothing on a page is fetched from elsewhere (the browser test checks it)
