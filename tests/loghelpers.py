"""Helpers shared by the tests: the pymcap-cli doctor, synthetic blocks, `hil` in this
process, and emulated benches of MPU-6050s behind TCA9548A multiplexers."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.block import SampleBlock


def run_cli(args, capsys):
    """`hil ARGS` in this process (the kernels stay loaded): (exit code, stdout, stderr)."""
    import cli

    with pytest.raises(SystemExit) as e:
        cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def mux_bench(name: str, chips: int, *, odr_hz: float, range_dps: int, emulation: str, extra: str = "") -> str:
    """A bench config: ``chips`` emulated MPU-6050s named g00, g01, .. on one emulated bus,
    two per TCA9548A channel (addresses 0x68 and 0x69), eight channels per mux (0x70, 0x71, ..).

    ``emulation`` is the body of the ``[emulation]`` table; ``extra`` is appended (faults ...)."""
    muxes = -(-chips // 16)
    lines = [f'[bench]\nname = "{name}"\n', '[buses]\nmain = "emulated"\n',
             f'[defaults]\npart = "MPU-6050"\nrange_dps = {range_dps}\nodr_hz = {odr_hz:g}\n']
    lines += [f'[[muxes]]\nname = "mux{m}"\naddress = 0x{0x70 + m:02x}\n' for m in range(muxes)]
    lines += [f'[[gyros]]\nname = "g{i:02d}"\nmux = "mux{i // 16}"\nchannel = {(i % 16) // 2}\n'
              f'address = 0x{0x68 + i % 2:02x}\n' for i in range(chips)]
    lines.append("[emulation]\n" + emulation.strip() + "\n")
    return "\n".join(lines) + extra


def doctor_cmd() -> str:
    exe = Path(sys.executable).parent / "pymcap-cli"
    if exe.exists():
        return str(exe)
    found = shutil.which("pymcap-cli")
    if not found:
        raise RuntimeError("pymcap-cli (test dependency) is not installed")
    return found


def doctor(path) -> dict:
    """Run ``pymcap-cli doctor`` on ``path``; return its summary (errors, warnings ...)."""
    out = subprocess.run([doctor_cmd(), "doctor", "--format", "jsonl", str(path)],
                         capture_output=True, text=True, timeout=120)
    summary = None
    findings = []
    for line in out.stdout.splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        rec = json.loads(line)
        if rec.get("type") == "summary":
            summary = rec
        elif rec.get("type") == "finding":
            findings.append(rec)
    assert summary is not None, f"doctor gave no summary: rc={out.returncode} {out.stderr[-500:]}"
    summary["findings"] = findings
    summary["returncode"] = out.returncode
    return summary


def assert_doctor_ok(path) -> dict:
    s = doctor(path)
    errors = [f for f in s["findings"] if f["severity"] == "error"]
    assert s["errors"] == 0 and s["returncode"] == 0, errors[:5]
    return s


def make_blocks(n_blocks=20, n=37, channels=8, rate=1000.0, seed=0, array="arr0", t0=1_000_000_000,
                gaps=False):
    """Random blocks with NaNs, raw counts, status bits and (optionally) seq gaps."""
    rng = np.random.default_rng(seed)
    names = [f"g{i // 3:02d}.{'xyz'[i % 3]}" for i in range(channels)]
    dt = int(round(1e9 / rate))
    out = []
    seq = 0
    for k in range(n_blocks):
        if gaps and k in (5, 11):
            seq += 3
        s = np.arange(seq, seq + n, dtype=np.int64)
        t = t0 + s * dt
        v = rng.normal(scale=0.3, size=(n, channels))
        v[rng.random((n, channels)) < 0.01] = np.nan
        raw = rng.integers(-32768, 32767, size=(n, channels), dtype=np.int32)
        st = rng.integers(0, 32, size=(n, channels), dtype=np.uint8)
        out.append(SampleBlock(array, tuple(names), t, v, raw, st, s, int(t[-1]) + 123, "rad/s"))
        seq += n
    return out


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64).view(np.int64)
