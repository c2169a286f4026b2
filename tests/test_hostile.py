"""Hostile input: every command, fed what a careless or hostile user gives it.

Each case runs the real entry point (``cli.main``) in-process and must end
with exit 2 (bad usage, config or input file) or 3 (a device or the disk
failed), exactly one line on stderr, no traceback, and every file that
existed before the command byte for byte as it was (DESIGN.md §8). The
listed cases are those of issue 12; the generated ones cross each command
with malformed numbers, bad paths, wrong encodings and a full disk
(/dev/full gives a real ENOSPC without mounting anything).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _snapshot(d: Path) -> dict:
    out = {}
    for p in sorted(d.rglob("*")):
        if p.is_symlink() or not p.is_file():
            continue
        out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_cli(args, cwd: Path):
    """``hil ARGS`` in-process in ``cwd``: (exit code, stdout, stderr)."""
    import cli

    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main([str(a) for a in args])
                code = 0
            except SystemExit as e:
                code = e.code
    finally:
        os.chdir(old)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A folder of good and bad inputs."""
    d = tmp_path_factory.mktemp("hostile")
    code, _, err = run_cli(["simulate", "--scenario", "static", "--duration", "3s", "--channels", "2",
                            "-o", "e.mcap"], d)
    assert code == 0, err
    code, _, err = run_cli(["export", "e.mcap", "-o", "data.csv"], d)
    assert code == 0, err
    shutil.copy(ROOT / "examples" / "emulated-16.toml", d / "bench.toml")
    shutil.copy(ROOT / "examples" / "emulated-16.toml", d / "benchcfg.mcap")   # a config named .mcap
    shutil.copy(ROOT / "examples" / "serial-16.toml", d / "serial.toml")
    shutil.copy(ROOT / "hil" / "scenarios" / "static.toml", d / "scen.toml")
    shutil.copy(ROOT / "examples" / "spec-board.toml", d / "spec.toml")
    (d / "norate.csv").write_text("# units: rad/s\ng0,g1\n0.1,0.2\n0.3,0.4\n")
    (d / "onerow.csv").write_text("# units: rad/s\nt_ns,g0\n1000,0.5\n")
    (d / "latin1.csv").write_bytes("# units: rad/s\n# array: b\xe9nch\nt_ns,g0\n1,0.5\n".encode("latin-1"))
    (d / "utf16.csv").write_bytes("# units: rad/s\nt_ns,g0\n1,0.5\n".encode("utf-16"))
    (d / "tmax.csv").write_text(f"# units: rad/s\nt_ns,g0\n1,0.5\n{2**63 - 1},0.6\n")
    (d / "latin1.toml").write_bytes('[array]\nname = "b\xe9nch"\n'.encode("latin-1"))
    (d / "nul.toml").write_bytes(b"[array]\x00\nname = 1\n")
    (d / "empty.mcap").write_bytes(b"")
    (d / "text.mcap").write_text("this is not a log\n" * 4)
    (d / "trunc.mcap").write_bytes((d / "e.mcap").read_bytes()[:12])
    shutil.copy(d / "e.mcap", d / "log.csv")                  # an MCAP named as CSV
    shutil.copy(d / "e.mcap", d / "log.toml")                 # and as TOML
    (d / "folder").mkdir()
    os.mkfifo(d / "fifo")
    os.link(d / "e.mcap", d / "hard.mcap")
    for name in ("scen", "bench"):
        os.link(d / f"{name}.toml", d / f"{name}-hard.toml")
        os.symlink(d / f"{name}.toml", d / f"{name}-sym.toml")
    os.link(d / "data.csv", d / "data-hard.csv")
    os.symlink(d / "e.mcap", d / "sym.mcap")
    os.symlink(d / "data.csv", d / "sym.csv")
    os.symlink("/dev/full", d / "full.mcap")
    os.symlink("/dev/full", d / "full.csv")
    os.symlink("/dev/full", d / "full.toml")
    (d / "keep.txt").write_text("keep me\n")
    scen = {
        "rate.toml": "[array]\nsample_rate = 1e308\n",
        "irate.toml": "[array]\ninternal_rate = 1e308\n",
        "tau.toml": "[errors]\nbias_instability = 1e-4\nbi_tau = [1e-300, 1e300]\n",
        "c0.toml": "[model]\nc0 = -5\n",
        "bpd.toml": "[errors]\nbias_instability = 1e-4\nbi_per_decade = 1000000000\n",
        "arw.toml": "[errors]\narw = 1e308\n",
        "stim.toml": "[stimulus]\nz = 1e300\n",
        "stimnan.toml": "[stimulus]\nz = nan\n",
        "gyros.toml": "[array]\ngyros = 0\n",
    }
    for name, text in scen.items():
        (d / name).write_text(text)
    base = (d / "bench.toml").read_text()
    (d / "bench_arw.toml").write_text(base.replace("errors.arw = 8.7266e-05", "errors.arw = 1e308"))
    (d / "bench_bpd.toml").write_text(base.replace("errors.arw = 8.7266e-05",
                                                   "errors.arw = 8.7266e-05\nerrors.bias_instability = 1e-4\n"
                                                   "errors.bi_per_decade = 1000000000"))
    assert (d / "bench_arw.toml").read_text() != base
    code, _, err = run_cli(["import", "onerow.csv", "-o", "one.mcap"], d)
    assert code == 0, err
    return d


def check(bench: Path, args, codes=(2, 3), needle: str | None = None):
    before = _snapshot(bench)
    code, out, err = run_cli(args, bench)
    lines = err.strip().splitlines()
    assert code in codes, (args, code, err[-600:])
    assert "Traceback" not in err and "Warning" not in err, (args, err)
    assert len(lines) == 1, (args, lines)
    if needle is not None:
        assert needle in lines[0], (args, lines[0])
    after = _snapshot(bench)
    changed = [p for p in before if after.get(p) != before[p]]
    for p in sorted(set(after) - set(before), reverse=True):     # what the case wrote goes
        os.unlink(p)
    for name in ("rep", "sw"):
        shutil.rmtree(bench / name, ignore_errors=True)
    assert not changed, (args, changed)
    return code, out, lines[0]


# -- the cases listed in issue 12, part 4 ---------------------------------------------

LISTED = [
    # outputs that overwrite inputs
    (["export", "e.mcap", "-o", "e.mcap"], "is the input file"),
    (["recover", "e.mcap", "-o", "hard.mcap"], "is the input file"),
    (["export", "e.mcap", "-o", "sym.mcap"], "is the input file"),
    (["import", "data.csv", "-o", "data.csv"], "is the input file"),
    (["import", "data.csv", "-o", "sym.csv"], "is the input file"),
    (["fuse", "e.mcap", "--method", "average", "-o", "hard.mcap"], "is the input file"),
    (["record", "bench.toml", "--duration", "1s", "-o", "bench.toml"], "bench.toml"),
    (["record", "benchcfg.mcap", "--duration", "1s", "-o", "benchcfg.mcap"], "is the input file"),
    (["simulate", "--scenario", "scen.toml", "--duration", "1s", "-o", "scen.toml"], "scen.toml"),
    (["emulate", "serial", "serial.toml", "--link", "keep.txt"], "keep.txt"),
    # tracebacks that must be one line
    (["simulate", "--scenario", "static", "--duration", "1e308", "-o", "x.mcap"], "--duration"),
    (["record", "bench.toml", "--duration", "1e308", "-o", "x.mcap"], "--duration"),
    (["simulate", "--scenario", "static", "--duration", "1s", "--seed", "-1", "-o", "x.mcap"], "--seed"),
    (["sweep", "--scenario", "seed", "--n", "1,2", "--seed", "-1", "-o", "sw"], "--seed"),
    (["simulate", "--scenario", "rate.toml", "--duration", "1s", "-o", "x.mcap"], "sample_rate"),
    (["simulate", "--scenario", "irate.toml", "--duration", "1s", "-o", "x.mcap"], "internal_rate"),
    (["simulate", "--scenario", "tau.toml", "--duration", "1s", "-o", "x.mcap"], "bi_tau"),
    (["record", "bench_arw.toml", "--duration", "1s", "-o", "x.mcap"], "errors.arw"),
    (["record", "bench_bpd.toml", "--duration", "1s", "-o", "x.mcap"], "bi_per_decade"),
    (["replay", "e.mcap", "--speed", "1e-300"], "--speed"),
    (["report", "one.mcap", "-o", "rep"], "one.mcap"),
    (["sweep", "--scenario", "seed", "--n", "1,2", "--runs", "1", "--duration", "0.02s", "-o", "sw"],
     "--duration"),
    (["import", "latin1.csv", "-o", "x.mcap"], "byte 25"),
    (["import", "log.csv", "--units", "rad/s", "-o", "x.mcap"], "MCAP"),
    (["import", "tmax.csv", "-o", "x.mcap"], "9223372036854775807"),
    (["simulate", "--scenario", "static", "--duration", "1s", "-o", "full.mcap"], "full.mcap"),
    (["simulate", "--scenario", "static", "--duration", "1s", "-o", "full.csv"], "full.csv"),
    (["record", "bench.toml", "--duration", "0.2s", "-o", "full.mcap"], "full.mcap"),
    (["fuse", "e.mcap", "--method", "average", "-o", "full.mcap"], "full.mcap"),
    (["recover", "e.mcap", "-o", "full.mcap"], "full.mcap"),
    (["import", "data.csv", "-o", "full.mcap"], "full.mcap"),
    (["export", "e.mcap", "-o", "full.csv"], "full.csv"),
    (["init", "--emulate", "bench.toml", "-o", "full.toml", "--force"], "full.toml"),
    # unbounded memory, hangs
    (["simulate", "--scenario", "static", "--duration", "1s", "--channels", "1000000000", "-o", "x.mcap"],
     "GiB"),
    (["sweep", "--scenario", "seed", "--n", "100000000", "--runs", "1", "-o", "sw"], "GiB"),
    (["info", "fifo"], "FIFO"),
    (["replay", "fifo"], "FIFO"),
    (["recover", "fifo", "-o", "x.mcap"], "FIFO"),
    (["import", "fifo", "--units", "rad/s", "-o", "x.mcap"], "FIFO"),
    (["simulate", "--scenario", "fifo", "--duration", "1s", "-o", "x.mcap"], "FIFO"),
    # silent wrong input
    (["replay", "e.mcap", "--speed", "nan"], "--speed"),
    (["simulate", "--scenario", "c0.toml", "--duration", "1s", "-o", "x.mcap"], "c0"),
    (["simulate", "--scenario"], "--scenario"),
    (["report"], "RUN.mcap"),
    (["simulate", "--scenario", "static", "--duration", "1s", "--frobnicate", "-o", "x.mcap"], "frobnicate"),
]


@pytest.mark.parametrize("args,needle", LISTED, ids=[" ".join(a)[:60] for a, _ in LISTED])
def test_listed_case(bench, args, needle):
    code, _, line = check(bench, args, needle=needle)
    if "full." in " ".join(args):
        assert code == 3 and "No space left on device" in line


def test_record_json_prints_the_error_key_on_exit_3(bench):
    import json

    code, out, line = check(bench, ["record", "bench.toml", "--duration", "0.2s", "--json", "-o", "full.mcap"],
                            codes=(3,))
    doc = json.loads(out)
    assert doc["version"] == 1 and "No space left on device" in doc["error"] and "full.mcap" in doc["error"]


def test_a_bom_names_the_time_column(bench):
    """A UTF-8 byte order mark made the first column '\\ufefft_ns', imported as data."""
    (bench / "bom.csv").write_bytes("\ufeff# units: rad/s\nt_ns,g0\n5,0.5\n9,0.6\n".encode())
    code, out, err = run_cli(["import", "bom.csv", "-o", "bom.mcap"], bench)
    assert code == 0, err
    code, out, err = run_cli(["export", "bom.mcap", "-o", "bom-out.csv"], bench)
    text = (bench / "bom-out.csv").read_text()
    assert "t_ns,g0\n5,0.5\n9,0.59999999999999998\n" in text


def test_emulate_link_never_unlinks_what_it_did_not_create(bench):
    target = bench / "keep.txt"
    before = target.read_bytes()
    check(bench, ["emulate", "serial", "serial.toml", "--link", "keep.txt"])
    os.symlink(target, bench / "link-to-keep")
    check(bench, ["emulate", "serial", "serial.toml", "--link", "link-to-keep"], needle="link-to-keep")
    assert target.read_bytes() == before and os.path.islink(bench / "link-to-keep")


# -- generated cases ---------------------------------------------------------------------

BAD_NUMBERS = ["nan", "inf", "-inf", "-1", "0", "1e308", "-1e308", "1e-300", "", "abc", "1,2", "10q",
               "0x10", "1" * 400, "--"]

# (command prefix, option, suffix, values valid there and left out)
NUMERIC = [
    (["simulate", "--scenario", "static", "-o", "x.mcap"], "--duration", [], {"1e-300"}),
    (["simulate", "--scenario", "static", "--duration", "1s", "-o", "x.mcap"], "--channels", [], set()),
    (["simulate", "--scenario", "static", "--duration", "1s", "-o", "x.mcap"], "--seed", [], {"0"}),
    (["record", "bench.toml", "-o", "x.mcap"], "--duration", [], set()),
    (["replay", "e.mcap"], "--speed", [], set()),
    (["replay", "e.mcap", "--max"], "--from", [], set()),
    (["replay", "e.mcap", "--max"], "--to", [], set()),
    (["report", "e.mcap", "-o", "rep"], "--draws", [], set()),
    (["sweep", "--scenario", "seed", "--runs", "1", "-o", "sw"], "--n", [], {"1,2"}),
    (["sweep", "--scenario", "seed", "--n", "1", "-o", "sw"], "--runs", [], set()),
    (["sweep", "--scenario", "seed", "--n", "1", "--runs", "1", "-o", "sw"], "--duration", [], set()),
    (["sweep", "--scenario", "seed", "--n", "1", "--runs", "1", "-o", "sw"], "--rho", [], {"0", "1e-300"}),
    (["sweep", "--scenario", "seed", "--n", "1", "--runs", "1", "-o", "sw"], "--workers", [], set()),
    (["import", "norate.csv", "--units", "rad/s", "-o", "x.mcap"], "--rate", [], set()),
    (["scan"], "--bus", [], set()),
]
GEN_NUMERIC = [(pre + [opt, v] + suf, f"{pre[0]} {opt} {v[:12]!r}")
               for pre, opt, suf, skip in NUMERIC for v in BAD_NUMBERS if v not in skip]

BAD_INPUTS = ["missing.mcap", "folder", "fifo", "empty.mcap", "text.mcap", "trunc.mcap", "latin1.toml",
              "nul.toml", "utf16.csv", "log.toml"]
# commands with one input path, as a function of it
INPUT_COMMANDS = {
    "info": lambda p: ["info", p],
    "recover": lambda p: ["recover", p, "-o", "x.mcap"],
    "replay": lambda p: ["replay", p, "--max"],
    "report": lambda p: ["report", p, "-o", "rep"],
    "fuse": lambda p: ["fuse", p, "--method", "average", "-o", "x.mcap"],
    "export": lambda p: ["export", p, "-o", "x.csv"],
    "import": lambda p: ["import", p, "--units", "rad/s", "--rate", "100", "-o", "x.mcap"],
    "simulate": lambda p: ["simulate", "--scenario", p, "--duration", "1s", "-o", "x.mcap"],
    "record": lambda p: ["record", p, "--duration", "1s", "-o", "x.mcap"],
    "scan": lambda p: ["scan", "--emulate", p],
    "init": lambda p: ["init", "--emulate", p, "-o", "x.toml", "--force"],
    "spec": lambda p: ["report", "e.mcap", "-o", "rep", "--spec", p],
    "emulate": lambda p: ["emulate", "serial", p],
    "sweep": lambda p: ["sweep", "--scenario", p, "--n", "1", "--runs", "1", "-o", "sw"],
}
# a log is a log whatever its name; an empty TOML is a config of defaults
_OK_INPUT = {("import", "utf16.csv"), ("simulate", "empty.mcap"), ("spec", "empty.mcap"),
             ("sweep", "empty.mcap")} | {(c, "log.toml") for c in ("info", "recover", "replay", "report",
                                                                   "fuse", "export")}
GEN_INPUTS = [(f(p), f"{name} <- {p}") for name, f in INPUT_COMMANDS.items() for p in BAD_INPUTS
              if (name, p) not in _OK_INPUT]

# writers, as a function of the output path
OUTPUT_COMMANDS = {
    "simulate": lambda o: ["simulate", "--scenario", "scen.toml", "--duration", "1s", "--channels", "2", "-o", o],
    "fuse": lambda o: ["fuse", "e.mcap", "--method", "average", "-o", o],
    "recover": lambda o: ["recover", "e.mcap", "-o", o],
    "import": lambda o: ["import", "data.csv", "-o", o],
    "export": lambda o: ["export", "e.mcap", "-o", o],
    "record": lambda o: ["record", "bench.toml", "--duration", "0.2s", "-o", o],
    "init": lambda o: ["init", "--emulate", "bench.toml", "-o", o, "--force"],
}
# the command's own input (by name, hard link, symlink), a folder, a full disk, no folder
_SAME = {"simulate": ["scen.toml", "scen-hard.toml", "scen-sym.toml"],
         "fuse": ["e.mcap", "hard.mcap", "sym.mcap"], "recover": ["e.mcap", "hard.mcap", "sym.mcap"],
         "export": ["e.mcap", "hard.mcap", "sym.mcap"], "import": ["data.csv", "data-hard.csv", "sym.csv"],
         "record": ["bench.toml", "bench-hard.toml", "bench-sym.toml"],
         "init": ["bench.toml", "bench-hard.toml", "bench-sym.toml"]}
_EXT = {"export": "csv", "init": "toml"}
GEN_OUTPUTS = [(f(o), f"{name} -> {o}") for name, f in OUTPUT_COMMANDS.items()
               for o in _SAME[name] + ["folder", f"full.{_EXT.get(name, 'mcap')}",
                                       f"nodir/x.{_EXT.get(name, 'mcap')}"]]

# bad config values, scenario keys, through simulate and the bench's [emulation]
BAD_SCENARIO = [
    "[array]\nsample_rate = {}", "[array]\ninternal_rate = {}", "[array]\ngyros = {}",
    "[errors]\narw = {}", "[errors]\nsigma = {}", "[errors]\nrrw = {}", "[errors]\ncorrelation = {}",
    "[errors]\nbias_instability = 1e-4\nbi_per_decade = {}", "[model]\nc0 = {}", "[model]\nw0 = {}",
    "[stimulus]\nz = {}", "[stimulus]\nz = {{type = \"sine\", amplitude = 0.1, frequency = {}}}",
    "[analysis]\nsettle = {}",
]
BAD_VALUES = ["nan", "inf", "-inf", "-1", "1e308", "\"x\"", "true", "[1, 2]"]
GEN_SCENARIO = [(text.format(v), f"scenario {text.split(chr(10))[-1].split(' =')[0]} = {v}")
                for text in BAD_SCENARIO for v in BAD_VALUES
                if not (text == "[stimulus]\nz = {}" and v == "-1")]    # -1 rad/s is a rate

GENERATED = GEN_NUMERIC + GEN_INPUTS + GEN_OUTPUTS


def test_there_are_at_least_300_generated_cases():
    assert len(GENERATED) + len(GEN_SCENARIO) >= 300, len(GENERATED) + len(GEN_SCENARIO)


@pytest.mark.parametrize("args", [a for a, _ in GENERATED], ids=[i for _, i in GENERATED])
def test_generated_case(bench, args):
    check(bench, args)


@pytest.mark.parametrize("text", [t for t, _ in GEN_SCENARIO], ids=[i for _, i in GEN_SCENARIO])
def test_generated_scenario_value(bench, tmp_path, text):
    p = bench / "gen.toml"
    p.write_text(text + "\n")
    try:
        check(bench, ["simulate", "--scenario", "gen.toml", "--duration", "0.1s", "-o", "x.mcap"], codes=(2,))
    finally:
        p.unlink()


# -- a disk that fills up in the folder writers and in the middle of a log ---------------

@pytest.mark.parametrize("args,folder,victim,kept", [
    (["report", "e.mcap", "-o", "rep", "--force"], "rep", "report.json", ["coefficients.csv", "allan.csv"]),
], ids=["report"])
def test_a_full_disk_in_a_folder_writer_names_the_file(bench, args, folder, victim, kept):
    out = bench / folder
    out.mkdir()
    os.symlink("/dev/full", out / victim)  # that one file lands on a full disk (--force: the folder exists)
    try:
        code, _, err = run_cli(args, bench)
        lines = err.strip().splitlines()
        assert code == 3 and len(lines) == 1 and "Traceback" not in err, err
        assert f"{folder}/{victim}: cannot write: No space left on device" in lines[0], lines[0]
        for name in kept:  # what was written before the disk filled stays
            assert (out / name).stat().st_size > 0
    finally:
        shutil.rmtree(out, ignore_errors=True)


class _FillsUp(io.RawIOBase):
    """A file that takes ``room`` bytes, then fails as a full disk does (ENOSPC)."""

    def __init__(self, f, room: int) -> None:
        self.f, self.room = f, room

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        if self.room <= 0:
            raise OSError(28, "No space left on device")
        n = min(len(b), self.room)
        self.f.write(bytes(b[:n]))
        self.room -= n
        return n

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        super().close()
        self.f.close()


def test_a_log_that_fills_the_disk_keeps_every_chunk_written_before(tmp_path):
    """The disk fills up in the middle of a recording: the writer says which file, exit
    3, and the chunks that reached the disk are all there for ``hil recover``."""
    import numpy as np

    from hil.block import SampleBlock
    from hil.errors import DeviceError
    from hil.log import LogWriter
    from replay.recover import recover

    path = tmp_path / "filling.mcap"
    w = LogWriter(path, autoflush=False, flush_s=0.05)
    w._mcap._f.flush()
    head = path.stat().st_size  # magic, header, metadata: on disk before the disk fills
    w._mcap._f = _FillsUp(w._mcap._f, 400_000)
    rows, failed = 0, None
    rng = np.random.default_rng(3)
    for k in range(200):
        t = (k * 1000 + np.arange(1000)) * 1_000_000  # 1 kHz, 1 s per block
        v = rng.normal(size=(1000, 4))
        try:
            w.write_block(SampleBlock("a", ("c0", "c1", "c2", "c3"), t, v, np.zeros((1000, 4), np.int32),
                                      np.zeros((1000, 4), np.uint8), k * 1000 + np.arange(1000), 0, "rad/s"))
            rows += 1000
        except DeviceError as e:
            failed = str(e)
            break
    assert failed is not None and str(path) in failed and "No space left on device" in failed
    with pytest.raises(DeviceError):
        w.close()
    assert w.closed
    size = path.stat().st_size
    assert size == head + 400_000  # all the disk took
    report = recover(str(path), str(tmp_path / "back.mcap"))
    kept = report.samples_kept
    print(f"disk full after {size} bytes: {rows} rows written before it, {kept} recovered")
    assert rows - 2 * 1000 <= kept <= rows + 1000  # at most the open chunk and its block are gone
