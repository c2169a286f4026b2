"""CLI habits of the ROS 2 tool chain: outputs are not overwritten without ``--force``
(``ros2 bag record -o`` refuses an existing output), and ``hil record`` without
``--duration`` records until Ctrl-C or SIGTERM with the log finalized."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

import cli
from hil.paths import holds_data, refuse_existing
from hil.errors import BadInput

ROOT = Path(__file__).resolve().parents[1]
EX16 = ROOT / "examples" / "emulated-16.toml"
SPEC = ROOT / "examples" / "spec-board.toml"
SENTINEL = b"keep me: an earlier result\n"


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def digest(path: Path) -> str:
    """Content of a file or a folder tree (names and bytes), to show it did not change."""
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(path.rglob("*")):
            h.update(str(p.relative_to(path)).encode())
            if p.is_file():
                h.update(p.read_bytes())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    """A 0.5 s simulated log, the input of the commands that read one."""
    d = tmp_path_factory.mktemp("habits")
    log = d / "in.mcap"
    code = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "simulate", "--scenario", "static",
                           "--duration", "20s", "--channels", "2", "-o", str(log)], capture_output=True,
                          text=True, timeout=600)
    assert code.returncode == 0, code.stderr
    csv = d / "in.csv"
    r = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "export", str(log), "-o", str(csv)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return log, csv


def test_what_holds_data(tmp_path):
    assert not holds_data(tmp_path / "absent")
    (tmp_path / "empty").touch()
    assert not holds_data(tmp_path / "empty")            # as mktemp leaves it: nothing to lose
    (tmp_path / "folder").mkdir()
    assert not holds_data(tmp_path / "folder")
    (tmp_path / "folder" / "x").write_bytes(b"")
    assert holds_data(tmp_path / "folder")               # a folder with anything in it
    (tmp_path / "full").write_bytes(b"1")
    assert holds_data(tmp_path / "full")
    os.symlink(tmp_path / "absent", tmp_path / "dangling")
    assert not holds_data(tmp_path / "dangling")
    os.symlink(tmp_path / "full", tmp_path / "link")
    assert holds_data(tmp_path / "link")                 # what a link points at is what would be lost
    assert not holds_data("/dev/null")                   # a device is written to, not replaced
    refuse_existing([None, tmp_path / "absent", tmp_path / "empty"], force=False)
    refuse_existing(tmp_path / "full", force=True)
    with pytest.raises(BadInput, match=r"full: the output file exists; give --force to overwrite it"):
        refuse_existing([tmp_path / "absent", tmp_path / "full"], force=False)


def _commands(log: Path, csv: Path):
    """Every command that writes a file or folder: (name, output name, args with OUT for the output);
    an output name with a suffix is a file, without one a folder."""
    return [
        ("demo", "out", ["demo", "--out", "OUT"]),
        ("model", "out", ["model", "--out", "OUT"]),
        ("simulate", "out.mcap", ["simulate", "--scenario", "static", "--duration", "2s", "--channels", "2",
                                  "-o", "OUT"]),
        ("record", "out.mcap", ["record", EX16, "--duration", "0.2s", "--clock", "virtual", "-o", "OUT"]),
        ("recover", "out.mcap", ["recover", log, "-o", "OUT"]),
        ("import", "out.mcap", ["import", csv, "-o", "OUT"]),
        ("export csv", "out.csv", ["export", log, "-o", "OUT"]),
        ("export ros2-imu", "out", ["export", log, "--format", "ros2-imu", "-o", "OUT"]),
        ("fuse", "out.mcap", ["fuse", log, "--method", "average", "-o", "OUT"]),
        ("fuse --plot", "out", ["fuse", log, "--method", "average", "-o", "FRESH", "--plot", "OUT"]),
        ("report", "out", ["report", log, "-o", "OUT"]),
        ("report --junit", "out.xml", ["report", log, "-o", "FRESH", "--spec", SPEC, "--junit", "OUT"]),
        ("sweep", "out", ["sweep", "--scenario", "seed", "--n", "1", "--runs", "1", "--duration", "0.1s",
                          "-o", "OUT"]),
        ("sweep --junit", "out.xml", ["sweep", "--scenario", "seed", "--n", "1", "--runs", "1", "--duration",
                                      "0.1s", "-o", "FRESH", "--spec", SPEC, "--junit", "OUT"]),
        ("init", "out.toml", ["init", "--emulate", EX16, "-o", "OUT"]),
    ]


def _existing(tmp_path: Path, name: str) -> Path:
    out = tmp_path / name
    if out.suffix:
        out.write_bytes(SENTINEL)
    else:
        out.mkdir()
        (out / "earlier.txt").write_bytes(SENTINEL)
    return out


@pytest.mark.parametrize("name", [c[0] for c in _commands(Path(), Path())])
def test_every_writing_command_refuses_an_existing_output(name, small_log, tmp_path, capsys):
    kind, args = next((k, a) for n, k, a in _commands(*small_log) if n == name)
    out = _existing(tmp_path, kind)
    before = digest(out)
    fresh = tmp_path / "fresh"
    argv = [out if a == "OUT" else fresh if a == "FRESH" else a for a in args]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 2, (name, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0] and "--force" in lines[0], err
    assert "Traceback" not in err and stdout == ""
    assert digest(out) == before and not fresh.exists()       # refused before any work


@pytest.mark.parametrize("name", ["simulate", "record", "recover", "import", "export csv",
                                  "fuse", "init"])
def test_force_overwrites(name, small_log, tmp_path, capsys):
    kind, args = next((k, a) for n, k, a in _commands(*small_log) if n == name)
    out = _existing(tmp_path, kind)
    code, _, err = run_cli([out if a == "OUT" else a for a in args] + ["--force"], capsys)
    assert code == 0, err
    if out.suffix:
        assert out.read_bytes() != SENTINEL and out.stat().st_size > len(SENTINEL)
    else:
        assert any(p.suffix == ".mcap" for p in out.iterdir())


def test_force_replaces_an_earlier_bag_only(small_log, tmp_path, capsys):
    """--force on a rosbag2 export replaces an earlier export's files and deletes nothing else."""
    log, _ = small_log
    bag = tmp_path / "bag"
    assert run_cli(["export", log, "--format", "ros2-imu", "-o", bag], capsys)[0] == 0
    first = sorted(p.name for p in bag.iterdir())
    assert run_cli(["export", log, "--format", "ros2-imu", "-o", bag, "--force"], capsys)[0] == 0
    assert sorted(p.name for p in bag.iterdir()) == first
    (bag / "notes.txt").write_bytes(SENTINEL)
    code, _, err = run_cli(["export", log, "--format", "ros2-imu", "-o", bag, "--force"], capsys)
    assert code == 2 and "notes.txt" in err and len(err.strip().splitlines()) == 1
    assert (bag / "notes.txt").read_bytes() == SENTINEL and sorted(p.name for p in bag.iterdir()) == \
        sorted(first + ["notes.txt"])


def test_an_empty_output_is_not_refused(small_log, tmp_path, capsys):
    """An empty file (mktemp) and an empty folder hold nothing: no --force needed."""
    log, _ = small_log
    out = tmp_path / "empty.mcap"
    out.touch()
    assert run_cli(["recover", log, "-o", out], capsys)[0] == 0 and out.stat().st_size > 0
    folder = tmp_path / "bag"
    folder.mkdir()
    assert run_cli(["export", log, "--format", "ros2-imu", "-o", folder], capsys)[0] == 0


def _record_until(sig, tmp_path, min_wait_s: float = 2.0):
    """``hil record`` with no --duration, stopped by ``sig`` once it has written chunks."""
    out = tmp_path / "run.mcap"
    p = subprocess.Popen([sys.executable, "-c", "import cli; cli.main()", "record", str(EX16), "--clock", "real",
                          "-o", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        # numba compiles on a cold cache before the log is opened: wait for the log to grow
        while not (out.exists() and out.stat().st_size > 20_000) and time.monotonic() - t0 < 300:
            assert p.poll() is None, p.communicate()
            time.sleep(0.05)
        t_started = time.monotonic()
        time.sleep(min_wait_s)
        wall = time.monotonic() - t_started
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, stdout, stderr, out, wall


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_record_without_duration_runs_until_a_signal(sig, tmp_path):
    code, stdout, stderr, out, wall = _record_until(sig, tmp_path)
    assert code == 0, stderr
    assert "Traceback" not in stderr
    # the summary: one line per array with its sample count, and how it ended
    line = next(ln for ln in stdout.splitlines() if ": board16: " in ln)
    samples = int(line.split(": board16: ")[1].split()[0])
    m = next(ln for ln in stderr.splitlines() if "interrupted after" in ln)
    recorded_s = float(m.split("interrupted after ")[1].split()[0])
    assert recorded_s >= wall                      # it ran for as long as it was left running
    # every row of 250 Hz device time is in the log, counted by mcap-python (not our reader)
    with open(out, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        assert summ is not None and summ.statistics.message_count > 0      # finalized: summary and footer
        names = {c.topic: c.id for c in summ.channels.values()}
        gyro = summ.statistics.channel_message_counts[names["/gyro/board16"]]
        assert gyro > 0
        rec = next(m for m in r.iter_metadata() if m.name == "recording")
    assert rec.metadata["duration_s"] == "inf" and rec.metadata["clock"] == "real"
    assert abs(samples - 250 * recorded_s) <= 250 * 0.6, (samples, recorded_s)


def test_record_without_duration_needs_the_real_clock(tmp_path, capsys):
    out = tmp_path / "run.mcap"
    code, _, err = run_cli(["record", EX16, "--clock", "virtual", "-o", out], capsys)
    assert code == 2 and "--duration" in err and "--clock real" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
