"""The processes a test starts: started so that they end with the test, and counted from /proc (what "no process
left running" counts: Ray's, a study's workers)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def child_process(command: list[str], **options: Any) -> Iterator[subprocess.Popen[str]]:
    """``command`` started in a process group of its own, ended with that whole group when the block ends, however
    it ends (a failed assertion, a timeout). Its signal dispositions are the defaults (tests/conftest.py sees to
    that for every child); text pipes where ``options`` ask for pipes."""
    child = subprocess.Popen(command, start_new_session=True, text=True, **options)
    try:
        yield child
    finally:
        if hasattr(os, "killpg"):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.pid, signal.SIGKILL)  # the group: what it started lives on after it
        else:
            child.kill()
        child.communicate()


def descendants(root: int) -> dict[int, str]:
    """Every living descendant of process ``root``: pid -> command line (a Ray worker's is its title, ray::...)."""
    children: dict[int, list[int]] = {}
    commands: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue  # gone meanwhile
        if fields[0] == "Z":
            continue  # a zombie has exited already
        children.setdefault(int(fields[1]), []).append(int(entry.name))
        commands[int(entry.name)] = command
    found: dict[int, str] = {}
    stack = list(children.get(root, []))
    while stack:
        pid = stack.pop()
        found[pid] = commands[pid]
        stack += children.get(pid, [])
    return found


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie has)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
