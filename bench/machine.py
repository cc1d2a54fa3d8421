"""What a benchmark ran on, in one line: cores, processor, Python, torch and any other versions, and the date."""

from __future__ import annotations

import os
import platform
import time


def describe(*versions: str) -> str:
    """The line, with ``versions`` (for example ``"ray 2.55"``) after torch's."""
    import torch

    parts = [f"Python {platform.python_version()}", f"torch {torch.__version__}", *versions, time.strftime("%Y-%m-%d")]
    return f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), " + ", ".join(parts)
