# Wheels for every platform and the sdist, on every push and pull request; a version tag (v0.1.0) publishes
# them to PyPI by trusted publishing. What each platform builds and how it is tested is in pyproject.toml's
# [tool.cibuildwheel]: each runner builds its own architecture (Linux's archs are auto64), so no job needs
# emulation. The sdist job is tools/check_package.sh, which CI (.ci/run) also runs: twine check --strict on the
# sdist and a wheel, the tag rule tried, and the build identifiers each platform and architecture would list.
name: wheels

on:
  push:
    branches: [main]
    tags: ["v*"]
  pull_request:
  workflow_dispatch:

concurrency:
  group: wheels-${{ github.ref }}
  cancel-in-progress: true

jobs:
  sdist:
    name: sdist, checked (Linux x86_64)
    runs-on: ubuntu-latest
    timeout-minutes: 45
    steps:
      - uses: actions/checkout@v7
      - uses: actions/setup-python@v7
        with:
          python-version: "3.11"
      - name: Tag and version agree
        if: startsWith(github.ref, 'refs/tags/v')
        run: python tools/check_tag.py "$GITHUB_REF_NAME"
      - name: Build the sdist, a wheel from it, repair, install with no compiler, run the fast tier
        run: tools/check_package.sh build/package-check
        env:
          # torch's CPU build (requirements/cpu.txt pins the version; PyPI's Linux torch carries CUDA).
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
      - uses: actions/upload-artifact@v7
        with:
          name: sdist
          path: build/package-check/dist/*.tar.gz

  wheels:
    name: wheels on ${{ matrix.os }}
    runs-on: ${{ matrix.os }}
    timeout-minutes: 120
    strategy:
      fail-fast: false
      matrix:
        # Linux x86_64 and aarch64 (each on its own runner), macOS arm64, Windows AMD64.
        os: [ubuntu-latest, ubuntu-24.04-arm, macos-14, windows-latest]
    steps:
      - uses: actions/checkout@v7
      - uses: actions/setup-python@v7
        with:
          python-version: "3.11"
      # cibuildwheel from requirements/package.txt rather than its action: one pin, the same one whose build
      # identifiers tools/check_package.sh checks.
      - name: Build and test with cibuildwheel
        run: |
          python -m pip install -r requirements/package.txt
          python -m cibuildwheel --output-dir wheelhouse
      - uses: actions/upload-artifact@v7
        with:
          name: wheels-${{ matrix.os }}
          path: wheelhouse/*.whl

  publish:
    name: publish to PyPI
    if: startsWith(github.ref, 'refs/tags/v')
    needs: [sdist, wheels]
    runs-on: ubuntu-latest
    environment:
      name: pypi
      url: https://pypi.org/p/pe-ddpg
    permissions:
      id-token: write  # trusted publishing: no token is stored
    steps:
      - uses: actions/download-artifact@v8
        with:
          path: dist
          merge-multiple: true
      - uses: pypa/gh-action-pypi-publish@release/v1
