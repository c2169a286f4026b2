"""Are the README quickstart's outputs the same at two git revisions?

Runs, in a temporary clone of each revision (the same Python, so the same
packages), the quickstart's emulated chain:

    hil simulate --scenario seed --duration 1s --channels 16 -o run.mcap --json
    hil fuse run.mcap --method ekf -o fused.mcap --json
    hil record examples/emulated-16.toml --duration D --clock virtual -o board.mcap --fuse average --json
    hil report board.mcap -o report/ --json
    hil report fused.mcap -o report-fused/ --json

and compares

* the logs message by message with the `mcap` library (not our reader): per
  topic the sequence of (log time, publish time, payload bytes), the schemas
  and channel records, the metadata records and the attachments' names, media
  types and bytes. Creation times (``gyrobench.created_unix_ns``, attachment
  ``create_time``) are left out; so is the file's chunking (chunks are cut on
  wall time). ``--ignore-metadata NAME`` leaves a whole metadata record out
  (named in the output);
* report.json and every CSV/YAML file of the report folders, byte for byte;
* the commands' JSON summaries, with the wall-time fields left out.

Prints every difference and exits 1 if there is any, 0 if none.

A live writer also emits a stream's pending rows once no new rows came for a
wall-clock while (docs/log-format.md, flushing), so on a heavily loaded
machine one message of ``hil record`` can come out cut in two at one revision
and not at the other (the same rows, other message boundaries): a difference
reported only as "N messages vs N+1" on the sample and fused topics of
board.mcap is that; run again on a quieter machine to tell.

    .venv/bin/python benchmarks/compare_outputs.py [BASE [HEAD]] [--duration 10s] [--keep DIR]

BASE defaults to 3b68765 (the revision the refactor started from), HEAD to HEAD.
Both revisions are taken from the repository this script is in; a first run
compiles the numba kernels of each clone (minutes on a small machine).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BASE = "3b68765"
#: JSON summary keys that hold wall-clock measurements (they differ run to run)
WALL_KEYS = {"wall_seconds", "wall_s", "elapsed_s", "seconds_wall"}
#: (metadata record, key) pairs written at creation time
CREATION_KEYS = {("gyrobench", "created_unix_ns")}


def steps(duration: str) -> list[tuple[str, list[str]]]:
    return [
        ("simulate", ["simulate", "--scenario", "seed", "--duration", "1s", "--channels", "16", "-o", "run.mcap",
                      "--json"]),
        ("fuse", ["fuse", "run.mcap", "--method", "ekf", "-o", "fused.mcap", "--json"]),
        ("record", ["record", "{repo}/examples/emulated-16.toml", "--duration", duration, "--clock", "virtual",
                    "-o", "board.mcap", "--fuse", "average", "--json"]),
        ("report", ["report", "board.mcap", "-o", "report", "--json"]),
        ("report-fused", ["report", "fused.mcap", "-o", "report-fused", "--json"]),
    ]


def checkout(rev: str, dest: Path) -> str:
    """A clone of REPO at ``rev`` (resolved in REPO) in ``dest``; returns the full commit hash."""
    full = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"], check=True,
                          capture_output=True, text=True).stdout.strip()
    subprocess.run(["git", "clone", "--quiet", "--no-checkout", str(REPO), str(dest)], check=True)
    subprocess.run(["git", "-C", str(dest), "checkout", "--quiet", full], check=True)
    return full


def run_chain(clone: Path, out: Path, duration: str) -> dict[str, dict]:
    """Run the steps with the clone's code (its tree first on the path); returns each step's JSON."""
    out.mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(clone), PYTHONDONTWRITEBYTECODE="1")
    launcher = ("import sys, cli; from pathlib import Path; "
                f"assert Path(cli.__file__).resolve().parent == Path({str(clone)!r}).resolve(), cli.__file__; "
                "sys.argv[0] = 'hil'; cli.main()")
    results = {}
    for name, args in steps(duration):
        args = [a.replace("{repo}", str(clone)) for a in args]
        p = subprocess.run([sys.executable, "-c", launcher, *args], cwd=out, env=env, capture_output=True,
                           text=True)
        if p.returncode != 0:
            raise SystemExit(f"{clone.name}: hil {' '.join(args)} exited {p.returncode}: {p.stderr.strip()[-2000:]}")
        results[name] = json.loads(p.stdout)
        print(f"  {clone.name}: hil {name} ok", file=sys.stderr)
    return results


def log_content(path: Path, ignore_metadata: set[str]) -> dict:
    """A log as comparable parts, read with the mcap library."""
    from mcap.reader import make_reader

    topics: dict[str, list] = {}
    channels, schemas = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
            channels[channel.topic] = (channel.message_encoding, dict(channel.metadata),
                                       schema.name if schema else None)
            if schema is not None:
                schemas[schema.name] = (schema.encoding, bytes(schema.data))
        f.seek(0)
        meta = []
        for m in make_reader(f).iter_metadata():
            if m.name in ignore_metadata:
                continue
            meta.append((m.name, {k: v for k, v in m.metadata.items() if (m.name, k) not in CREATION_KEYS}))
        f.seek(0)
        atts = [(a.name, a.media_type, bytes(a.data)) for a in make_reader(f).iter_attachments()]
    return {"topics": topics, "channels": channels, "schemas": schemas, "metadata": meta, "attachments": atts}


def compare_logs(name: str, a: Path, b: Path, ignore_metadata: set[str]) -> list[str]:
    ca, cb = log_content(a, ignore_metadata), log_content(b, ignore_metadata)
    diffs = []
    for topic in sorted(set(ca["topics"]) | set(cb["topics"])):
        ma, mb = ca["topics"].get(topic, []), cb["topics"].get(topic, [])
        if len(ma) != len(mb):
            diffs.append(f"{name}: {topic}: {len(ma)} messages vs {len(mb)}")
        for i, (x, y) in enumerate(zip(ma, mb)):
            if x != y:
                what = [k for k, u, v in zip(("log_time", "publish_time", "payload"), x, y) if u != v]
                diffs.append(f"{name}: {topic}: message {i} differs in {', '.join(what)}")
                break
    for part in ("channels", "schemas"):
        for key in sorted(set(ca[part]) | set(cb[part])):
            if ca[part].get(key) != cb[part].get(key):
                diffs.append(f"{name}: {part[:-1]} {key}: {ca[part].get(key)!r:.200} vs {cb[part].get(key)!r:.200}")
    if ca["metadata"] != cb["metadata"]:
        ra, rb = ca["metadata"], cb["metadata"]
        for i in range(max(len(ra), len(rb))):
            x = ra[i] if i < len(ra) else None
            y = rb[i] if i < len(rb) else None
            if x != y:
                diffs.append(f"{name}: metadata record {i}: {x} vs {y}")
    if ca["attachments"] != cb["attachments"]:
        diffs.append(f"{name}: attachments differ: {[a[:2] for a in ca['attachments']]} vs "
                     f"{[b[:2] for b in cb['attachments']]}")
    return diffs


def compare_files(a: Path, b: Path) -> list[str]:
    """report.json and the CSV/YAML files of two report folders, byte for byte."""
    diffs = []
    names = sorted({p.name for d in (a, b) for p in d.iterdir()
                    if p.suffix in (".json", ".csv", ".yaml") and p.is_file()})
    for n in names:
        pa, pb = a / n, b / n
        if not pa.exists() or not pb.exists():
            diffs.append(f"{a.name}/{n}: only in {'head' if not pa.exists() else 'base'}")
        elif pa.read_bytes() != pb.read_bytes():
            diffs.append(f"{a.name}/{n}: bytes differ")
    return diffs


def _strip_wall(obj):
    if isinstance(obj, dict):
        return {k: _strip_wall(v) for k, v in obj.items() if k not in WALL_KEYS}
    if isinstance(obj, list):
        return [_strip_wall(v) for v in obj]
    return obj


def compare(base_out: Path, head_out: Path, ja: dict, jb: dict, ignore_metadata: set[str]) -> list[str]:
    diffs = []
    for log in ("run.mcap", "fused.mcap", "board.mcap"):
        diffs += compare_logs(log, base_out / log, head_out / log, ignore_metadata)
    for rep in ("report", "report-fused"):
        diffs += compare_files(base_out / rep, head_out / rep)
    for step in ja:
        if _strip_wall(ja[step]) != _strip_wall(jb[step]):
            diffs.append(f"hil {step} --json: {json.dumps(_strip_wall(ja[step]))[:300]} vs "
                         f"{json.dumps(_strip_wall(jb[step]))[:300]}")
    return diffs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base", nargs="?", default=DEFAULT_BASE)
    ap.add_argument("head", nargs="?", default="HEAD")
    ap.add_argument("--duration", default="10s", help="hil record duration (virtual clock)")
    ap.add_argument("--ignore-metadata", action="append", default=[], metavar="NAME",
                    help="leave this metadata record out of the log comparison (repeatable)")
    ap.add_argument("--keep", default=None, help="keep the clones and outputs in this folder")
    args = ap.parse_args(argv)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="compare-outputs-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        outs, js = [], []
        for label, rev in (("base", args.base), ("head", args.head)):
            clone = work / label
            full = checkout(rev, clone)
            print(f"{label}: {rev} = {full}", file=sys.stderr)
            js.append(run_chain(clone, work / f"{label}-out", args.duration))
            outs.append(work / f"{label}-out")
        diffs = compare(outs[0], outs[1], js[0], js[1], set(args.ignore_metadata))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if args.ignore_metadata:
        print(f"metadata records left out: {', '.join(sorted(args.ignore_metadata))}")
    for d in diffs:
        print(d)
    print(f"{len(diffs)} difference(s) between {args.base} and {args.head}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
