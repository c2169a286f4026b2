"""Fixtures shared by several test files, and how `make test` spreads the files over two workers.

`make test` runs pytest-xdist with ``--dist loadfile --no-loadscope-reorder``:
a file runs on one worker (its module fixtures are built once), files whose
tests share a session fixture are sent to the same worker (the fixture is built
once: the scheduler below), and the groups that take longest go out first, so
no long file is left alone at the end.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

#: Files whose tests share one session fixture: one group each, so one worker builds it once.
SHARED_GROUPS = {
    "test_report.py": "demo", "test_junit.py": "demo",  # demo_run
    "test_ci_recipe.py": "venv", "test_plugin.py": "venv",  # ci_recipe_run
}
#: The longest groups (minutes on two busy cores, `--durations`), sent to the workers first.
LONG_FIRST = ("demo", "test_ekf.py", "venv", "test_emulated_serial.py",
              "test_serial_protocol.py", "test_load.py", "test_hostile.py", "test_report_stream.py",
              "test_record_i2c.py", "test_cli_foundation.py")


def xdist_group_of(path: str) -> str:
    """The xdist group of a test file (its name, or the group it shares a session fixture with)."""
    name = Path(path).name
    return SHARED_GROUPS.get(name, name)


class _FileGroups:
    """The xdist scheduler of ``--dist loadfile``, with the files of SHARED_GROUPS as one unit each."""

    @staticmethod
    def pytest_xdist_make_scheduler(config, log):
        if config.getvalue("dist") != "loadfile":
            return None
        from xdist.scheduler import LoadFileScheduling

        class FileGroupScheduling(LoadFileScheduling):
            def _split_scope(self, nodeid: str) -> str:
                return xdist_group_of(nodeid.split("::", 1)[0])

        return FileGroupScheduling(config, log)


def pytest_configure(config):
    if config.pluginmanager.hasplugin("xdist"):  # its hook exists only with pytest-xdist installed
        config.pluginmanager.register(_FileGroups(), "gyrobench-file-groups")


#: ``GYROBENCH_TEST_ORDER=reverse``: the test files in reverse order (the tests inside a
#: file keep theirs), to show that no file depends on one run before it.
ORDER_ENV = "GYROBENCH_TEST_ORDER"


def file_order(paths: list[str], *, workers: bool, reverse: bool) -> dict[str, int]:
    """The rank of each test file in the run: collection (alphabetical) order, reversed
    with ``reverse``; on xdist workers the long groups go first, in LONG_FIRST order or
    its reverse (so no long file is left alone at the end either way)."""
    files = list(dict.fromkeys(paths))
    if reverse:
        files.reverse()
    order = {f: i for i, f in enumerate(files)}
    if not workers:
        return order
    long = list(LONG_FIRST)[::-1] if reverse else list(LONG_FIRST)
    rank = {g: i for i, g in enumerate(long)}
    return {f: (rank.get(xdist_group_of(f), len(rank)), order[f]) for f in files}


def pytest_collection_modifyitems(config, items):
    """The files' order (:func:`file_order`; a stable sort keeps the order within a file).

    Every xdist worker sorts alike, so the collections the scheduler compares stay equal."""
    import os

    mode = os.environ.get(ORDER_ENV, "").strip().lower()
    if mode not in ("", "reverse"):
        raise pytest.UsageError(f"{ORDER_ENV}={mode!r}: the one order it takes is 'reverse'")
    workers = hasattr(config, "workerinput")
    if not workers and not mode:
        return
    rank = file_order([str(item.path) for item in items], workers=workers, reverse=bool(mode))
    items.sort(key=lambda item: rank[str(item.path)])


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """``hil demo`` run once, as a user runs it (a new process): (out dir, completed process, seconds).

    The seconds are the CPU time the demo used (user + system, all its threads): on
    a busy host the wall time also counts the other jobs. Tests read its outputs
    and must not change them."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    # set-up first, as the README has it: the kernels compiled (and cached) by `hil warm`,
    # so a fresh clone's cold cache is not counted as the demo's time
    w = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "warm"], capture_output=True, text=True,
                       timeout=900)
    assert w.returncode == 0, w.stderr
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "demo", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f"hil demo: {cpu:.1f} s CPU, {time.monotonic() - t0:.1f} s wall")
    return out, r, cpu


@pytest.fixture(scope="session")
def ci_recipe_run(tmp_path_factory):
    """The CI recipe of docs/ci.md run once (tests/venvhelpers.py): (checkout, venv dir, step results).

    test_ci_recipe.py checks the steps; test_plugin.py runs the example project with the
    venv the recipe's Install step filled from a copy of the sources, whose kernels the
    recipe's Warm step compiled (one cold compile in a new venv instead of two)."""
    from venvhelpers import run_ci_recipe

    return run_ci_recipe(tmp_path_factory.mktemp("ci"))
