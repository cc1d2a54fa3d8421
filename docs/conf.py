"""Sphinx configuration of pe_ddpg's documentation site.

The pages are Markdown, read by MyST. The API reference is autodoc reading the installed package, so that the
compiled engine's docstrings (those of ``pe_ddpg._core``, written in cpp/bindings.cpp) are the ones ``help()`` shows.
Build it with ``sphinx-build -W --keep-going docs build/docs`` from a venv that has the package and
requirements/docs.txt.
"""

from __future__ import annotations

import re
from importlib.metadata import version as installed_version
from typing import Any

from sphinx.ext import napoleon

project = "pe_ddpg"
author = "the pe_ddpg authors"
copyright = "the pe_ddpg authors"
release = installed_version("pe-ddpg")
version = release

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon"]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns: list[str] = []

# Section anchors as GitHub makes them (`page.md#the-rate-limiter`), for links between pages and from the README.
myst_heading_anchors = 4

# Autodoc documents only what has a docstring, so a public name without one is missing from the reference, and the
# reference test names it.
autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "signature"
autodoc_class_signature = "separated"
napoleon_google_docstring = True
napoleon_numpy_docstring = True

html_theme = "furo"
html_title = f"pe_ddpg {release}"
html_show_sourcelink = False
html_copy_source = False


# The docstrings are written for help() as much as for this site, and write an absolute value as |delta|, which
# reStructuredText would read as a substitution; outside inline code it is escaped, to print as written.
_LITERAL = re.compile(r"(``.*?``)")
_ABSOLUTE = re.compile(r"(?<![`\\|])\|([^|`\s][^|`]*)\|(?![`|_])")


def _absolute_values(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    for i, line in enumerate(lines):
        parts = _LITERAL.split(line)  # inline literals at the odd positions, left as they are
        lines[i] = "".join(part if k % 2 else _ABSOLUTE.sub(r"\\|\1\\|", part) for k, part in enumerate(parts))


def _napoleon_but_attributes(app: Any, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """Napoleon's Google-style sections for functions and classes, but not its reading of an attribute's or a
    property's first line ``a: b`` as a type ``a`` and a text ``b``: ours are sentences ("The slots the transitions
    came from, int64: pass them to ..."), which it would cut in two."""
    if what not in {"attribute", "data", "property"}:
        napoleon._process_docstring(app, what, name, obj, options, lines)


# pybind11's signatures name the instance (`self: pe_ddpg._core.ReplayBuffer`) and the engine's own module; a reader
# imports from pe_ddpg, which re-exports the engine's classes under the same names.
_SELF = re.compile(r"^\(self(: [^,)]*)?(, )?")


def _engine_signature(app: Any, what: str, name: str, obj: Any, options: Any, signature: str | None,
                      return_annotation: str | None) -> tuple[str | None, str | None]:
    def public(text: str | None) -> str | None:
        return None if text is None else text.replace("pe_ddpg._core.", "pe_ddpg.")

    if signature is not None and what in {"method", "class", "exception"}:
        signature = _SELF.sub("(", signature)
    return public(signature), public(return_annotation)


def setup(app: Any) -> None:
    app.connect("autodoc-process-docstring", _absolute_values)
    app.connect("autodoc-process-signature", _engine_signature)
    for listener in list(app.events.listeners["autodoc-process-docstring"]):
        if listener.handler is napoleon._process_docstring:
            app.disconnect(listener.id)
    app.connect("autodoc-process-docstring", _napoleon_but_attributes)
