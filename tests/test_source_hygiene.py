"""The package's source reads as reference, not as a lab notebook.

Comments and docstrings in python/pe_ddpg and cpp/ say why the code is as it is; when something was measured,
and on which machine, belongs in a results page under docs/ with its command and date. This test fails on the
forms a diary entry takes: a date, "measured on/at/: figure", this machine or its core count, a figure observed
"here", a speed ratio. Each pattern is narrow on purpose, so that ordinary words ("here" for "in this module",
"95% bootstrap interval", "0.2 ms" as a setting) pass; it checks the whole text, strings included, because
docstrings and help texts are what users read.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [ROOT / "python" / "pe_ddpg", ROOT / "cpp"]
SUFFIXES = {".py", ".pyi", ".hpp", ".cpp", ".h", ".txt"}

_UNIT = r"(?:ns|us|µs|ms|s|x|%|[KMG]i?B(?:/s)?|seconds?|milliseconds?|microseconds?)"
PATTERNS = {
    "a date": r"\b20\d\d-[01]\d-[0-3]\d\b"
              r"|\b(?:Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec)[a-z]*\.? (?:[0-3]?\d, )?20\d\d\b",
    "a day relative to the writing": r"\b(?:today|yesterday|tomorrow)\b",
    "what was measured, where or how much": r"\b(?:measured|observed)(?::|\s+(?:on|at|here)\b"
                                            r"|\s+(?:about\s+|around\s+|~)?\d)",
    "the machine it ran on": r"\bthis (?:project's |session's )?(?:\d+-core )?(?:machine|computer|laptop|box)\b"
                             r"|\b\d+[- ]core (?:machine|computer|laptop|box|host)\b|\bon \d+ cores\b",
    "a figure observed here": rf"\d[\d.,]*\s?{_UNIT}(?![\w/])[^.;:\n]{{0,40}}?\bhere\b"
                              rf"|\b(?:a|one) {_UNIT} here\b",
    "a speed ratio": r"\b\d+(?:\.\d+)?(?:\s?-\s?\d+(?:\.\d+)?)?\s?(?:x|times)\s(?:faster|slower|quicker|as fast)\b"
                     r"|\b\d+(?:\.\d+)?(?:-\d+(?:\.\d+)?)?x the\b",
}
COMPILED = {reason: re.compile(pattern, re.IGNORECASE) for reason, pattern in PATTERNS.items()}


def findings(text: str) -> list[str]:
    """``line: reason: excerpt`` for each pattern that matches a line of text."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for reason, pattern in COMPILED.items():
            match = pattern.search(line)
            if match:
                found.append(f"{number}: {reason}: {match.group(0)!r}")
    return found


def source_files() -> list[Path]:
    return sorted(path for folder in SOURCES for path in folder.rglob("*")
                  if path.suffix in SUFFIXES and path.is_file() and "__pycache__" not in path.parts)


def test_the_package_source_holds_no_dates_machines_or_measured_figures() -> None:
    files = source_files()
    assert len(files) > 30, files  # the tree was found
    problems = [f"{path.relative_to(ROOT)}:{finding}" for path in files
                for finding in findings(path.read_text(encoding="utf-8"))]
    assert not problems, ("diary text in the package's source (move the figure, with its command and date, to a "
                          "results page under docs/, and keep the reason):\n" + "\n".join(problems))


@pytest.mark.parametrize("text", [
    "# strict_ratio (until 2026-12-15, None by default)",
    "seen on this project's machine on December 15, 2026",
    "wake-up latency, which on a busy 2-core machine measured 87 us at the median",
    "(on 2 cores both measured 0.84-0.98x the single-process loop's updates per second)",
    "importing torch (3.9 s here, each shard process included)",
    "about 210 us of Python at batch 1 here",
    "what Ray's calls cost the driver (about a millisecond here)",
    "the actors of a plant that cannot wait (measured: 8 actors collected 0.66 of",
    "steps get 2-3 times slower after a few thousand",
    "4 checks 0.5 s apart declared living nodes dead on this 2-core machine under load",
    "The learner: today's Agent",
])
def test_each_diary_form_is_caught(text: str) -> None:
    assert findings(text), text


@pytest.mark.parametrize("text", [
    "Nothing here waits or talks to Ray.",
    "kept here, not in the exception's arguments",
    "with a 95% bootstrap band over seeds",
    "the interpreter hands it over within 0.2 ms rather than 5 ms",
    "a node is declared dead after about 10 s instead of 20",
    "Linux adds its timer slack (50 us for a normal thread)",
    "The lateness is measured before returning",
    "What one minibatch update measured.",
    "Ray nodes on one machine, a head and workers",
    "the largest |delta| seen so far, at least 1",
    "No stored priority exceeds that of the largest |delta| seen: the tree",
    "episode_ends: the episode ends here for any reason",
    "seconds must be a number up to a week",
    "Pendulum: 200 steps at 20 Hz, 1000 at 100 Hz, 10 s each",
])
def test_ordinary_text_passes(text: str) -> None:
    assert not findings(text), findings(text)
