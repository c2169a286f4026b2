"""The side-by-side table of docs/allan.md: configured against identified N, B and K
per part and low-pass setting, for the default method (region read-off) and the
five-term fit, on emulated static arrays shaped by each output chain.

    python benchmarks/noise_table.py           # print the table
    python benchmarks/noise_table.py --write   # put it into docs/allan.md
    python benchmarks/noise_table.py --check   # exit 1 when docs/allan.md's table is stale

Each row: 8 channels of 2.9 h (hil.shaping.shaped_static) with N 0.6 °/√h at the
filter's input, B 40 °/h, K 250 °/h/√h; the realistic-static scenario row runs the
emulated array itself. The table in the docs carries a digest of the code and
data it was made from; --check recomputes the table and compares (~2 min on one
core), tests/test_noise.py compares the digest.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DOC = ROOT / "docs" / "allan.md"
BEGIN, END = "<!-- noise-table:begin", "<!-- noise-table:end -->"
#: what the table is made from: a change to any of them makes it stale
SOURCES = ("benchmarks/noise_table.py", "fusion/noise.py", "fusion/allan.py", "hil/shaping.py",
           "hil/errormodel.py", "hil/emulator.py", "drivers/chips.py",
           "hil/scenarios/realistic-static.toml")

SECONDS = float(1 << 20) / 100.0
CHANNELS = 8
N_DPH, B_DPH, K_DPH = 0.6, 40.0, 250.0
#: (part, ODR, low-pass code): the reset (or driver-default) code and one other
SETTINGS = (("MPU-6050", 100.0, 3), ("MPU-6050", 100.0, 2), ("ICM-42688-P", 200.0, None),
            ("ICM-42688-P", 200.0, 5), ("LSM6DSO", 104.0, None), ("LSM6DSO", 52.0, 2),
            ("BMI088-gyro", 100.0, 0x05), ("BMI088-gyro", 100.0, 0x07), ("L3GD20H", 100.0, None),
            ("L3GD20H", 100.0, 1))


def digest() -> str:
    h = hashlib.sha256()
    for rel in SOURCES:
        h.update(rel.encode())
        h.update((ROOT / rel).read_bytes())
    return h.hexdigest()[:16]


def _cell(values, total, fmt="{:.3g}"):
    import numpy as np

    got = [v for v in values if math.isfinite(v) and v > 0]
    if not got:
        return "not identified"
    lo, mid, hi = np.percentile(got, (16, 50, 84))
    return f"{fmt.format(mid)} [{fmt.format(lo)}, {fmt.format(hi)}] ({len(got)}/{total})"


def _row(label, setting, lowpass, y, rate, n_conf):
    from fusion import allan, noise

    cols = [label, setting, lowpass, f"{noise.to_deg_per_sqrt_hour(n_conf):.3g}"]
    res = [allan.oadev(y[:, c], rate) for c in range(y.shape[1])]
    for fn in (noise.slope_coefficients, noise.fit_coefficients):
        cs = [fn(r) for r in res]
        cols += [_cell([noise.to_deg_per_sqrt_hour(c.N) for c in cs], len(cs)),
                 _cell([noise.to_deg_per_hour(c.B) for c in cs], len(cs)),
                 _cell([noise.to_deg_per_hour_sqrt_hour(c.K) for c in cs], len(cs))]
    return "| " + " | ".join(cols) + " |"


def table() -> str:
    from drivers import chips
    from fusion import noise
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario
    from hil.shaping import Shaping, shaped_static

    n, b, k = (noise.from_deg_per_sqrt_hour(N_DPH), noise.from_deg_per_hour(B_DPH),
               noise.from_deg_per_hour_sqrt_hour(K_DPH))
    lines = ["| part | setting | low-pass | configured N °/√h | regions N °/√h | regions B °/h | "
             "regions K °/h/√h | fit N °/√h | fit B °/h | fit K °/h/√h |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, odr, code in SETTINGS:
        part = chips.part(name)
        sh = part.output_shaping(odr, code, range_dps=245 if name == "L3GD20H" else 250)
        y, rate = shaped_static(sh, SECONDS, CHANNELS, arw=n, bias_instability=b, rrw=k,
                                seed=int(sh.rate_hz))
        bw = "none" if sh.bandwidth_hz is None else f"{sh.bandwidth_hz:g} Hz"
        lines.append(_row(name, f"{odr:g} Hz, code {'reset' if code is None else code}", bw, y, rate,
                          sh.output_arw(n)))
    y, rate = shaped_static(Shaping(rate_hz=50.0), SECONDS, CHANNELS, arw=n, bias_instability=b,
                            rrw=k, hold=2, seed=50)
    lines.append(_row("2× sample-and-hold", "50 Hz ODR read at 100 Hz", "none", y, rate, n))
    sc = load_scenario("realistic-static")
    y = EmulatedArray(sc, gyros=CHANNELS, seed=3).read(int(SECONDS * sc.sample_rate))[0].values
    sh = sc.shaping
    lines.append(_row("realistic-static", f"{sh.odr_hz:g} Hz ODR read at {sc.sample_rate:g} Hz",
                      f"{sh.bandwidth_hz:g} Hz, order {sh.order}", y, sc.sample_rate,
                      sh.output_arw(sc.errors.arw)))
    return "\n".join(lines)


def block(text: str) -> str:
    return f"{BEGIN} sha256={digest()} -->\n{text}\n{END}"


def current_block(doc: str) -> str:
    a = doc.index(BEGIN)
    return doc[a:doc.index(END, a) + len(END)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="put the table into docs/allan.md")
    ap.add_argument("--check", action="store_true", help="exit 1 when docs/allan.md's table is stale")
    args = ap.parse_args(argv)
    new = block(table())
    doc = DOC.read_text()
    if args.check:
        same = current_block(doc) == new
        print("docs/allan.md: side-by-side table is " + ("current" if same else "STALE (run --write)"))
        return 0 if same else 1
    if args.write:
        DOC.write_text(doc.replace(current_block(doc), new))
        print(f"wrote the table into {DOC.relative_to(ROOT)}")
        return 0
    print(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
