"""``hil export RUN.mcap --format ros2-imu -o DIR``: a log as a standard ROS 2 bag.

The output is a rosbag2 directory (``metadata.yaml`` + one ``.mcap``) whose
topics are all ``sensor_msgs/msg/Imu``, one message per sample, so that the
tools of the field (``ros2 bag``, rosbags, Foxglove, allan_variance_ros2,
Kalibr's converters, imu_utils) read it with the standard message types only:

* one topic per device, ``/imu/<array>/<device>`` (:func:`device_topic`);
  ``header.stamp`` = the sample time, ``header.frame_id`` = the device;
* ``--average``: the per-sample mean over the devices, ``/imu/<array>/average``;
* ``--fused METHOD``: the fused estimate, ``/imu/<array>/fused_<method>``, with
  its variance on the diagonal of ``angular_velocity_covariance``.

docs/log-format.md ("ROS 2 IMU export") gives the field rules: axes a device
does not measure are NaN, there is no orientation (``orientation_covariance[0]
= -1``) and, without a recorded accelerometer, ``linear_acceleration_covariance[0]
= -1``, as the message definition asks.

Messages are built a whole sample block at a time: the CDR layout of an Imu
message is fixed once the frame id is known, so a topic's messages are rows of
one numpy record array (a template row plus the stamp, the rates and the
covariance diagonal written as columns), merged in log-time order and handed to
:meth:`hil.mcap.McapFileWriter.add_message_records`. Memory is bounded by a
block; no Python runs per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from hil.block import STATES_SUFFIX, Status
from hil.cdr import ros2msg_text
from hil.errors import BadInput
from hil.log import LIBRARY, PROFILE
from hil.mcap import MESSAGE_HEAD_LEN, McapFileWriter, Op
from hil.model import scale_factor
from replay.align import follow
from replay.reader import LogReader, join_blocks

# ---------------------------------------------------------------------------
# The message type, as data
# ---------------------------------------------------------------------------

IMU_TYPE = "sensor_msgs/msg/Imu"
IMU_PREFIX = "/imu/"

#: rosbag2 metadata version written (Jazzy and later read 9; rosbags reads 1..9).
ROSBAG2_VERSION = 9

#: REP 2011 type description hash (RIHS01) of sensor_msgs/msg/Imu, the value the
#: Jazzy ``ros2 bag record`` stores as ``type_description_hash``; the test checks
#: it against rosbags' own ``hash_rihs01``.
IMU_RIHS01 = "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"

# The .msg files of ROS 2 Jazzy (common_interfaces sensor_msgs, std_msgs,
# geometry_msgs; rcl_interfaces builtin_interfaces), joined the way rosbag2
# stores a ros2msg schema (hil.cdr.ros2msg_text).
IMU_MSG = ros2msg_text("""\
# This is a message to hold data from an IMU (Inertial Measurement Unit)
#
# Accelerations should be in m/s^2 (not in g's), and rotational velocity should be in rad/sec
#
# If the covariance of the measurement is known, it should be filled in (if all you know is the
# variance of each measurement, e.g. from the datasheet, just put those along the diagonal)
# A covariance matrix of all zeros will be interpreted as "covariance unknown", and to use the
# data a covariance will have to be assumed or gotten from some other source
#
# If you have no estimate for one of the data elements (e.g. your IMU doesn't produce an
# orientation estimate), please set element 0 of the associated covariance matrix to -1
# If you are interpreting this message, please check for a value of -1 in the first element of each
# covariance matrix, and disregard the associated estimate.

std_msgs/Header header

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z

""", [
    ("std_msgs/Header", """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id

"""),
    ("builtin_interfaces/Time", """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec

"""),
    ("geometry_msgs/Quaternion", """\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1

"""),
    ("geometry_msgs/Vector3", """\
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
"""),
])

AXES = ("x", "y", "z")

#: ``--compression`` -> the MCAP Chunk compression written. lz4 (the default)
#: compresses these fixed-layout messages ~10x at several times zstd's speed;
#: zstd makes a smaller bag (~12x); none writes the records as they are.
EXPORT_COMPRESSIONS = {"lz4": "lz4", "zstd": "zstd", "none": ""}
#: Levels: lz4 0 (its fast mode; 3 and up is the slow HC mode), zstd 1.
EXPORT_LEVELS = {"lz4": 0, "zstd": 1, "none": 0}

#: Byte offsets inside an Imu CDR body after the frame id (relative to the
#: 8-aligned end of the header): orientation (4 f8), its covariance (9 f8),
#: angular_velocity (3 f8), covariance, linear_acceleration, covariance.
_ORI, _ORI_COV, _AV, _AV_COV, _LA, _LA_COV, _BODY_END = 0, 32, 104, 128, 200, 224, 296
_MSG_HEAD = MESSAGE_HEAD_LEN  # MCAP Message record: opcode u8, length u64, channel u16, sequence u32, log/publish u64
_CDR_HEAD = 4   # encapsulation 00 01 00 00 (CDR little endian)


def device_topic(array: str, device: str) -> str:
    """Topic of one device's samples in a ros2-imu export: ``/imu/<array>/<device>``."""
    return f"{IMU_PREFIX}{array}/{device}"


def average_topic(array: str) -> str:
    """Topic of the array average: ``/imu/<array>/average``."""
    return f"{IMU_PREFIX}{array}/average"


def fused_imu_topic(array: str, method: str) -> str:
    """Topic of a fused estimate: ``/imu/<array>/fused_<method>``."""
    return f"{IMU_PREFIX}{array}/fused_{method}"


def imu_body_offset(frame_id_len: int) -> int:
    """Offset (from the CDR origin, after the 4-byte header) where the
    orientation starts for a frame id of ``frame_id_len`` UTF-8 bytes: stamp (8),
    string length (4), the bytes and their NUL, padded to 8 for the float64s."""
    end = 8 + 4 + frame_id_len + 1
    return end + (-end % 8)


class ImuLayout:
    """The fixed CDR/MCAP record layout of one topic's Imu messages.

    ``records(t_ns, rate, var)`` gives the MCAP Message records of ``n`` samples
    as a ``uint8[n, size]`` array: ``rate[n, 3]`` in rad/s (NaN for axes not
    measured), ``var[n, 3]`` the angular velocity variance (None: unknown, 0).
    """

    def __init__(self, channel_id: int, frame_id: str, *, accel: bool = False):
        fid = frame_id.encode("utf-8")
        self.frame_id = frame_id
        self.channel_id = int(channel_id)
        a = imu_body_offset(len(fid))
        self.body = _MSG_HEAD + _CDR_HEAD + a  # byte offset of the orientation in a record
        payload = _CDR_HEAD + a + _BODY_END
        self.size = _MSG_HEAD + payload
        b = self.body
        self.dtype = np.dtype({
            "names": ["seq", "log", "pub", "sec", "nsec", "av", "vxx", "vyy", "vzz"],
            "formats": ["<u4", "<u8", "<u8", "<i4", "<u4", ("<f8", 3), "<f8", "<f8", "<f8"],
            "offsets": [11, 15, 23, 35, 39, b + _AV, b + _AV_COV, b + _AV_COV + 32, b + _AV_COV + 64],
            "itemsize": self.size})
        t = bytearray(self.size)
        t[0] = Op.MESSAGE
        t[1:9] = int(22 + payload).to_bytes(8, "little")
        t[9:11] = self.channel_id.to_bytes(2, "little")
        t[31:35] = b"\x00\x01\x00\x00"
        t[43:47] = (len(fid) + 1).to_bytes(4, "little")
        t[47:47 + len(fid)] = fid
        t[b + _ORI + 24:b + _ORI + 32] = np.float64(1.0).tobytes()          # w = 1: no rotation
        t[b + _ORI_COV:b + _ORI_COV + 8] = np.float64(-1.0).tobytes()       # no orientation estimate
        if not accel:
            t[b + _LA_COV:b + _LA_COV + 8] = np.float64(-1.0).tobytes()     # no accelerometer
        self.template = np.frombuffer(bytes(t), np.uint8)
        self.seq = 0

    def records(self, t_ns: np.ndarray, rate: np.ndarray, var: np.ndarray | None = None,
                out: np.ndarray | None = None) -> np.ndarray:
        """The records, in a new ``uint8[n, size]`` array or written into ``out``
        (any ``[n, size]`` view whose rows are contiguous)."""
        n = int(t_ns.shape[0])
        raw = np.empty((n, self.size), np.uint8) if out is None else out
        raw[:] = self.template
        rec = raw.view(self.dtype)[:, 0]
        rec["seq"] = (np.arange(self.seq, self.seq + n) & 0xFFFFFFFF).astype(np.uint32)
        self.seq += n
        t = np.asarray(t_ns, np.int64)
        rec["log"] = t
        rec["pub"] = t
        sec, nsec = np.divmod(t, 1_000_000_000)
        rec["sec"] = sec
        rec["nsec"] = nsec
        rec["av"] = rate
        if var is not None:
            rec["vxx"], rec["vyy"], rec["vzz"] = var[:, 0], var[:, 1], var[:, 2]
        return raw


def merge_records(parts: list[tuple[ImuLayout, np.ndarray, np.ndarray]]):
    """Merge the records of several topics into log-time order (ties: in the
    order of ``parts``). Returns (buffer, channel_ids, log_times, offsets)."""
    parts = [p for p in parts if p[1].shape[0]]
    if not parts:
        return None
    t0, size = parts[0][1], parts[0][0].size
    if all(p[0].size == size and (p[1] is t0 or np.array_equal(p[1], t0)) for p in parts):
        # the usual case, devices of one array sampled together: interleave rows
        k, n = len(parts), t0.shape[0]
        buf = np.stack([p[2] for p in parts], axis=1).reshape(-1)
        cids = np.tile(np.array([p[0].channel_id for p in parts], np.int64), n)
        return buf, cids, np.repeat(t0, k), np.arange(n * k, dtype=np.int64) * size
    t = np.concatenate([p[1] for p in parts])
    rank = np.concatenate([np.full(p[1].shape[0], i, np.int64) for i, p in enumerate(parts)])
    order = np.lexsort((np.arange(t.size), rank, t))
    sizes = np.concatenate([np.full(p[1].shape[0], p[0].size, np.int64) for p in parts])
    cids = np.concatenate([np.full(p[1].shape[0], p[0].channel_id, np.int64) for p in parts])
    if len({p[0].size for p in parts}) == 1:
        recs = np.concatenate([p[2] for p in parts])[order]
        offsets = np.arange(t.size, dtype=np.int64) * parts[0][0].size
        return recs.reshape(-1), cids[order], t[order], offsets
    size_sorted = sizes[order]
    offsets = np.concatenate(([0], np.cumsum(size_sorted)[:-1]))
    where = np.empty(t.size, np.int64)
    where[order] = offsets
    buf = np.empty(int(size_sorted.sum()), np.uint8)
    start = 0
    for p in parts:
        n = p[1].shape[0]
        _place_rows(buf, where[start:start + n], p[2])
        start += n
    return buf, cids[order], t[order], offsets


@numba.njit(cache=True, nogil=True)
def _place_rows(buf, dest, rows):  # pragma: no cover - compiled
    """Copy ``rows[i]`` to ``buf[dest[i]:dest[i] + rows.shape[1]]``."""
    m = rows.shape[1]
    for i in range(rows.shape[0]):
        o = dest[i]
        buf[o:o + m] = rows[i]


@numba.njit(cache=True, nogil=True)
def _encode_interleaved(buf, size, t, values, status, cols, seq0, av, missing):  # pragma: no cover - compiled
    """Records (``size`` bytes) of ``k = cols.shape[0]`` topics x ``n`` rows into ``buf`` (row
    major: row i of topic j at ``(i * k + j) * size``), which hold the templates
    already: the sequence, log/publish time, header stamp and angular velocity
    of :meth:`ImuLayout.records`. False as soon as a message would have no axis."""
    n = t.shape[0]
    k = cols.shape[0]
    f8 = np.empty(1, np.float64)
    b8 = f8.view(np.uint8)
    i8 = np.empty(1, np.int64)
    bi8 = i8.view(np.uint8)
    u4 = np.empty(1, np.uint32)
    b4 = u4.view(np.uint8)
    for i in range(n):
        ti = t[i]
        sec = ti // 1_000_000_000
        nsec = ti - sec * 1_000_000_000
        for j in range(k):
            o = (i * k + j) * size
            u4[0] = (seq0[j] + i) & 0xFFFFFFFF
            buf[o + 11:o + 15] = b4
            i8[0] = ti
            buf[o + 15:o + 23] = bi8
            buf[o + 23:o + 31] = bi8
            u4[0] = sec & 0xFFFFFFFF
            buf[o + 35:o + 39] = b4
            u4[0] = nsec
            buf[o + 39:o + 43] = b4
            present = False
            for a in range(3):
                c = cols[j, a]
                v = np.nan
                if c >= 0 and not (status[i, c] & missing):
                    v = values[i, c]
                if not np.isnan(v):
                    present = True
                f8[0] = v
                p = o + av + 8 * a
                buf[p:p + 8] = b8
            if not present:
                return False
    return True


# ---------------------------------------------------------------------------
# The rosbag2 directory
# ---------------------------------------------------------------------------


@dataclass
class _Topic:
    name: str
    layout: ImuLayout
    count: int = 0


def _clear_bag(path: Path) -> None:
    """Remove the files of an earlier rosbag2 export in ``path`` (``--force``): its
    ``metadata.yaml`` and ``.mcap`` files only; a folder holding anything else is kept
    (and then refused), so ``--force`` never deletes what is not a bag."""
    if not (path.is_dir() and (path / "metadata.yaml").is_file()):
        return
    entries = list(path.iterdir())
    bag = [p for p in entries if p.is_file() and not p.is_symlink()
           and (p.name == "metadata.yaml" or p.suffix == ".mcap")]
    if len(bag) != len(entries):
        other = next(p.name for p in entries if p not in bag)
        raise BadInput(f"{path}: holds {other}, which is not part of a rosbag2 export; "
                       "--force replaces only an earlier export")
    for p in bag:
        p.unlink()


@dataclass
class Ros2ImuBag:
    """A rosbag2 directory being written (``metadata.yaml`` + ``<name>_0.mcap``)."""

    path: Path
    compression: str = "lz4"
    topics: dict = field(default_factory=dict)
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if self.overwrite:
            _clear_bag(self.path)
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BadInput(f"{self.path}: exists and is not an empty directory "
                           "(a rosbag2 export writes a new directory)")
        self.path.mkdir(parents=True, exist_ok=True)
        self.file = f"{self.path.name}_0.mcap"
        if self.compression not in EXPORT_COMPRESSIONS:
            raise BadInput(f"--compression {self.compression!r}: one of "
                           f"{', '.join(EXPORT_COMPRESSIONS)}")
        self._w = McapFileWriter(self.path / self.file, profile=PROFILE, library=f"{LIBRARY} ros2-imu",
                                 compression=EXPORT_COMPRESSIONS[self.compression],
                                 level=EXPORT_LEVELS[self.compression], chunk_bytes=BATCH_BYTES)
        self._sid = self._w.add_schema(IMU_TYPE, "ros2msg", IMU_MSG.encode())
        self.t_min: int | None = None
        self.t_max = 0
        self._spare = None   # (key, records buffer) free for reuse by write_rows

    def add_topic(self, name: str, frame_id: str, *, accel: bool = False) -> ImuLayout:
        if name in self.topics:
            raise BadInput(f"topic {name} would be written twice (device names must differ)")
        cid = self._w.add_channel(name, self._sid, "cdr", {
            "offered_qos_profiles": "", "topic_type_hash": IMU_RIHS01})
        lay = ImuLayout(cid, frame_id, accel=accel)
        self.topics[name] = _Topic(name, lay)
        return lay

    def write_rows(self, lays: list[ImuLayout], t: np.ndarray, values: np.ndarray, status: np.ndarray,
                   cols: list[list[int | None]]) -> bool:
        """Write one message per row for each topic in ``lays`` (all sampled at
        ``t``, records of one size), encoded by one kernel straight into
        interleaved (log-time) order: ``cols[j]`` are the x, y, z columns of
        ``values`` for ``lays[j]`` (None: not measured), a sample flagged MISSING
        in ``status`` is NaN (as :func:`device_rates`). Returns False, writing
        nothing, when a row of some device has no axis (no message for it)."""
        n, k, size = int(t.shape[0]), len(lays), lays[0].size
        key = (n, tuple(id(lay) for lay in lays))
        if self._spare is not None and self._spare[0] == key:
            buf = self._spare[1]     # the templates are in place; the kernel rewrites every field
        else:
            buf = np.empty((n, k * size), np.uint8)
            buf[:] = np.stack([lay.template for lay in lays]).reshape(-1)
            buf = buf.reshape(-1)
        self._spare = None
        seq0 = np.array([lay.seq for lay in lays], np.int64)
        c = np.array([[-1 if x is None else x for x in cc] for cc in cols], np.int64)
        if not _encode_interleaved(buf, size, np.asarray(t, np.int64), values, status, c, seq0,
                                   lays[0].body + _AV, int(Status.MISSING)):
            return False
        cids = np.tile(np.array([lay.channel_id for lay in lays], np.int64), n)
        self._w.add_message_records(buf, cids, np.repeat(t, k), np.arange(n * k, dtype=np.int64) * size)
        if self._w.chunk_pending == 0:   # written out as a chunk: the buffer is free for the next rows
            self._spare = (key, buf)
        for lay in lays:
            lay.seq += n
            self.topics[_name_of(self.topics, lay)].count += n
        lo, hi = int(t[0]), int(t[-1])
        self.t_min = lo if self.t_min is None else min(self.t_min, lo)
        self.t_max = max(self.t_max, hi)
        return True

    def write(self, parts: list[tuple[ImuLayout, np.ndarray, np.ndarray]]) -> int:
        """Write the records of one time slice (several topics), merged by time."""
        merged = merge_records(parts)
        if merged is None:
            return 0
        buf, cids, t, offs = merged
        self._w.add_message_records(buf, cids, t, offs)
        for lay, tt, _ in parts:
            self.topics[_name_of(self.topics, lay)].count += int(tt.shape[0])
        lo, hi = int(t.min()), int(t.max())
        self.t_min = lo if self.t_min is None else min(self.t_min, lo)
        self.t_max = max(self.t_max, hi)
        return int(t.shape[0])

    def close(self) -> dict:
        meta = self.metadata_yaml()
        inner = meta.split("\n", 1)[1]
        self._w.add_metadata("rosbag2", {"serialized_metadata": _dedent(inner)})
        self._w.finish()
        (self.path / "metadata.yaml").write_text(meta, encoding="utf-8")
        return {t.name: t.count for t in self.topics.values()}

    def metadata_yaml(self) -> str:
        """rosbag2 ``metadata.yaml`` (version 9 fields, as rosbag2_storage writes them)."""
        start = self.t_min or 0
        dur = max(0, self.t_max - start) if self.t_min is not None else 0
        total = sum(t.count for t in self.topics.values())
        lines = ["rosbag2_bagfile_information:",
                 f"  version: {ROSBAG2_VERSION}",
                 "  storage_identifier: mcap",
                 "  duration:", f"    nanoseconds: {dur}",
                 "  starting_time:", f"    nanoseconds_since_epoch: {start}",
                 f"  message_count: {total}",
                 "  topics_with_message_count:"]
        for t in self.topics.values():
            lines += ["    - topic_metadata:",
                      f"        name: {t.name}",
                      f"        type: {IMU_TYPE}",
                      "        serialization_format: cdr",
                      "        offered_qos_profiles: []",
                      f"        type_description_hash: {IMU_RIHS01}",
                      f"      message_count: {t.count}"]
        if not self.topics:
            lines[-1] += " []"
        lines += ["  compression_format: \"\"",
                  "  compression_mode: \"\"",
                  "  relative_file_paths:", f"    - {self.file}",
                  "  files:",
                  f"    - path: {self.file}",
                  "      starting_time:", f"        nanoseconds_since_epoch: {start}",
                  "      duration:", f"        nanoseconds: {dur}",
                  f"      message_count: {total}",
                  "  custom_data: ~",
                  "  ros_distro: \"\""]
        return "\n".join(lines) + "\n"


def _name_of(topics: dict, lay: ImuLayout) -> str:
    for name, t in topics.items():
        if t.layout is lay:
            return name
    raise KeyError(lay.frame_id)


def _dedent(text: str) -> str:
    return "\n".join(ln[2:] if ln.startswith("  ") else ln for ln in text.splitlines())


# ---------------------------------------------------------------------------
# A log's array -> Imu rows
# ---------------------------------------------------------------------------


def device_axes(channels) -> dict[str, list[int | None]]:
    """Device -> column index of its x, y, z channel (None where not measured),
    from channel names ``<device>.<axis>``; in channel order."""
    out: dict[str, list[int | None]] = {}
    for i, ch in enumerate(channels):
        dev, _, axis = ch.rpartition(".")
        if not dev or axis not in AXES:
            raise BadInput(f"channel {ch!r}: a ros2-imu export needs channels named <device>.x|y|z")
        cols = out.setdefault(dev, [None, None, None])
        cols[AXES.index(axis)] = i
    return out


def device_rates(values: np.ndarray, status: np.ndarray, cols: list[int | None]) -> np.ndarray:
    """``rate[n, 3]`` of one device: its columns, NaN for axes it does not measure
    and for samples flagged MISSING."""
    n = values.shape[0]
    out = np.full((n, 3), np.nan)
    for k, c in enumerate(cols):
        if c is not None:
            v = values[:, c]
            out[:, k] = np.where(status[:, c] & Status.MISSING, np.nan, v)
    return out


def present_rows(rate: np.ndarray) -> np.ndarray:
    """Rows with at least one axis present (a message per sample that exists)."""
    return ~np.all(np.isnan(rate), axis=1)


def export_ros2_imu(log_path, out_dir, *, array: str | None = None, devices=None,
                    average: bool = False, fused: str | None = None, reader=None,
                    batch_messages: int = 0, compression: str = "lz4", overwrite: bool = False) -> dict:
    """Write one array of a log as a rosbag2 directory of ``sensor_msgs/msg/Imu``.

    ``devices``: a subset of device names (default: all); ``average``: add the
    array average topic; ``fused``: add the estimates of this fusion method;
    ``batch_messages``: messages encoded per step (default: about one MCAP
    chunk, BATCH_BYTES); ``compression``: lz4 (default), zstd or none
    (:data:`EXPORT_COMPRESSIONS`); ``overwrite``: replace an earlier export in
    ``out_dir`` (its metadata.yaml and .mcap files, nothing else).
    Returns a summary: output, array, topics with their message counts.
    """
    own = reader is None
    r = LogReader(log_path) if own else reader
    try:
        arrays = [a for a in r.arrays() if not a.endswith(STATES_SUFFIX)]
        if array is None:
            if len(arrays) != 1:
                raise BadInput(f"{log_path}: {len(arrays)} arrays in the log, name one with --array "
                               f"({', '.join(arrays) or 'none'})")
            array = arrays[0]
        if array not in arrays:
            raise BadInput(f"{log_path}: no array {array!r} (arrays: {', '.join(arrays) or 'none'})")
        channels = r.array_channels(array)
        devs = device_axes(channels)
        if devices is not None:
            missing = [d for d in devices if d not in devs]
            if missing:
                raise BadInput(f"{log_path}: no device {missing[0]!r} in array {array!r} "
                               f"(devices: {', '.join(devs)})")
            devs = {d: devs[d] for d in devices}
        methods = fused_methods(r, array)
        if fused is not None:
            if fused not in methods:
                raise BadInput(f"{log_path}: no fused estimates by {fused!r} for array {array!r} "
                               f"(methods: {', '.join(sorted(methods)) or 'none'})")
        scale = _scale(r)
        bag = Ros2ImuBag(Path(out_dir), compression=compression, overwrite=overwrite)
        lays = {d: bag.add_topic(device_topic(array, d), d) for d in devs}
        avg = bag.add_topic(average_topic(array), f"{array}_average") if average else None
        fus = bag.add_topic(fused_imu_topic(array, fused), f"{array}_{fused}") if fused else None
        rows = 0
        fol = None
        if fus is not None:
            axes = methods[fused]
            a = len(axes)
            fol = follow(((b.t_ns, np.hstack([b.value, b.var])) for b in r.estimates(array, fused)), 2 * a)
        rows = 0
        sizes = {lay.size for lay in lays.values()}
        per_msg = max(lay.size for t in bag.topics.values() for lay in (t.layout,))
        per_batch = max(256, (batch_messages or BATCH_BYTES // per_msg) // max(1, len(bag.topics)))
        for block in join_blocks(r.blocks(array), per_batch):
            values = block.values
            if block.units == "z":
                if scale is None:
                    scale = scale_factor()
                values = values / scale
            if avg is None and fol is None and len(sizes) == 1 and \
                    bag.write_rows(list(lays.values()), block.t_ns, values, block.status, list(devs.values())):
                rows += block.n              # every device had every row: written interleaved
                continue
            rates = [device_rates(values, block.status, devs[d]) for d in lays]
            parts = []
            for d, rate in zip(lays, rates):
                lay = lays[d]
                keep = present_rows(rate)
                if keep.all():
                    parts.append((lay, block.t_ns, lay.records(block.t_ns, rate)))
                else:
                    parts.append((lay, block.t_ns[keep], lay.records(block.t_ns[keep], rate[keep])))
            if avg is not None:
                mean = _nanmean_devices(rates)
                keep = present_rows(mean)
                parts.append((avg, block.t_ns[keep], avg.records(block.t_ns[keep], mean[keep])))
            if fol is not None:
                ev = fol.rows_at(block.t_ns)
                rate, var = _xyz(ev[:, :a], axes), _xyz(ev[:, a:], axes)
                keep = present_rows(rate)
                parts.append((fus, block.t_ns[keep], fus.records(block.t_ns[keep], rate[keep], var[keep])))
            rows += block.n
            bag.write(parts)
        counts = bag.close()
    finally:
        if own:
            r.close()
    return {"output": str(out_dir), "array": array, "format": "ros2-imu", "rows": rows,
            "topics": counts, "messages": int(sum(counts.values()))}


#: Bytes of messages encoded together: sample blocks of a log are short, and
#: joining them keeps the numpy work per call large; one step is about one MCAP
#: chunk (hil.mcap.DEFAULT_CHUNK_BYTES), so the records are handed to the writer
#: as one piece (no join), compressed and checksummed while still in cache.
BATCH_BYTES = 2 << 20


def _nanmean_devices(rates: list[np.ndarray]) -> np.ndarray:
    stack = np.stack(rates)  # [devices, n, 3]
    ok = ~np.isnan(stack)
    cnt = ok.sum(axis=0)
    s = np.where(ok, stack, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)


def fused_methods(r, array: str) -> dict[str, tuple[str, ...]]:
    """Fusion methods with estimates of ``array`` in an open log -> their axes."""
    out = {}
    for c in r.channels.values():
        md = c.metadata
        if md.get("array") == array and md.get("method"):
            out[md["method"]] = tuple(md.get("axes", "z").split(","))
    return out


def _xyz(est: np.ndarray, axes) -> np.ndarray:
    out = np.full((est.shape[0], 3), np.nan)
    for j, a in enumerate(axes):
        if a in AXES:
            out[:, AXES.index(a)] = est[:, j]
    return out


def _scale(r) -> float | None:
    sim = dict(r.metadata()).get("simulation", {})
    return float(sim["scale_factor"]) if "scale_factor" in sim else None
