"""``hil import`` and ``hil export`` as functions: a CSV into a log; one array of a log (or a ROS 2 IMU bag) as CSV,
or as a rosbag2 directory of ``sensor_msgs/msg/Imu``; the options that belong
to the other format are refused (DESIGN.md §8).
"""

from __future__ import annotations

from hil.errors import BadInput

from replay.csvio import export_csv, import_csv
from replay.ros2_export import export_ros2_imu
from replay.ros2_import import open_log


def _names(text: str | None, skip_empty: bool) -> list[str] | None:
    if not text:
        return None
    names = [c.strip() for c in text.split(",")]
    return [c for c in names if c] if skip_empty else names


def export_log(run: str, out: str, fmt: str = "csv", *, array: str | None = None, units: str | None = None,
               channels: str | None = None, devices: str | None = None, average: bool = False,
               fused: str | None = None, compression: str | None = None, topics=(), stamp: str = "header",
               as_array: str | None = None, force: bool = False) -> str:
    """Export ``run`` to ``out`` as ``fmt`` (``csv`` or ``ros2-imu``) → the line saying what was written.

    ``channels`` and ``devices`` are comma-separated subsets; ``force`` lets a
    ros2-imu export replace an existing bag folder (``--force``).
    """
    if fmt == "ros2-imu":
        if units or channels:
            raise BadInput("--units/--channels: not for --format ros2-imu (rad/s, whole devices; use --devices)")
        with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
            res = export_ros2_imu(run, out, array=array, devices=_names(devices, True), average=average,
                                  fused=fused, reader=r, compression=compression or "lz4",
                                  overwrite=force)
        return (f"{res['output']}: {res['messages']} sensor_msgs/msg/Imu messages on "
                f"{len(res['topics'])} topics from {res['rows']} rows of array {res['array']}")
    if devices or average or fused or compression:
        raise BadInput("--devices/--average/--fused/--compression: only with --format ros2-imu")
    with open_log(run, topics, stamp=stamp, as_array=as_array) as r:
        res = export_csv(run, out, array=array, units=units, channels=_names(channels, False), reader=r)
    return f"{res['output']}: {res['rows']} rows of array {res['array']} ({res['units']})"


def import_log(csv_path: str, out: str, *, rate: float | None = None, units: str | None = None,
               array: str | None = None) -> str:
    """Import the CSV ``csv_path`` into the log ``out`` (docs/csv-format.md) → the line saying what was written."""
    res = import_csv(csv_path, out, rate=rate, units=units, array=array)
    return (f"{res['output']}: array {res['array']}, {len(res['channels'])} channels × "
            f"{res['rows']} samples ({res['units']}) from {csv_path}")


__all__ = ["export_log", "import_log"]
