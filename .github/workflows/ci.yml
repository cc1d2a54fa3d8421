# The project's CI: .ci/run on a fresh clone (the README's test command, the slow tier, lint, the C++ tests,
# the sanitizers, both compilers, the packaging check).
name: ci

on:
  push:
    branches: [main]
  pull_request:

jobs:
  ci:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v7
      - uses: actions/setup-python@v7
        with:
          python-version: "3.11"
      - name: Compilers
        run: sudo apt-get install -y clang
      - run: CI=true bash .ci/run
        env:
          # torch's CPU build (requirements/cpu.txt pins the version; PyPI's Linux torch carries CUDA).
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
