"""Fixtures shared by several test files."""

from __future__ import annotations

import resource
import subprocess
import sys
import time

import pytest


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """``hil demo`` run once, as a user runs it (a new process): (out dir, completed process, seconds).

    The seconds are the CPU time the demo used (user + system, all its threads): on
    a busy host the wall time also counts the other jobs. Tests read its outputs
    and must not change them."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "demo", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f"hil demo: {cpu:.1f} s CPU, {time.monotonic() - t0:.1f} s wall")
    return out, r, cpu
