"""``hil doctor``: what stands between this machine and a first recording.

Each check is a small function taking the paths (and the user's ids) it
looks at as arguments, so it runs the same on a board and on a fake tree in a
test.  A check returns :class:`Finding` rows: ``ok``, ``note`` (worth knowing,
nothing is broken) or ``problem`` (a recording of that kind will fail); each
note or problem carries the advice of what to do, from :data:`ADVICE`
(docs/hardware.md, "Troubleshooting", lists the same).  :func:`run_checks`
runs them all; the CLI exits 1 when a problem was found (a check failed,
DESIGN.md §8).
"""

from __future__ import annotations

import os
import re
import stat
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from hil.errors import DeviceError, HilError, SpecFailed

__all__ = ["Finding", "ADVICE", "permitted", "check_i2c_dev", "check_i2c_access", "check_i2c_scan",
           "check_serial_ports", "check_pty", "check_numba_cache", "check_packages", "check_iio",
           "run_checks", "Roots"]

#: What to do about each kind of problem (the same words as docs/hardware.md).
ADVICE = {
    "no_i2c_dev": ("load the i2c-dev module: sudo modprobe i2c-dev (and add i2c-dev to /etc/modules); "
                   "on a Raspberry Pi enable I2C: sudo raspi-config nonint do_i2c 0, or "
                   "dtparam=i2c_arm=on in /boot/firmware/config.txt, then reboot"),
    "no_i2c_bus": ("no /dev/i2c-* although i2c-dev is loaded: the I2C controller is off; "
                   "on a Raspberry Pi add dtparam=i2c_arm=on (and dtparam=i2c_arm_baudrate=400000) "
                   "to /boot/firmware/config.txt and reboot"),
    "i2c_permission": ("add your user to the group of the device: sudo usermod -aG {group} $USER, "
                       "then log out and in again (check with: id)"),
    "i2c_nothing": ("nothing answered on this bus: check power (3.3 V), SDA/SCL not swapped, "
                    "pull-ups (2.2-4.7 kΩ to 3.3 V, once per bus segment), the AD0/address pins, "
                    "and the mux address pins A0-A2"),
    "i2c_unknown": ("devices answer but none is a supported gyro: compare the addresses with "
                    "docs/chips.md (MPU-6050 0x68/0x69, ICM-42688-P 0x68/0x69, muxes 0x70-0x77)"),
    "i2c_scan_failed": ("the scan failed: another program may hold the bus, or the bus hangs "
                        "(a chip holding SDA low: power-cycle the board)"),
    "no_serial": ("no serial port: plug the microcontroller in, then look at dmesg for "
                  "cdc_acm/ftdi_sio/cp210x/ch341 messages; in a container, pass the device in"),
    "serial_permission": ("add your user to the group of the port: sudo usermod -aG {group} $USER, "
                          "then log out and in again"),
    "latency": ("USB-serial latency timer is {value} ms: frames arrive in {value} ms bursts; set it "
                "to 1 ms: echo 1 | sudo tee {path} (persistent: a udev rule, docs/hardware.md)"),
    "no_pty": ("pseudo-terminals do not work (hil emulate serial needs them): mount devpts "
               "(mount -t devpts devpts /dev/pts) or run the container with /dev/pts"),
    "numba_fallback": ("the package's __pycache__ is not writable; compiled kernels go to {path}; "
                       "set NUMBA_CACHE_DIR to a writable folder to choose where"),
    "numba_cache": ("no writable numba cache: every run recompiles its kernels (tens of seconds); "
                    "export NUMBA_CACHE_DIR=$HOME/.cache/numba (a writable folder)"),
    "package_missing": "install it: pip install -e . (in the project's virtualenv)",
    "package_old": "upgrade it: pip install -U '{requirement}'",
    "iio_permission": ("the IIO device files are not readable: a udev rule giving your group "
                       "access (docs/hardware.md) or run as root"),
}


@dataclass(frozen=True)
class Finding:
    """One row of the doctor's report."""

    check: str
    status: str          # "ok" | "note" | "problem"
    detail: str
    advice: str = ""
    kind: str = ""       # the key of ADVICE, for scripts

    def as_dict(self) -> dict:
        return {"check": self.check, "status": self.status, "detail": self.detail,
                "advice": self.advice, "kind": self.kind}


def _advice(kind: str, **kw) -> str:
    return ADVICE[kind].format(**kw)


def _problem(check, detail, kind, **kw) -> Finding:
    return Finding(check, "problem", detail, _advice(kind, **kw), kind)


def _note(check, detail, kind, **kw) -> Finding:
    return Finding(check, "note", detail, _advice(kind, **kw), kind)


def _group_name(gid: int) -> str:
    try:
        import grp

        return grp.getgrgid(gid).gr_name
    except (ImportError, KeyError):
        return str(gid)


def permitted(path, want: int, uid: int, groups) -> bool:
    """Whether user ``uid`` in ``groups`` may read (4), write (2) or both (6) ``path``,
    by its owner, group and mode bits (root may do anything but write a read-only mount)."""
    st = os.stat(path)
    if uid == 0:
        if want & 2:
            try:
                return not os.statvfs(path).f_flag & os.ST_RDONLY
            except OSError:
                return True
        return True
    mode = st.st_mode
    if st.st_uid == uid:
        bits = (mode >> 6) & 7
    elif st.st_gid in set(groups):
        bits = (mode >> 3) & 7
    else:
        bits = mode & 7
    return bits & want == want


@dataclass(frozen=True)
class Roots:
    """Where the checks look: a board's own folders, or a fake tree's."""

    dev: str = "/dev"
    sys: str = "/sys"
    proc: str = "/proc"

    @classmethod
    def under(cls, prefix: str | os.PathLike) -> "Roots":
        p = Path(prefix)
        return cls(str(p / "dev"), str(p / "sys"), str(p / "proc"))


def _i2c_devices(dev: str) -> list[Path]:
    d = Path(dev)
    if not d.is_dir():
        return []
    return sorted((p for p in d.iterdir() if re.fullmatch(r"i2c-\d+", p.name)),
                  key=lambda p: int(p.name[4:]))


def check_i2c_dev(roots: Roots) -> list[Finding]:
    """The i2c-dev interface: loaded (``/sys/class/i2c-dev`` or ``/proc/modules``) and buses present."""
    buses = _i2c_devices(roots.dev)
    loaded = (Path(roots.sys) / "class" / "i2c-dev").is_dir()
    mods = Path(roots.proc) / "modules"
    if not loaded and mods.exists():
        loaded = any(line.split(" ", 1)[0] == "i2c_dev" for line in mods.read_text().splitlines())
    if buses:
        names = ", ".join(str(p) for p in buses)
        return [Finding("i2c-dev", "ok", f"{len(buses)} I2C bus(es): {names}")]
    if not loaded:
        return [_problem("i2c-dev", f"i2c-dev is not loaded and {roots.dev} has no i2c-* device",
                         "no_i2c_dev")]
    return [_problem("i2c-dev", f"i2c-dev is loaded but {roots.dev} has no i2c-* device", "no_i2c_bus")]


def check_i2c_access(roots: Roots, *, uid: int | None = None, groups=None) -> list[Finding]:
    """Read/write permission on every ``/dev/i2c-N`` for this user and its groups."""
    uid = os.getuid() if uid is None else uid
    groups = os.getgroups() if groups is None else groups
    out = []
    for p in _i2c_devices(roots.dev):
        st = p.stat()
        group = _group_name(st.st_gid)
        if permitted(p, 6, uid, groups):
            out.append(Finding("i2c access", "ok", f"{p}: read/write (group {group})"))
        else:
            out.append(_problem("i2c access", f"{p}: no read/write access for uid {uid} "
                                f"(owner {st.st_uid}, group {group}, mode {stat.filemode(st.st_mode)})",
                                "i2c_permission", group=group))
    return out


def check_i2c_scan(buses: dict) -> list[Finding]:
    """``hil scan`` of each bus: ``buses`` maps a name to an open smbus2-like bus."""
    from drivers.i2c import scan

    out = []
    for name, bus in buses.items():
        try:
            r = scan(bus, name)
        except OSError as e:
            out.append(_problem("i2c scan", f"bus {name}: scan failed ({e.strerror or e})",
                                "i2c_scan_failed"))
            continue
        gyros = [d for d in r.devices if d.part]
        parts = sorted({d.part for d in gyros})
        if gyros:
            out.append(Finding("i2c scan", "ok", f"bus {name}: {len(gyros)} gyro(s) ({', '.join(parts)}), "
                               f"{len(r.muxes)} mux(es)"))
        elif r.devices or r.muxes:
            addrs = ", ".join(f"0x{d.address:02x}" for d in r.devices)
            out.append(_problem("i2c scan", f"bus {name}: {len(r.devices)} device(s) ({addrs or 'muxes only'}), "
                                f"no supported gyro", "i2c_unknown"))
        else:
            out.append(_problem("i2c scan", f"bus {name}: nothing answers", "i2c_nothing"))
    return out


def _open_buses(roots: Roots, uid: int, groups) -> dict:
    """smbus2 buses for the accessible /dev/i2c-N of the real /dev (not fake trees)."""
    if roots.dev != "/dev":
        return {}
    from drivers.bench import open_bus

    out = {}
    for p in _i2c_devices(roots.dev):
        if permitted(p, 6, uid, groups):
            try:
                out[p.name[4:]] = open_bus(int(p.name[4:]))
            except DeviceError:
                continue
    return out


def check_serial_ports(ports, roots: Roots, *, uid: int | None = None, groups=None) -> list[Finding]:
    """Serial ports (pyserial ``list_ports.comports()`` entries), access, USB-serial latency timers."""
    uid = os.getuid() if uid is None else uid
    groups = os.getgroups() if groups is None else groups
    ports = list(ports)
    if not ports:
        return [_note("serial", "no serial ports found", "no_serial")]
    out = []
    for p in ports:
        dev = p.device
        what = f"{dev} ({p.description})" if getattr(p, "description", None) not in (None, "n/a") else dev
        if os.path.exists(dev) and not permitted(dev, 6, uid, groups):
            st = os.stat(dev)
            group = _group_name(st.st_gid)
            out.append(_problem("serial", f"{what}: no read/write access (group {group})",
                                "serial_permission", group=group))
            continue
        lat = Path(roots.sys) / "bus" / "usb-serial" / "devices" / os.path.basename(dev) / "latency_timer"
        if lat.exists():
            try:
                ms = int(lat.read_text().strip())
            except ValueError:
                ms = None
            if ms is not None and ms > 1:
                out.append(_note("serial", f"{what}: latency_timer {ms} ms", "latency", value=ms, path=lat))
                continue
            out.append(Finding("serial", "ok", f"{what}: latency_timer {ms} ms"))
        else:
            out.append(Finding("serial", "ok", what))
    return out


def check_pty(openpty=os.openpty) -> list[Finding]:
    """A pseudo-terminal pair can be opened (``hil emulate serial`` serves on one)."""
    try:
        a, b = openpty()
    except OSError as e:
        return [_problem("pty", f"cannot open a pseudo-terminal ({e.strerror or e})", "no_pty")]
    name = os.ttyname(b) if hasattr(os, "ttyname") else "a pty"
    os.close(a)
    os.close(b)
    return [Finding("pty", "ok", f"pseudo-terminals work ({name})")]


def _writable_dir(path: Path, uid: int, groups) -> bool:
    """``path`` (or its nearest existing parent, where it would be made) is writable."""
    p = path
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    return p.is_dir() and permitted(p, 3, uid, groups)


def check_numba_cache(package_dirs, *, env=None, home: str | None = None, uid: int | None = None,
                      groups=None) -> list[Finding]:
    """Where numba keeps compiled kernels: NUMBA_CACHE_DIR, else each package's
    ``__pycache__``, else the user-wide cache (numba's cache locators, in that order)."""
    env = os.environ if env is None else env
    uid = os.getuid() if uid is None else uid
    groups = os.getgroups() if groups is None else groups
    if env.get("NUMBA_CACHE_DIR"):
        d = Path(env["NUMBA_CACHE_DIR"])
        if _writable_dir(d, uid, groups):
            return [Finding("numba cache", "ok", f"NUMBA_CACHE_DIR={d} is writable")]
        return [_problem("numba cache", f"NUMBA_CACHE_DIR={d} is not writable", "numba_cache")]
    stuck = [Path(p) / "__pycache__" for p in package_dirs
             if not _writable_dir(Path(p) / "__pycache__", uid, groups)]
    if not stuck:
        return [Finding("numba cache", "ok", "kernels are cached beside the package ("
                        + ", ".join(str(Path(p) / "__pycache__") for p in package_dirs) + ")")]
    base = env.get("XDG_CACHE_HOME") or os.path.join(home or os.path.expanduser("~"), ".cache")
    user = Path(base) / "numba"
    if _writable_dir(user, uid, groups):
        return [_note("numba cache", f"{stuck[0]} is not writable", "numba_fallback", path=user)]
    return [_problem("numba cache", f"{stuck[0]} and {user} are not writable", "numba_cache")]


def _version_tuple(v: str) -> tuple:
    return tuple(int(x) for x in re.findall(r"\d+", v.split("+")[0])[:4])


def check_packages(requirements, version_of) -> list[Finding]:
    """Installed versions against ``name>=min`` requirements (``version_of(name)`` → str or None).

    Requirements with an environment marker (extras, other Pythons) are skipped."""
    out, fine = [], []
    for req in requirements:
        if ";" in req:
            continue
        m = re.match(r"^\s*([A-Za-z0-9_.\-]+)(?:\[[^\]]*\])?\s*(?:>=\s*([0-9][0-9A-Za-z.\-]*))?", req)
        if not m:
            continue
        name, low = m.group(1), m.group(2)
        have = version_of(name)
        if have is None:
            out.append(_problem("packages", f"{name}: not installed (needs {req})", "package_missing"))
        elif low is not None and _version_tuple(have) < _version_tuple(low):
            out.append(_problem("packages", f"{name} {have}: older than {low}", "package_old",
                                requirement=req.strip()))
        else:
            fine.append(f"{name} {have}")
    if fine:
        out.insert(0, Finding("packages", "ok", ", ".join(fine)))
    return out


def check_iio(sysfs_iio: str, dev: str, *, uid: int | None = None, groups=None) -> list[Finding]:
    """Gyros bound to kernel IIO drivers, and whether their character devices are readable."""
    from drivers.iio import discover

    uid = os.getuid() if uid is None else uid
    groups = os.getgroups() if groups is None else groups
    try:
        devs = [d for d in discover(sysfs_iio) if d.is_gyro]
    except HilError as e:
        return [Finding("iio", "problem", str(e), "fix or unbind the driver; see hil scan --iio", "")]
    if not devs:
        return [Finding("iio", "ok", f"no gyro bound to a kernel IIO driver under {sysfs_iio}")]
    out = []
    for d in devs:
        node = Path(dev) / d.id
        if node.exists() and not permitted(node, 4, uid, groups):
            out.append(_problem("iio", f"{d.id} ({d.name}): {node} is not readable", "iio_permission"))
        else:
            out.append(Finding("iio", "ok", f"{d.id} ({d.name}): gyro {''.join(d.axes)}, "
                               f"{'buffered' if d.buffered else 'sysfs only'}"))
    return out


def _package_dirs() -> list[str]:
    here = Path(__file__).resolve().parent.parent
    return [str(here / p) for p in ("hil", "drivers", "fusion", "replay") if (here / p).is_dir()]


def _installed_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def run_checks(roots: Roots | None = None, *, scan: bool = True) -> list[Finding]:
    """Every check on this machine (or under ``roots``)."""
    roots = roots or Roots()
    uid, groups = os.getuid(), os.getgroups()
    out = check_i2c_dev(roots) + check_i2c_access(roots, uid=uid, groups=groups)
    if scan:
        buses = _open_buses(roots, uid, groups)
        try:
            out += check_i2c_scan(buses)
        finally:
            for b in buses.values():
                b.close()
    try:
        from serial.tools import list_ports

        ports = list_ports.comports() if roots.dev == "/dev" else []
    except ImportError:
        ports = []
    out += check_serial_ports(ports, roots, uid=uid, groups=groups)
    out += check_pty()
    out += check_numba_cache(_package_dirs(), uid=uid, groups=groups)
    try:
        reqs = metadata.requires("gyrobench") or []
    except metadata.PackageNotFoundError:
        reqs = []
    pk = check_packages(reqs, _installed_version)
    if pk and pk[0].status == "ok":
        pk[0] = Finding("packages", "ok", f"python {sys.version.split()[0]}, {pk[0].detail}")
    out += pk
    out += check_iio(str(Path(roots.sys) / "bus" / "iio" / "devices"), roots.dev, uid=uid, groups=groups)
    return out


def doctor_json(findings: list[Finding]) -> dict:
    """The ``hil doctor --json`` object (docs/cli-json.md)."""
    return {"version": 1, "ok": not any(f.status == "problem" for f in findings),
            "checks": [f.as_dict() for f in findings]}


def doctor_lines(findings: list[Finding]):
    """One line per check (status, check, detail), the advice indented below it."""
    for f in findings:
        yield f"{f.status:<8} {f.check}: {f.detail}"
        if f.advice:
            yield f"         -> {f.advice}"


def problems_found(findings: list[Finding]) -> None:
    """Exit 1 (SpecFailed) naming the checks with a problem; nothing if there is none."""
    problems = [f for f in findings if f.status == "problem"]
    if problems:
        raise SpecFailed(f"{len(problems)} problem(s) found: {', '.join(sorted({f.check for f in problems}))}")
