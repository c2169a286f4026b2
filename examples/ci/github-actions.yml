# GitHub Actions: record an emulated bench, check it against a spec, keep the
# HTML report and the JUnit XML. Copy to .github/workflows/gyro-bench.yml of a
# gyrobench checkout (in another project, install gyrobench instead of ".",
# and point the paths at your own bench config and spec). docs/ci.md.
name: gyro-bench

on:
  push:
  pull_request:

jobs:
  bench:
    runs-on: ubuntu-latest
    timeout-minutes: 20
    steps:
      - uses: actions/checkout@v4

      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"

      - name: Install
        run: python -m pip install .

      - name: Warm the kernels
        # numba compiles the model, emulator and Allan kernels once (cached on disk)
        run: hil record examples/ci/bench.toml --duration 1s --clock virtual -o warm.mcap

      - name: Record the emulated bench
        run: hil record examples/ci/bench.toml --duration 30s --clock virtual -o run.mcap

      - name: Report against the spec
        # exit 1 if a limit fails: the job fails, the artifacts are still uploaded
        run: hil report run.mcap -o report --spec examples/ci/spec.toml --junit results/junit.xml

      - name: Upload the report and the JUnit XML
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: gyro-bench-report
          path: |
            report/
            results/junit.xml
            run.mcap
