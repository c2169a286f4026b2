"""Kalibr ``imu.yaml`` files from a report: one per device and one for the array average.

Kalibr (github.com/ethz-asl/kalibr, ``kalibr_common/ConfigReader.py``,
``ImuParameters``) reads five numbers and a topic from an imu.yaml and rejects
the file when one is missing or not > 0:

====================================  =================  ===========================
key                                   unit               our source
====================================  =================  ===========================
``gyroscope_noise_density``  σ_g      rad/s/√Hz          N (Allan, slope −½ at τ = 1 s)
``gyroscope_random_walk``    σ_bg     rad/s²/√Hz         K (Allan, slope +½ at τ = 3 s)
``accelerometer_noise_density`` σ_a   m/s²/√Hz           given (``--accel-noise-density``)
``accelerometer_random_walk`` σ_ba    m/s³/√Hz           given (``--accel-random-walk``)
``update_rate``                       Hz                 the log's sample rate
``rostopic``                                              the device's ``hil export --format ros2-imu`` topic
====================================  =================  ===========================

All four are continuous-time densities, as Kalibr means them (it discretises
with ``σ_d = σ·√update_rate``, ConfigReader.getGyroStatistics); IEEE 952's N
[rad/√s] and K [rad/s/√s] are those densities already, no conversion.

A device's value is the largest over its axes (Kalibr has one number per
sensor; the largest is the conservative choice). The bench records no
accelerometer, so the accelerometer fields come only from the options: without
them no file is written and the reason is returned.

When K is not identified (a record too short to show the +½ slope), the curve
still bounds it: every term adds to the Allan variance, so
σ²(τ) ≥ K²·τ/3 at every τ and K ≤ min_τ σ_hi(τ)·√(3/τ) (σ_hi the upper end of the
68 % band). That bound is written, marked as such, with the record length the
+½ slope would need to rise clear of the floor (:func:`rrw_bound`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import BadInput

#: The keys Kalibr's ImuParameters reads, each of which must be > 0 (update_rate too).
KALIBR_KEYS = ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
               "gyroscope_random_walk", "rostopic", "update_rate")
_UNITS = {"accelerometer_noise_density": "m / s^2 / sqrt(Hz)", "accelerometer_random_walk": "m / s^3 / sqrt(Hz)",
          "gyroscope_noise_density": "rad / s / sqrt(Hz)", "gyroscope_random_walk": "rad / s^2 / sqrt(Hz)"}
#: How far above the floor the +½ line must rise to be read off: at 4 τ_cross the
#: K term is twice the floor's deviation (a slope the read-off resolves).
RISE_FACTOR = 4.0


@dataclass(frozen=True)
class KalibrImu:
    """The contents of one Kalibr imu.yaml (SI, continuous-time densities)."""

    rostopic: str
    update_rate: float
    gyroscope_noise_density: float
    gyroscope_random_walk: float
    accelerometer_noise_density: float
    accelerometer_random_walk: float
    comments: dict = field(default_factory=dict)   # key -> where the value comes from

    def check(self) -> None:
        """Kalibr's own checks (ImuParameters): every number finite and > 0, a topic string."""
        for key in KALIBR_KEYS:
            v = getattr(self, key)
            if key == "rostopic":
                if not (isinstance(v, str) and v.startswith("/")):
                    raise BadInput(f"Kalibr imu.yaml: rostopic must be a topic name, got {v!r}")
            elif not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise BadInput(f"Kalibr imu.yaml: {key} must be > 0, got {v!r}")

    def text(self) -> str:
        """The yaml text, keys in Kalibr's order, a unit and source comment on each number."""
        self.check()
        lines = []
        for key in KALIBR_KEYS:
            v = getattr(self, key)
            if key == "rostopic":
                lines.append(f"rostopic: {v}")
                continue
            note = self.comments.get(key, "")
            unit = _UNITS.get(key, "Hz")
            number = repr(float(v)) if key == "update_rate" else f"{float(v):.6e}"
            lines.append(f"{key}: {number}  # [ {unit} ]" + (f" {note}" if note else ""))
        return "\n".join(lines) + "\n"


def rrw_bound(taus, sigma_hi, duration_s: float) -> tuple[float, float, float]:
    """(K upper bound [rad/s²/√Hz], τ where the bound is set [s], record length that
    would show K [s]) from an Allan curve on which K was not identified.

    K ≤ σ_hi(τ)·√(3/τ) at every τ; the least is the bound. With K at most that,
    the +½ line K·√(τ/3) reaches the curve's floor σ_min no earlier than
    τ_cross = 3·(σ_min/K)², and is read off once it is RISE_FACTOR × further; the
    record needs that τ times this record's ratio of length to its longest τ."""
    pts = [(float(t), float(s)) for t, s in zip(taus, sigma_hi) if t and s and t > 0 and s > 0
           and math.isfinite(s)]
    if not pts:
        raise BadInput("Kalibr imu.yaml: the Allan curve has no finite point to bound K from")
    k, tau_k = min((s * math.sqrt(3.0 / t), t) for t, s in pts)
    floor = min(s for _, s in pts)
    tau_cross = 3.0 * (floor / k) ** 2
    tau_max = max(t for t, _ in pts)
    return k, tau_k, RISE_FACTOR * tau_cross * float(duration_s) / tau_max


def _axis_values(series: dict, method: str, duration_s: float):
    """(N, K, K comment, K message or None) of one report series."""
    c = series["coefficients"][method]
    n = c["si"].get("N")
    if n is None:
        raise BadInput(f"{series['name']}: gyroscope_noise_density (N) not identified "
                       f"({c.get('notes', {}).get('N', 'no τ-region with slope −½')})")
    k = c["si"].get("K")
    if k is not None and k > 0:
        return n, k, "K, identified", None
    bound, tau_k, need = rrw_bound(series["tau"], series["sigma_hi"], duration_s)
    why = c.get("notes", {}).get("K", "not identified")
    msg = (f"{series['name']}: gyroscope_random_walk (K) not identified in {duration_s:.0f} s ({why}); "
           f"written as the curve's upper bound {bound:.3e} rad/s²/√Hz (at τ {tau_k:.3g} s); "
           f"it shows only on a record of at least {_hours(need)} (longer if K is below the bound)")
    return n, bound, "upper bound from the curve: K not identified (report.json kalibr)", msg


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds:.0f} s"


def kalibr_imus(report: dict, *, accel_noise_density: float | None = None,
                accel_random_walk: float | None = None) -> tuple[dict, list[str]]:
    """``({file name: KalibrImu}, messages)`` for a report (fusion.report): ``imu_<device>.yaml``
    per device and ``imu.yaml`` for the array average. ``messages`` say what is bounded
    rather than identified, or why no file is written."""
    from replay.ros2_export import average_topic, device_topic

    given = [v for v in (accel_noise_density, accel_random_walk) if v is not None]
    if len(given) != 2:
        what = "neither" if not given else "only one of them"
        return {}, [f"imu.yaml not written: Kalibr needs accelerometer_noise_density and "
                    f"accelerometer_random_walk; the log has no accelerometer and {what} of "
                    "--accel-noise-density/--accel-random-walk was given"]
    for name, v in (("--accel-noise-density", accel_noise_density), ("--accel-random-walk", accel_random_walk)):
        if not (math.isfinite(v) and v > 0):
            raise BadInput(f"{name}: must be > 0 (m/s²/√Hz, m/s³/√Hz), got {v!r}")
    method, rate, dur, array = report["coefficient_method"], report["rate_hz"], report["duration_s"], report["array"]
    groups: dict[str, list[dict]] = {}
    for s in report["series"]:
        if s["kind"] == "channel":
            groups.setdefault(s["name"].rsplit(".", 1)[0], []).append(s)
        elif s["kind"] == "average":
            groups.setdefault("", []).append(s)
    out, messages, bounded = {}, [], []
    for dev, series in groups.items():
        name = "imu.yaml" if dev == "" else f"imu_{dev}.yaml"
        try:
            vals = [_axis_values(s, method, dur) for s in series]
        except BadInput as e:
            messages.append(f"{name} not written: {e}")
            continue
        if dev == "":
            messages += [m for *_, m in vals if m]        # the array's file: every axis said
        elif any(m for *_, m in vals):
            bounded.append(dev)
        n = max(v[0] for v in vals)
        i_k = max(range(len(vals)), key=lambda i: vals[i][1])
        comments = {"gyroscope_noise_density": "N, largest axis",
                    "gyroscope_random_walk": vals[i_k][2] + ", largest axis",
                    "accelerometer_noise_density": "given, not measured (no accelerometer in the log)",
                    "accelerometer_random_walk": "given, not measured (no accelerometer in the log)",
                    "update_rate": "sample rate of the log"}
        imu = KalibrImu(average_topic(array) if dev == "" else device_topic(array, dev), float(rate), n,
                        vals[i_k][1], float(accel_noise_density), float(accel_random_walk), comments)
        try:
            imu.check()
        except BadInput as e:           # e.g. no white-noise region at all: that file is left out
            messages.append(f"{name} not written: {e}")
            continue
        out[name] = imu
    if bounded:
        messages.append(f"imu_<device>.yaml: gyroscope_random_walk (K) not identified in {dur:.0f} s for "
                        f"{len(bounded)} of {len(groups) - ('' in groups)} devices ({', '.join(bounded[:4])}"
                        f"{' ...' if len(bounded) > 4 else ''}); their files hold the curve's upper bound")
    return out, messages


def write_kalibr_files(report: dict, out_dir, **accel) -> tuple[dict, list[str]]:
    """Write :func:`kalibr_imus` into ``out_dir``; returns ({file name: path}, messages)."""
    imus, messages = kalibr_imus(report, **accel)
    files = {}
    for name, imu in imus.items():
        p = Path(out_dir) / name
        p.write_text(imu.text(), encoding="utf-8")
        files[name] = str(p)
    return files, messages
