# GitLab CI: the same steps as github-actions.yml; the JUnit XML shows in the
# merge request's test report. Copy into .gitlab-ci.yml of a gyrobench
# checkout (in another project, install gyrobench instead of "."). docs/ci.md.
gyro-bench:
  image: python:3.11-slim
  timeout: 20m
  script:
    - python -m pip install .
    - hil record examples/ci/bench.toml --duration 1s --clock virtual -o warm.mcap
    - hil record examples/ci/bench.toml --duration 30s --clock virtual -o run.mcap
    - hil report run.mcap -o report --spec examples/ci/spec.toml --junit results/junit.xml
  artifacts:
    when: always
    paths:
      - report/
      - results/junit.xml
      - run.mcap
    reports:
      junit: results/junit.xml
