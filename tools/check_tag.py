"""Whether a git tag may publish this tree: a release tag is ``v`` and pyproject.toml's version, nothing else.

    python tools/check_tag.py TAG

Exits 0 when it is, and 1 with the two names when it is not. The wheels workflow runs it on a tag push before it
builds anything to publish, and tools/check_package.sh runs it on the tag a release of the built sdist would need,
and on tags it must refuse, so that the rule is tried on every CI run and not only at a release.
"""

from __future__ import annotations

import sys
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parent.parent / "pyproject.toml"


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python tools/check_tag.py TAG", file=sys.stderr)
        return 2
    if sys.version_info < (3, 11):
        print("check_tag: needs Python 3.11 or later (it reads pyproject.toml with tomllib)", file=sys.stderr)
        return 2
    import tomllib

    with PYPROJECT.open("rb") as file:
        version = tomllib.load(file)["project"]["version"]
    if argv[0] != f"v{version}":
        print(f"check_tag: the tag {argv[0]} is not v{version}, the version pyproject.toml declares", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
