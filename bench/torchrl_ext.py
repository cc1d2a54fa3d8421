"""Make TorchRL's C++ segment trees importable beside the installed torch.

TorchRL's prioritized sampler needs its compiled module ``torchrl._torchrl``
(``SumSegmentTreeFp32`` and friends). A prebuilt wheel is built against one
torch release; beside another (here torch 2.13.0) it fails to load with an
undefined symbol, and TorchRL then only logs a warning and raises when a
``PrioritizedSampler`` is made. The wheel ships the C++ sources
(``torchrl/csrc``), so this module:

1. tries the wheel's own ``_torchrl`` library, loaded by file so that the
   ``torchrl`` package is not imported yet (its sampler module binds the trees
   once, at import);
2. if that fails, compiles the CPU sources (``pybind.cpp``, ``utils.cpp``; not
   the CUDA ones) with ``torch.utils.cpp_extension.load`` against the installed
   torch, ``-O3`` as TorchRL's own build, into a cache folder in the temporary
   directory (reused while torch, torchrl and Python stay the same: about a
   minute the first time, a second after);
3. registers the result as ``torchrl._torchrl``, so that ``import torchrl``
   finds it.

Run it as a script (``python bench/torchrl_ext.py``) to do the build during
set-up. Call :func:`ensure` before anything imports torchrl.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys
import sysconfig
import tempfile
from pathlib import Path
from types import ModuleType

MODULE = "torchrl._torchrl"


class UnavailableError(RuntimeError):
    """TorchRL's trees cannot be had here; the message says why."""


def _version(distribution: str) -> str:
    from importlib.metadata import version

    return version(distribution)


def _load_file(path: Path) -> ModuleType:
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
    spec = importlib.util.spec_from_file_location(MODULE, path, loader=loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def cache_dir() -> Path:
    import torch

    python = f"py{sys.version_info[0]}{sys.version_info[1]}"
    tag = f"torchrl-{_version('torchrl')}-torch-{torch.__version__}-{python}"
    root = Path(os.environ.get("PE_DDPG_BENCH_CACHE", Path(tempfile.gettempdir()) / "pe_ddpg-bench"))
    return root / tag.replace("+", "_")


def ensure(*, build: bool | None = None, verbose: bool = False) -> str:
    """Registers a working ``torchrl._torchrl``; returns how (a line for the report).

    Raises UnavailableError with the reason when torchrl is not installed, or its
    library does not load and (with ``build``) the sources cannot be compiled.
    """
    if MODULE in sys.modules:
        return "already loaded"
    if (
        build is None
    ):  # PE_DDPG_BENCH_NO_BUILD=1: use a cached build, never start one (the test suite sets it)
        build = os.environ.get("PE_DDPG_BENCH_NO_BUILD") != "1"
    spec = importlib.util.find_spec("torchrl")
    if spec is None or spec.origin is None:
        raise UnavailableError("torchrl is not installed")
    try:
        import torch  # first: it loads libc10/libtorch, which the extension links to
    except ImportError as error:
        raise UnavailableError(f"torch does not import ({error})") from error
    package = Path(spec.origin).parent
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    shipped = package / f"_torchrl{suffix}"
    failure = "the wheel has no compiled _torchrl"
    if shipped.exists():
        try:
            sys.modules[MODULE] = _load_file(shipped)
            return "the wheel's own compiled _torchrl"
        except ImportError as error:
            why = (
                "an undefined symbol: it was built against another torch"
                if "undefined symbol" in str(error)
                else str(error)[-160:]
            )
            failure = f"the wheel's compiled _torchrl does not load beside torch {torch.__version__} ({why})"
    sources = [package / "csrc" / "pybind.cpp", package / "csrc" / "utils.cpp"]
    missing = [str(s) for s in sources if not s.exists()]
    if missing:
        raise UnavailableError(f"{failure}, and its C++ sources are missing: {', '.join(missing)}")
    from torch.utils import cpp_extension

    if not cpp_extension.is_ninja_available():
        raise UnavailableError(f"{failure}, and building its sources needs ninja (pip install ninja)")
    folder = cache_dir()
    built = folder / "_torchrl.so"  # the name cpp_extension.load gives it
    if built.exists() and not verbose:
        try:  # built by an earlier run
            sys.modules[MODULE] = _load_file(built)
            return f"torchrl/csrc compiled against torch {torch.__version__} (cached in {folder}); {failure}"
        except ImportError:
            pass  # stale or broken: build again
    if not build:
        raise UnavailableError(
            f"{failure}, and PE_DDPG_BENCH_NO_BUILD=1 forbids compiling its sources "
            "(run: python bench/torchrl_ext.py)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    print(
        f"[torchrl] {failure}; compiling torchrl/csrc against torch {torch.__version__} in {folder}"
        " (about a minute, once)",
        file=sys.stderr,
        flush=True,
    )
    try:
        module = cpp_extension.load(
            name="_torchrl",
            sources=[str(s) for s in sources],
            extra_cflags=["-O3"],
            build_directory=str(folder),
            verbose=verbose,
        )
    except Exception as error:  # a compiler error, or no compiler
        raise UnavailableError(f"{failure}, and compiling its sources failed: {str(error)[-300:]}") from error
    sys.modules[MODULE] = module
    return f"torchrl/csrc compiled against torch {torch.__version__} in {folder}; {failure}"


if __name__ == "__main__":
    try:
        print(ensure(verbose="-v" in sys.argv))
    except UnavailableError as error:
        print(f"TorchRL skipped: {error}")
