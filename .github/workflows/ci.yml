name: ci
on: [push, pull_request]
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: make test (installs EGL/Mesa, the venv and the package)
        run: sudo -E env "PATH=$PATH" make test
      - name: make test-slow (the stage-level runs: PPO learning, the smoke pipeline)
        run: sudo -E env "PATH=$PATH" make test-slow
      - name: ruff
        run: .venv/bin/ruff check src tests benchmarks
