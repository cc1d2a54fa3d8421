"""The documentation: every Python example in the README and the site runs as written, and the API reference
documents every public name with its docstring."""

from __future__ import annotations

import importlib
import inspect
import re
import subprocess
import sys
import zlib
from html.parser import HTMLParser
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
_PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```", flags=re.DOTALL | re.MULTILINE)


def python_blocks(page: Path) -> list[str]:
    return _PYTHON_BLOCK.findall(page.read_text())


PAGES_WITH_CODE = [page for page in PAGES if python_blocks(page)]


def test_the_readme_and_the_guides_have_examples() -> None:
    names = {page.relative_to(ROOT).as_posix() for page in PAGES_WITH_CODE}
    assert {"README.md", "docs/getting-started.md", "docs/guide/sb3.md"} <= names
    assert sum(len(python_blocks(page)) for page in PAGES_WITH_CODE) >= 8


@pytest.mark.parametrize("page", PAGES_WITH_CODE, ids=[p.relative_to(ROOT).as_posix() for p in PAGES_WITH_CODE])
def test_a_pages_python_examples_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A page's blocks run in order in one namespace, as a reader pastes them into one session, in an empty folder
    that sees the repository's results/ (which the results pages read) and nothing else of it."""
    (tmp_path / "results").symlink_to(ROOT / "results", target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, Any] = {"__name__": "__docs__"}
    for code in python_blocks(page):
        exec(compile(code, str(page), "exec"), namespace)


def test_docstring_examples_run() -> None:
    import doctest

    import pe_ddpg.nstep

    result = doctest.testmod(pe_ddpg.nstep)
    assert result.attempted >= 3 and result.failed == 0


# The API reference: the names the site promises, each with its docstring on its page.
_BUFFERS = ("ReplayBuffer", "PrioritizedReplayBuffer", "RankPrioritizedReplayBuffer", "Batch")
_MODULES = ("pe_ddpg.realtime", "pe_ddpg.sb3", "pe_ddpg.export", "pe_ddpg.distributed",
            *(f"pe_ddpg.distributed.{name}" for name in ("run", "actor", "shard", "learner", "rate_limiter", "routing",
                                                          "startup", "local_cluster")))


def public_names() -> dict[str, Any]:
    """Every documented name, fully qualified as the reference names it, with its object."""
    import pe_ddpg

    names: dict[str, Any] = {f"pe_ddpg.{name}": getattr(pe_ddpg, name) for name in pe_ddpg.__all__}
    for module_name in _MODULES:
        module = importlib.import_module(module_name)
        names.update({f"{module_name}.{name}": getattr(module, name) for name in module.__all__})
    for cls_name in _BUFFERS:
        cls = getattr(pe_ddpg, cls_name)
        names.update({f"pe_ddpg.{cls_name}.{name}": getattr(cls, name) for name in dir(cls)
                      if not name.startswith("_")})
    return names


def own_docstring(obj: Any) -> str | None:
    """The text help() shows for ``obj``, less the signature line that pybind11 puts first; None for a plain value
    (a dict, a tuple, an int), whose docstring is its type's and whose description is the reference page's own."""
    if isinstance(obj, property):
        doc = obj.__doc__ or ""
    elif inspect.isroutine(obj) or inspect.isclass(obj) or isinstance(obj, ModuleType):
        doc = inspect.getdoc(obj) or ""
    else:
        return None
    lines = inspect.cleandoc(doc).split("\n")
    if re.fullmatch(r"\w*\(.*\)(\s*->\s*.*)?", lines[0]):
        lines = lines[1:]
    return "\n".join(lines).strip()


def words(text: str) -> list[str]:
    """The words of a text, without reStructuredText's roles and markup, as they read on the page."""
    text = re.sub(r":[\w:]+:`~?([^`<]*?)\s*(<[^`]*>)?`", r"\1", text)
    return re.findall(r"[A-Za-z0-9]+", text)


def inventory(site: Path) -> dict[str, str]:
    """objects.inv's Python objects: name -> the page (and anchor) that describes it."""
    data = (site / "objects.inv").read_bytes()
    header_end = 0
    for _ in range(4):
        header_end = data.index(b"\n", header_end) + 1
    entries: dict[str, str] = {}
    for line in zlib.decompress(data[header_end:]).decode().splitlines():
        match = re.match(r"(\S+)\s+py:\w+\s+-?\d+\s+(\S+)\s+", line)
        if match:
            name, uri = match.groups()
            entries[name] = uri.replace("$", name)
    return entries


class _Description(HTMLParser):
    """The text of the <dd> that follows the element with a given id, without the <dl>s nested in it (a class's
    members, described on their own)."""

    def __init__(self, anchor: str) -> None:
        super().__init__()
        self.anchor, self.found, self.depth, self.nested, self.done = anchor, False, 0, 0, False
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if self.done:
            return
        if not self.found:
            self.found = ("id", self.anchor) in attrs
        elif tag == "dd" and self.depth == 0:
            self.depth = 1
        elif self.depth:
            self.depth += tag not in _VOID
            self.nested += tag == "dl"

    def handle_endtag(self, tag: str) -> None:
        if self.depth and not self.done and tag not in _VOID:
            self.depth -= 1
            self.nested -= tag == "dl"
            self.done = self.depth == 0

    def handle_data(self, data: str) -> None:
        if self.depth and not self.nested and not self.done:
            self.text.append(data)


_VOID = {"br", "img", "hr", "input", "meta", "link", "wbr"}


def described(site: Path, uri: str, name: str) -> str:
    """The text of the description that the reference gives ``name``."""
    page, _, anchor = uri.partition("#")
    parser = _Description(anchor or name)
    parser.feed((site / page).read_text())
    assert parser.found, f"{name}: no anchor on {page}"
    return " ".join(parser.text)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site built as CI builds it (warnings are errors), into a temporary folder."""
    pytest.importorskip("sphinx", reason="the site's tools are in requirements/docs.txt")
    out = tmp_path_factory.mktemp("site")
    done = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(DOCS),
                           str(out)], capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr[-5000:]
    return out


@pytest.mark.slow
def test_the_api_reference_documents_every_public_name_with_its_docstring(site: Path) -> None:
    names = public_names()
    assert len(names) > 80 and "pe_ddpg.PrioritizedReplayBuffer.sample" in names and "pe_ddpg.Batch.weights" in names
    entries = inventory(site)
    missing = sorted(name for name in names if name not in entries)
    undocumented, not_shown = [], []
    for name, obj in sorted(names.items()):
        doc = own_docstring(obj)
        first = words(doc.split("\n\n", 1)[0]) if doc else []
        if doc is not None and not first:
            undocumented.append(name)
        if name in entries:
            text = " ".join(words(described(site, entries[name], name)))
            if not text or (first and f" {' '.join(first[:12])} " not in f" {text} "):
                not_shown.append(name)
    assert not missing and not undocumented and not not_shown, (
        f"not in the API reference: {missing}; without a docstring: {undocumented}; "
        f"described in the reference without their docstring: {not_shown}")
