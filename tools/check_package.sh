#!/usr/bin/env bash
# The package as a user receives it, checked on this machine (CI runs it; so does the wheels workflow's sdist job):
#   1. the sdist, holding what a build needs and nothing of a checkout's own (results, runs, build folders, venvs);
#      its long description (the README, PyPI's project page) at most 150 lines, every link in it absolute and
#      naming a file of this tree, and twine check --strict passing on it; the tag a release of its version needs
#      accepted by the wheels workflow's rule (tools/check_tag.py), and near misses refused;
#   2. a wheel built from that sdist alone, in an empty folder (a file the sdist lacks fails the build here);
#   3. that wheel repaired by auditwheel to a manylinux tag, with no library outside the policy, and twine check
#      --strict passing on it;
#   4. the repaired wheel installed into a fresh venv with no compiler reachable, and the fast tier run against
#      it from a folder outside the source tree, so that the tests import the installed package;
#   5. the wheel builds cibuildwheel would make on each platform and architecture, against the lists intended: on
#      Linux the host's own architecture unless another is asked for (each wheels runner builds its own).
#
#   tools/check_package.sh [FOLDER]     everything under FOLDER (default build/package-check), remade each time
#
# Extra arguments after FOLDER go to the fast tier's pytest. PYTHON picks the interpreter (default python3);
# PE_DDPG_WERROR=ON builds the wheel with warnings as errors (CI does; a newer compiler elsewhere may warn anew).
# PE_DDPG_DEPENDENCIES_FROM=VENV seeds step 4's fresh venv with the wheel's dependencies (those of pe-ddpg[test],
# and theirs) as VENV has them installed, a venv of the same Python (CI's .venv): their files linked, not
# unpacked again. pip then installs the wheel alone, having checked that what it declares is met, and anything
# VENV lacks from the index. Without it, step 4 installs every dependency from the index, as a user's pip would.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
WORK=${1:-$ROOT/build/package-check}
shift $(($# > 0 ? 1 : 0))
PYTHON=${PYTHON:-python3}
mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)
case $WORK/ in "$ROOT"/build/*) ;; "$ROOT"/*) echo "check_package: $WORK is inside the source tree but not under build/" >&2; exit 2 ;; esac
rm -rf "$WORK"
mkdir -p "$WORK"/{dist,unpacked,wheel,wheelhouse,outside}
started=$SECONDS
say() { echo "check_package: $* ($((SECONDS - started)) s)"; }

"$PYTHON" -m venv "$WORK/tools"
"$WORK/tools/bin/pip" install -q -r "$ROOT/requirements/package.txt"
export PATH="$WORK/tools/bin:$PATH"  # auditwheel runs the patchelf installed beside it

# 1. The sdist.
"$WORK/tools/bin/python" -m build --sdist --outdir "$WORK/dist" "$ROOT" > "$WORK/sdist.log"
sdist=$(ls "$WORK"/dist/*.tar.gz)
"$WORK/tools/bin/python" - "$sdist" <<'PY'
import sys
import tarfile

with tarfile.open(sys.argv[1]) as archive:
    names = archive.getnames()
top = names[0].split("/")[0]
members = {name.removeprefix(top + "/") for name in names}
needed = ["LICENSE", "README.md", "pyproject.toml", "CMakeLists.txt", "CHANGELOG.md", "cpp/bindings.cpp",
          "cpp/sum_tree.hpp", "cpp/tests/CMakeLists.txt", "python/pe_ddpg/__init__.py", "python/pe_ddpg/_core.pyi",
          "python/pe_ddpg/py.typed", "python/pe_ddpg/thesis_results.json", "tests/conftest.py"]
missing = [name for name in needed if name not in members]
unwanted = sorted({name.split("/")[0] for name in members
                   if name.split("/")[0] in {"results", "runs", "build", "dist", ".venv", ".ci", ".git"}
                   or "__pycache__" in name or name.endswith((".so", ".pyd"))})
if missing or unwanted:
    sys.exit(f"check_package: the sdist {sys.argv[1]} lacks {missing} and holds {unwanted}")
print(f"check_package: the sdist holds the {len(needed)} files a build needs among {len(members)}, and no "
      "results, runs, build folders or venvs")
PY
"$WORK/tools/bin/python" - "$sdist" "$ROOT" <<'PY'
import os
import re
import sys
import tarfile
from email.parser import Parser

sdist, root = sys.argv[1:]
with tarfile.open(sdist) as archive:
    info = next(member for member in archive.getmembers() if member.name.count("/") == 1
                and member.name.endswith("/PKG-INFO"))
    description = Parser().parsestr(archive.extractfile(info).read().decode()).get_payload()
# PyPI shows the README without the repository around it: a relative link there leads nowhere.
lines = description.rstrip("\n").count("\n") + 1
code = re.sub(r"```.*?```", "", description, flags=re.DOTALL)  # commands and examples hold no links
targets = re.findall(r"\]\(([^)\s]+)\)", code) + re.findall(r"^\[[^]]+\]:\s*(\S+)", code, flags=re.MULTILINE)
targets += re.findall(r"(?:href|src)=\"([^\"]+)\"", code)
base = "https://github.com/pe-ddpg/pe_ddpg/"
problems = [f"{target}: not absolute" for target in targets if not target.startswith("https://")]
for target in targets:
    kind, _, path = target.removeprefix(base).partition("/main/") if target.startswith(base) else ("", "", "")
    path = path.partition("#")[0]
    if kind == "blob" and not os.path.isfile(os.path.join(root, path)) or \
            kind == "tree" and not os.path.isdir(os.path.join(root, path)):
        problems.append(f"{target}: {path} is not in this tree")
if lines > 150 or not targets or problems:
    sys.exit(f"check_package: the sdist's long description has {lines} lines (at most 150) and {len(targets)} "
             f"links; " + "; ".join(problems))
print(f"check_package: the long description has {lines} lines and {len(targets)} links, all absolute and "
      "naming files of this tree")
PY
"$WORK/tools/bin/twine" check --strict "$sdist"
# The release dry run's tag: the one a release of the built version needs passes the workflow's rule, and the
# version without its v, or with something after it, does not.
version=$(basename "$sdist" .tar.gz)
version=${version#pe_ddpg-}
"$WORK/tools/bin/python" "$ROOT/tools/check_tag.py" "v$version"
for refused in "$version" "v$version.1" "v${version}rc1" "V$version"; do
  if "$WORK/tools/bin/python" "$ROOT/tools/check_tag.py" "$refused" 2> /dev/null; then
    echo "check_package: tools/check_tag.py accepted the tag $refused for version $version" >&2
    exit 1
  fi
done
say "sdist $(basename "$sdist") checked: its description renders (twine check --strict); tag v$version would publish it"

# 2. A wheel from the sdist alone.
tar -xzf "$sdist" -C "$WORK/unpacked"
"$WORK/tools/bin/python" -m build --wheel --outdir "$WORK/wheel" -C cmake.define.PE_DDPG_WERROR="${PE_DDPG_WERROR:-OFF}" \
  "$WORK"/unpacked/* > "$WORK/wheel.log"
say "wheel built from the sdist"

# 3. Repaired to a manylinux tag, with nothing outside the policy.
"$WORK/tools/bin/auditwheel" repair --wheel-dir "$WORK/wheelhouse" "$WORK"/wheel/*.whl > "$WORK/repair.log"
wheel=$(ls "$WORK"/wheelhouse/*.whl)
case $(basename "$wheel") in
  *-manylinux_*) ;;
  *) echo "check_package: auditwheel made $(basename "$wheel"), not a manylinux wheel" >&2; exit 1 ;;
esac
"$WORK/tools/bin/auditwheel" show "$wheel" | tee "$WORK/show.log"
"$WORK/tools/bin/python" - "$wheel" <<'PY'
import sys
import zipfile

with zipfile.ZipFile(sys.argv[1]) as archive:
    names = archive.namelist()
licenses = [name for name in names if name.endswith("/LICENSE") and ".dist-info/" in name]
typed = [name for name in names if name in ("pe_ddpg/py.typed", "pe_ddpg/_core.pyi")]
grafted = [name for name in names if ".libs/" in name]  # libraries auditwheel copied in: ours needs none
if not licenses or len(typed) != 2 or grafted:
    sys.exit(f"check_package: the wheel has licence files {licenses}, typing files {typed}, grafted libraries "
             f"{grafted}")
PY
"$WORK/tools/bin/twine" check --strict "$wheel"
say "repaired to $(basename "$wheel"): the licence and typing files in it, no library grafted, twine check passed"

# 4. Installed with no compiler, the fast tier from outside the tree.
"$PYTHON" -m venv "$WORK/venv"
if [[ -n ${PE_DDPG_DEPENDENCIES_FROM:-} ]]; then
  if [[ ! -x $PE_DDPG_DEPENDENCIES_FROM/bin/python ]]; then
    echo "check_package: PE_DDPG_DEPENDENCIES_FROM=$PE_DDPG_DEPENDENCIES_FROM is not a venv" >&2
    exit 1
  fi
  "$PE_DDPG_DEPENDENCIES_FROM/bin/python" - "$wheel" "$WORK/venv" <<'PY'
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from email.parser import Parser
from importlib import metadata

try:
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
except ImportError:  # a venv without packaging: pip's copy
    from pip._vendor.packaging.requirements import Requirement
    from pip._vendor.packaging.utils import canonicalize_name

wheel, venv = sys.argv[1:]
target = subprocess.run([os.path.join(venv, "bin", "python"), "-c",
                         "import sys, sysconfig; print('%d.%d' % sys.version_info[:2]); "
                         "print(sysconfig.get_path('purelib'))"], capture_output=True, text=True, check=True)
version, target_site = target.stdout.split("\n")[:2]
if version != "%d.%d" % sys.version_info[:2]:
    sys.exit(f"check_package: PE_DDPG_DEPENDENCIES_FROM is Python {sys.version_info[0]}.{sys.version_info[1]}, "
             f"the fresh venv {version}")
source_site = sysconfig.get_path("purelib")
installed = {canonicalize_name(d.metadata["Name"]): d for d in metadata.distributions(path=[source_site])}
with zipfile.ZipFile(wheel) as archive:
    name = next(n for n in archive.namelist() if n.endswith(".dist-info/METADATA"))
    ours = Parser().parsestr(archive.read(name).decode())

# The closure of what pe-ddpg[test] requires: each distribution with the extras asked of it ("" its own needs).
ours_key = canonicalize_name(ours["Name"])
expanded: dict[str, set[str]] = {}
pending = [(ours_key, {"", "test"})]
while pending:
    key, extras = pending.pop()
    new = extras - expanded.setdefault(key, set())
    if not new or (key != ours_key and key not in installed):
        continue
    expanded[key] |= new
    requirements = ours.get_all("Requires-Dist") if key == ours_key else installed[key].requires
    for requirement in map(Requirement, requirements or []):
        marker = requirement.marker
        if ("" in new) if marker is None else any(marker.evaluate({"extra": extra}) for extra in new):
            pending.append((canonicalize_name(requirement.name), {"", *requirement.extras}))
wanted = sorted(key for key in expanded if key != ours_key)

# Each one's files, as its RECORD lists them, and the bytecode its imports wrote, linked into the fresh venv
# (copied across file systems); scripts outside site-packages are left out. What the source venv lacks, pip
# installs from the index below.
linked = 0
for key in wanted:
    if key not in installed:
        continue
    for file in installed[key].files or []:
        source = os.path.normpath(os.path.join(source_site, file))
        if not source.startswith(source_site + os.sep) or not os.path.isfile(source):
            continue
        cached = importlib.util.cache_from_source(source) if source.endswith(".py") else None
        for path in (source, cached) if cached and os.path.isfile(cached) else (source,):
            destination = os.path.join(target_site, os.path.relpath(path, source_site))
            if os.path.exists(destination):
                continue
            os.makedirs(os.path.dirname(destination), exist_ok=True)
            try:
                os.link(path, destination)
            except OSError:
                shutil.copy2(path, destination)
            linked += 1
print(f"check_package: {sum(key in installed for key in wanted)} of the {len(wanted)} distributions pe-ddpg[test] "
      f"needs linked from {sys.prefix} ({linked} files)")
PY
  say "the fresh venv seeded from $PE_DDPG_DEPENDENCIES_FROM"
fi
# (--no-compile: byte-compiling torch's files would take longer than installing them; imports compile what runs,
# once, PYTHONDONTWRITEBYTECODE being unset.)
unset PYTHONDONTWRITEBYTECODE
CC=false CXX=false "$WORK/venv/bin/pip" install -q --no-compile --only-binary pe-ddpg -c "$ROOT/requirements/cpu.txt" \
  "pe-ddpg[test] @ file://$wheel"
cd "$WORK/outside"
installed=$("$WORK/venv/bin/python" -c "import pe_ddpg; print(pe_ddpg.__file__)")
case $installed in
  "$WORK"/venv/*) ;;
  *) echo "check_package: the tests would import $installed, not the installed wheel" >&2; exit 1 ;;
esac
"$WORK/venv/bin/pe-ddpg" --version
# Ray's own modules compiled now, once: the first Ray start in a venv installed without byte-compiling has each of
# its processes compile what it imports, and under CI's load the dashboard agent once took 16 s to write the port
# file that its raylet waits 15 s for (the raylet aborted, and the fixture's node never registered).
"$WORK/venv/bin/python" -m compileall -q -j 0 "$("$WORK/venv/bin/python" -c 'import os, ray; print(os.path.dirname(ray.__file__))')" > /dev/null
say "installed into a fresh venv without a compiler"
"$WORK/venv/bin/python" -m pytest "$ROOT/tests" -p no:cacheprovider "$@"
say "the fast tier passed against the installed wheel"

# 5. The builds cibuildwheel would make: CPython 3.10 to 3.14 on each platform's intended architectures. Linux's
# archs are auto64: with no --archs, the host's own 64-bit architecture alone (the wheels workflow has no
# emulation, so a runner listing another's would fail), and the other one when asked for.
host=$(uname -m)
case $host in x86_64 | aarch64) ;; arm64) host=aarch64 ;; *) host="" ;; esac
# Each row: the platform, the --archs asked for ("configured": none, so pyproject.toml's), the architecture intended.
for row in "linux configured $host" "linux x86_64 x86_64" "linux aarch64 aarch64" "macos configured arm64" \
    "windows configured AMD64"; do
  read -r platform asked arch <<< "$row"
  [[ -n ${arch:-} ]] || continue  # a Linux host of neither architecture: no own list to expect
  options=(--print-build-identifiers --platform "$platform")
  [[ $asked == configured ]] || options+=(--archs "$asked")
  listed=$(cd "$ROOT" && "$WORK/tools/bin/cibuildwheel" "${options[@]}" | sort)
  intended=$(for minor in 10 11 12 13 14; do
    case $platform in
      linux) echo "cp3$minor-manylinux_$arch" ;;
      macos) echo "cp3$minor-macosx_$arch" ;;
      windows) echo "cp3$minor-win_$(echo "$arch" | tr '[:upper:]' '[:lower:]')" ;;
    esac
  done | sort)
  if [ "$listed" != "$intended" ]; then
    echo "check_package: cibuildwheel would build, on $platform (archs $asked) on this $(uname -m) host:" $listed \
      "; intended:" $intended >&2
    exit 1
  fi
  echo "check_package: cibuildwheel on $platform (archs $asked):" $listed
done
say "passed"
