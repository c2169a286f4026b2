"""The suite's file order (tests/conftest.py): plain, reversed with GYROBENCH_TEST_ORDER=reverse."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import LONG_FIRST, ORDER_ENV, file_order

ROOT = Path(__file__).resolve().parent.parent


def test_reverse_runs_the_files_back_to_front_and_keeps_long_groups_first_on_workers():
    files = ["t/test_a.py", "t/test_b.py", f"t/{LONG_FIRST[1]}", f"t/{LONG_FIRST[2]}", "t/test_z.py"]
    by = lambda rank: sorted(files, key=rank.__getitem__)  # noqa: E731
    assert by(file_order(files, workers=False, reverse=False)) == files
    assert by(file_order(files, workers=False, reverse=True)) == files[::-1]
    plain = by(file_order(files, workers=True, reverse=False))
    assert plain == [files[2], files[3], "t/test_a.py", "t/test_b.py", "t/test_z.py"]
    rev = by(file_order(files, workers=True, reverse=True))
    assert rev == [files[3], files[2], "t/test_z.py", "t/test_b.py", "t/test_a.py"]


def _collected(env_value: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != ORDER_ENV}
    if env_value is not None:
        env[ORDER_ENV] = env_value
    return subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-p", "no:cacheprovider",
                           "tests/test_import_graph.py", "tests/test_record_suite_order.py"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def test_the_environment_variable_reorders_a_real_collection_and_rejects_other_values():
    def files(r):
        assert r.returncode == 0, r.stderr
        return [line.split("::")[0].strip() for line in r.stdout.splitlines() if "::" in line]

    plain = list(dict.fromkeys(files(_collected(None))))
    rev = list(dict.fromkeys(files(_collected("reverse"))))
    assert plain == ["tests/test_import_graph.py", "tests/test_record_suite_order.py"]
    assert rev == plain[::-1]
    bad = _collected("random")
    assert bad.returncode != 0 and f"{ORDER_ENV}='random'" in bad.stdout + bad.stderr
