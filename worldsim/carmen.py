"""CARMEN laser logs (plain or gzip) as arrays, reference trajectories, and per-robot segments.

Message formats, as CARMEN's own writer (``logger/writelog.c``) prints them and its reader
(``logtools/readlog.c``) parses them; one message per line, every line ending in
``ipc_timestamp ipc_hostname logger_timestamp``:

- ``FLASER n r_1..r_n x y theta odom_x odom_y odom_theta`` (old front-laser format): ranges
  in m; ``x y theta`` the laser pose, ``odom_*`` the robot's odometry pose. FLASER carries no
  beam geometry: as in readlog.c's ``carmen_laser_guess_angle_increment``, the first beam
  points at -pi/2 (right), 180 or 360 readings are 1 or 0.5 degree apart (a 181/361-beam
  SICK scan whose last beam was dropped), any other n spreads over 180 degrees
  (increment pi / (n - 1)).
- ``ROBOTLASER1 laser_type start_angle fov angular_resolution maximum_range accuracy
  remission_mode n r_1..r_n m e_1..e_m laser_x laser_y laser_theta robot_x robot_y
  robot_theta tv rv forward_safety_dist side_safety_dist turn_axis``: beam i points at
  ``start_angle + i * angular_resolution``; remissions are read past and dropped.
- ``ODOM x y theta tv rv accel``; ``PARAM name value`` (kept as text).
- Skipped: ``#`` comments, blank lines and the other message types CARMEN defines
  (``SKIPPED_MESSAGES``). An unknown message type is a malformed line.

If a log holds both ROBOTLASER1 and FLASER lines, the scans are the ROBOTLASER1 ones (they
carry their geometry) and ``scan_message`` says so. All scans of a CARMEN log must share one
beam geometry (``CarmenLog`` itself keeps a geometry per scan, as a ROS bag gives it:
``worldsim.bag``).

Range convention: ``ranges`` are the values as logged. A reading at or above ``range_max``
means no return (SICK scanners log 81.83 or 81.91 then). ``range_max`` is the ROBOTLASER1
``maximum_range``; for FLASER the log's ``PARAM robot_front_laser_max`` when present, else
``CarmenParams.flaser_range_max_m`` (80 m, readlog.c's FLASER default). A replay publishing
``LaserScan`` (no-return beams read exactly ``range_max``) clips with ``np.minimum``.

Time (``time_source``):

- ``"ipc_timestamp"``: the scans' ipc timestamps (s; Unix time in raw logs), used when they
  are informative. A scan whose timestamp is not after its predecessor's is re-timed to just
  after it (``retimed_scans`` counts them: intel-corrected has 4 steps back of up to 0.9 s).
- ``"message_order"``: synthetic time, used when every timestamp is 0 (fr-campus), or more
  than ``max_retimed_fraction`` of the scans would need re-timing (csail-corrected prints
  ``1.13486e+09``: ten-second resolution). Time starts at 0 and advances by
  ``nominal_message_period_s`` per ODOM line, and by the same step between two scans with no
  ODOM line between them (so a log without ODOM lines plays at that nominal scan rate).
  The ODOM stream gets its times from the same clock. ``synthetic_time`` flags it.

Errors: a malformed or truncated line raises ``CarmenError("<source>:<line>: <problem>")``.
With ``on_error="skip"`` such lines are skipped instead, counted in ``skipped_lines``, and the
first ``max_reported_errors`` messages kept in ``errors``. Non-numeric fields, NaN or inf,
negative ranges, a reading count that disagrees with the fields present, or a scan geometry
that changes mid-log are all errors: a bad line never becomes a pose.

Frames: ``laser_poses`` and ``odom_poses`` [n, 3] (x m, y m, theta rad) are as logged: the
odometry frame in a raw log, the SLAM-corrected map frame in a corrected log. A reference
trajectory (``ReferenceTrajectory``) is in the corrected log's map frame ("world" below).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.messages import MAX_BEAMS
from protocol.params import Params, at_least, fraction, positive, require
from protocol.se2 import between, compose, inverse, wrap
from worldsim.sensors import OdometryParams, odometry_step

GZIP_MAGIC = b"\x1f\x8b"
SKIPPED_MESSAGES = frozenset(
    {
        "NEFF",
        "SYNC",
        "COMMENT",
        "TRUEPOS",
        "GLOBALPOS",
        "RLASER",
        "LASER3",
        "LASER4",
        "REMISSIONFLASER",
        "REMISSIONRLASER",
        "REMISSIONLASER3",
        "REMISSIONLASER4",
        "RAWLASER1",
        "RAWLASER2",
        "RAWLASER3",
        "RAWLASER4",
        "ROBOTLASER0",
        "ROBOTLASER2",
        "POSITIONLASER",
        "NMEAGGA",
        "NMEARMC",
        "SONAR",
        "BUMPER",
        "SCANMARK",
        "IMU",
        "ARM",
        "VECTORMOVE",
        "ROBOTVELOCITY",
        "FOLLOWTRAJECTORY",
        "BASEVELOCITY",
    }
)
TIME_SOURCES = ("ipc_timestamp", "message_order", "header_stamp")  # the last: a bag's (worldsim.bag)
SAME_POSE_TOLERANCE = 1e-6  # m and rad: laser and robot poses this close count as one pose


class CarmenError(ValueError):
    """A CARMEN log that cannot be read as it stands; the message is one line."""


class _LineError(Exception):
    """What is wrong with one line (the caller adds source and line number)."""


@dataclass(frozen=True)
class CarmenParams(Params):
    # FLASER max usable range when the log has no PARAM robot_front_laser_max
    flaser_range_max_m: float = positive(80.0)
    # synthetic time per ODOM line (0.175 s measured on csail-corrected against the raw log's
    # times, 0.184 s on intel-corrected)
    nominal_message_period_s: float = positive(0.18)
    # scans whose timestamps may be re-timed before the log's timestamps count as unusable
    max_retimed_fraction: float = fraction(0.01)
    retime_step_s: float = positive(1e-3)  # a re-timed scan lands this long after its predecessor
    max_reported_errors: int = at_least(5, 0)  # skipped-line messages kept in CarmenLog.errors


@dataclass(frozen=True)
class ReferenceTrajectory:
    """Reference (SLAM-corrected, near ground truth) poses of some scans of a log.

    ``t_s`` float64 [k] s, strictly increasing, on the log's clock; ``poses`` float64 [k, 3]
    T_world_laser (x m, y m, theta rad) in the corrected log's map frame; ``scan_index`` int
    [k]: the log scan each pose belongs to; ``unmatched``: corrected scans that found no scan
    of the log (``attach_reference``), 0 otherwise; ``source``: where the poses came from.
    """

    t_s: np.ndarray
    poses: np.ndarray
    scan_index: np.ndarray
    unmatched: int
    source: str

    def __post_init__(self):
        k = len(self.t_s)
        require(
            self.poses.shape == (k, 3) and self.scan_index.shape == (k,),
            f"reference arrays disagree: t {self.t_s.shape}, poses {self.poses.shape}, "
            f"scan_index {self.scan_index.shape}",
        )


@dataclass(frozen=True)
class CarmenLog:
    """The laser scans of one CARMEN log or ROS bag (or a segment of one), as numpy arrays.

    Per scan (n): ``t_s`` float64 [n] s, strictly increasing (see ``time_source``);
    ``ranges`` float32 [n, width] m as logged, scan i's first ``beam_count[i]`` columns (NaN
    past them; ``scan_ranges``); ``laser_poses`` / ``odom_poses`` float64 [n, 3]. Beam
    geometry, per scan (float64 [n]): beam b of scan i points at ``angle_min[i] + b *
    angle_increment[i]`` rad in the laser frame (x forward, counter-clockwise); readings >=
    ``range_max[i]`` m mean no return. A CARMEN log has one geometry for all its scans.
    ODOM stream (m): ``odom_t_s`` [m] s (ipc timestamps as logged, unless the time is
    synthetic), ``odom_stream`` [m, 3] poses, ``odom_twist`` [m, 2] (tv m/s, rv rad/s),
    ``odom_scan_index`` int [m]: the number of scans logged before each ODOM line.
    ``params``: the PARAM lines as (name, value) text pairs, in file order.
    ``odometry_synthetic``: the odometry was synthesized from a reference
    (``with_synthetic_odometry``), not logged. ``first_scan``: index of this log's first scan
    among the scans of its file (nonzero for a ``split_log`` segment).
    """

    source: str
    scan_message: str
    t_s: np.ndarray
    time_source: str
    retimed_scans: int
    ranges: np.ndarray
    beam_count: np.ndarray
    angle_min: np.ndarray
    angle_increment: np.ndarray
    range_max: np.ndarray
    laser_poses: np.ndarray
    odom_poses: np.ndarray
    odom_t_s: np.ndarray
    odom_stream: np.ndarray
    odom_twist: np.ndarray
    odom_scan_index: np.ndarray
    params: tuple[tuple[str, str], ...]
    skipped_lines: int
    errors: tuple[str, ...]
    odometry_synthetic: bool = False
    reference: ReferenceTrajectory | None = None
    first_scan: int = 0

    def __post_init__(self):
        n, m = len(self.t_s), len(self.odom_t_s)
        shapes_agree = (
            self.ranges.ndim == 2
            and len(self.ranges) == n
            and all(a.shape == (n,) for a in (self.beam_count, self.angle_min, self.angle_increment))
            and self.range_max.shape == (n,)
            and self.laser_poses.shape == (n, 3)
            and self.odom_poses.shape == (n, 3)
            and self.odom_stream.shape == (m, 3)
            and self.odom_twist.shape == (m, 2)
            and self.odom_scan_index.shape == (m,)
        )
        require(shapes_agree, f"{self.source}: CarmenLog arrays disagree in shape")
        require(
            self.time_source in TIME_SOURCES,
            f"{self.source}: time_source must be one of {TIME_SOURCES}, got {self.time_source!r}",
        )

    @property
    def n_scans(self) -> int:
        return len(self.t_s)

    @property
    def synthetic_time(self) -> bool:
        """True when ``t_s`` is derived from message order, not logged timestamps."""
        return self.time_source == "message_order"

    def beam_angles(self, i: int) -> np.ndarray:
        """Beam directions (rad, laser frame) float64 [beam_count[i]] of scan ``i``."""
        return self.angle_min[i] + self.angle_increment[i] * np.arange(self.beam_count[i])

    def scan_ranges(self, i: int) -> np.ndarray:
        """Ranges (m, as logged) float32 [beam_count[i]] of scan ``i``."""
        return self.ranges[i, : self.beam_count[i]]

    def fixed_geometry(self) -> tuple[np.ndarray, float]:
        """(beam angles rad [beams], range_max m) shared by every scan; raises ``CarmenError``
        if the geometry changes between scans (a bag's may)."""
        geometry = (self.beam_count, self.angle_min, self.angle_increment, self.range_max)
        if not all(np.all(a == a[0]) for a in geometry):
            raise CarmenError(f"{self.source}: the scans' beam geometry changes between scans")
        return self.beam_angles(0), float(self.range_max[0])

    def param(self, name: str) -> str | None:
        """The last value of PARAM ``name`` in the log, or None."""
        values = [value for key, value in self.params if key == name]
        return values[-1] if values else None


# ---------------------------------------------------------------- reading


def read_carmen(
    path: str | Path, *, on_error: str = "fail", params: CarmenParams = CarmenParams()
) -> CarmenLog:
    """Read a CARMEN log file, gzip-compressed or not (told apart by the gzip magic bytes)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            compressed = f.read(2) == GZIP_MAGIC
    except OSError as exc:
        raise CarmenError(f"{path}: cannot open: {exc.strerror or exc}") from None
    opener = gzip.open if compressed else open
    with opener(path, "rb") as f:
        return parse_carmen(f, source=str(path), on_error=on_error, params=params)


def parse_carmen(
    lines: Iterable[bytes | str],
    *,
    source: str,
    on_error: str = "fail",
    params: CarmenParams = CarmenParams(),
) -> CarmenLog:
    """Parse CARMEN log lines (bytes or str) into a ``CarmenLog``; ``source`` names them in errors."""
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error must be 'fail' or 'skip', got {on_error!r}")
    parser = _Parser()
    skipped, errors = 0, []

    def bad(number: int, problem: str) -> None:
        nonlocal skipped
        message = f"{source}:{number}: {problem}"
        if on_error == "fail":
            raise CarmenError(message)
        skipped += 1
        if len(errors) < params.max_reported_errors:
            errors.append(message)

    number = 0
    iterator = iter(lines)
    while True:
        try:
            raw = next(iterator)
        except StopIteration:
            break
        except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
            bad(number + 1, f"compressed stream truncated or corrupt ({exc})")
            break
        number += 1
        try:
            parser.feed(raw.decode("ascii") if isinstance(raw, bytes) else raw)
        except UnicodeDecodeError:
            bad(number, "line is not ASCII text")
        except _LineError as exc:
            bad(number, str(exc))
    return parser.finish(source, skipped, tuple(errors), params)


def _floats(words: list[str], what: str) -> list[float]:
    try:
        values = [float(w) for w in words]
    except ValueError:
        bad = next(w for w in words if not _is_float(w))
        raise _LineError(f"non-numeric {what}: {bad!r}") from None
    if not all(map(math.isfinite, values)):
        bad = next(w for w, v in zip(words, values, strict=True) if not math.isfinite(v))
        raise _LineError(f"{what} not finite: {bad!r}")
    return values


def _is_float(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _count(word: str, what: str, lowest: int) -> int:
    try:
        count = int(word)
    except ValueError:
        raise _LineError(f"{what} must be an integer, got {word!r}") from None
    if not lowest <= count <= MAX_BEAMS:
        raise _LineError(f"{what} {count} outside {lowest}..{MAX_BEAMS}")
    return count


def _flaser_geometry(n: int) -> tuple[float, float]:
    """(angle_min, angle_increment) rad for an n-reading FLASER, as CARMEN's readlog.c guesses it."""
    if n in (180, 360):
        return -math.pi / 2, math.pi / n
    return -math.pi / 2, math.pi / max(n - 1, 1)


@dataclass
class _Scans:
    """Accumulated scans of one message type; ``geometry`` fixed by the first one."""

    geometry: tuple | None = None
    t: list = dataclasses.field(default_factory=list)
    ranges: list = dataclasses.field(default_factory=list)
    laser: list = dataclasses.field(default_factory=list)
    odom: list = dataclasses.field(default_factory=list)

    def add(self, kind: str, geometry: tuple, ranges: list[float], tail: list[float]) -> None:
        if min(ranges) < 0.0:
            raise _LineError(f"negative range {min(ranges)}")
        if self.geometry is None:
            self.geometry = geometry
        elif geometry != self.geometry:
            raise _LineError(
                f"{kind} geometry (beams, angle_min, increment, range_max) {geometry} "
                f"differs from this log's first {kind} {self.geometry}"
            )
        self.ranges.append(ranges)
        self.laser.append(tail[0:3])
        self.odom.append(tail[3:6])
        self.t.append(tail[6])


class _Parser:
    def __init__(self):
        self.flaser, self.robotlaser = _Scans(), _Scans()
        self.odom: list[tuple] = []
        self.odom_after_flaser: list[int] = []
        self.odom_after_robotlaser: list[int] = []
        self.params: list[tuple[str, str]] = []

    def feed(self, line: str) -> None:
        words = line.split()
        if not words or words[0].startswith("#"):
            return
        kind = words[0]
        if kind == "FLASER":
            self._flaser(words)
        elif kind == "ROBOTLASER1":
            self._robotlaser(words)
        elif kind == "ODOM":
            if len(words) != 10:
                raise _LineError(f"ODOM needs 10 fields, got {len(words)}")
            x, y, theta, tv, rv, _, ipc_t = _floats(words[1:8], "ODOM field")
            self.odom.append((x, y, theta, tv, rv, ipc_t))
            self.odom_after_flaser.append(len(self.flaser.t))
            self.odom_after_robotlaser.append(len(self.robotlaser.t))
        elif kind == "PARAM":
            if len(words) < 3:
                raise _LineError(f"PARAM needs a name and a value, got {len(words)} fields")
            self.params.append((words[1], words[2]))
        elif kind not in SKIPPED_MESSAGES:
            raise _LineError(f"unknown message type {kind!r}")

    def _flaser(self, words: list[str]) -> None:
        if len(words) < 2:
            raise _LineError("FLASER without a reading count")
        n = _count(words[1], "FLASER reading count", 1)
        if len(words) != n + 11:
            raise _LineError(
                f"FLASER with {n} readings needs {n + 11} fields, got {len(words)}"
                + (" (truncated?)" if len(words) < n + 11 else "")
            )
        ranges = _floats(words[2 : 2 + n], "range")
        tail = _floats(words[2 + n : 2 + n + 7], "pose or timestamp")
        _floats(words[n + 10 : n + 11], "logger timestamp")
        self.flaser.add("FLASER", (n, *_flaser_geometry(n), None), ranges, tail)

    def _robotlaser(self, words: list[str]) -> None:
        if len(words) < 10:
            raise _LineError(f"ROBOTLASER1 needs at least 10 fields, got {len(words)} (truncated?)")
        config = _floats(
            words[1:8], "laser config"
        )  # type start_angle fov resolution max_range accuracy remission_mode
        n = _count(words[8], "ROBOTLASER1 reading count", 1)
        if len(words) < n + 10:
            raise _LineError(f"ROBOTLASER1 with {n} readings is cut short: {len(words)} fields (truncated?)")
        m = _count(words[9 + n], "ROBOTLASER1 remission count", 0)
        if len(words) != n + m + 24:
            raise _LineError(
                f"ROBOTLASER1 with {n} readings and {m} remissions needs {n + m + 24} fields, "
                f"got {len(words)}" + (" (truncated?)" if len(words) < n + m + 24 else "")
            )
        start, resolution, max_range = config[1], config[3], config[4]
        if not (
            resolution != 0.0 and max_range > 0.0 and abs(resolution) * max(n - 1, 0) <= 2 * math.pi + 1e-6
        ):
            raise _LineError(
                f"bad ROBOTLASER1 geometry: resolution {resolution}, max range {max_range}, {n} readings"
            )
        ranges = _floats(words[9 : 9 + n], "range")
        _floats(words[10 + n : 10 + n + m], "remission")
        tail = _floats(
            words[10 + n + m : 10 + n + m + 6] + words[10 + n + m + 11 : 10 + n + m + 12], "pose or timestamp"
        )
        _floats(words[10 + n + m + 6 : 10 + n + m + 11] + words[-1:], "velocity or logger timestamp")
        self.robotlaser.add("ROBOTLASER1", (n, start, resolution, max_range), ranges, tail)

    def finish(self, source: str, skipped: int, errors: tuple[str, ...], params: CarmenParams) -> CarmenLog:
        use_robotlaser = bool(self.robotlaser.t)
        scans = self.robotlaser if use_robotlaser else self.flaser
        if not scans.t:
            raise CarmenError(f"{source}: no laser scans (FLASER or ROBOTLASER1 lines)")
        n, angle_min, angle_increment, range_max = scans.geometry
        if not use_robotlaser:
            range_max = params.flaser_range_max_m
            for key, value in self.params:
                if key == "robot_front_laser_max" and _is_float(value) and 0.0 < float(value) < math.inf:
                    range_max = float(value)
        odom = np.array(self.odom, np.float64).reshape(-1, 6)
        odom_scan_index = np.array(
            self.odom_after_robotlaser if use_robotlaser else self.odom_after_flaser, np.int64
        )
        scan_odom_before = np.searchsorted(odom_scan_index, np.arange(len(scans.t)), side="right")
        t_s, time_source, retimed, odom_t = _scan_times(
            np.array(scans.t, np.float64), scan_odom_before, odom_scan_index, odom[:, 5], params
        )
        return CarmenLog(
            source=source,
            scan_message="ROBOTLASER1" if use_robotlaser else "FLASER",
            t_s=t_s,
            time_source=time_source,
            retimed_scans=retimed,
            ranges=np.array(scans.ranges, np.float32).reshape(len(scans.t), n),
            beam_count=np.full(len(scans.t), n, np.int64),
            angle_min=np.full(len(scans.t), float(angle_min)),
            angle_increment=np.full(len(scans.t), float(angle_increment)),
            range_max=np.full(len(scans.t), float(range_max)),
            laser_poses=np.array(scans.laser, np.float64),
            odom_poses=np.array(scans.odom, np.float64),
            odom_t_s=odom_t,
            odom_stream=odom[:, 0:3].copy(),
            odom_twist=odom[:, 3:5].copy(),
            odom_scan_index=odom_scan_index,
            params=tuple(self.params),
            skipped_lines=skipped,
            errors=errors,
        )


def _scan_times(
    ipc_t: np.ndarray,
    scan_odom_before: np.ndarray,
    odom_scan_index: np.ndarray,
    odom_ipc_t: np.ndarray,
    params: CarmenParams,
):
    """(scan times [n], time_source, retimed count, ODOM times [m]) for n >= 1 scans; see the
    module docstring. ``scan_odom_before`` [n]: ODOM lines logged before each scan."""
    n = len(ipc_t)
    if np.any(ipc_t != 0.0):
        t = ipc_t.copy()
        steps_back = np.nonzero(np.diff(t) <= 0.0)[0]
        if len(steps_back):
            for i in range(int(steps_back[0]) + 1, n):
                t[i] = max(t[i], t[i - 1] + params.retime_step_s)
        retimed = int(np.count_nonzero(t != ipc_t))
        if retimed <= params.max_retimed_fraction * n:
            return t, "ipc_timestamp", retimed, odom_ipc_t.copy()
    # Message-order clock: one tick per ODOM line, plus one between scans with no ODOM line between.
    virtual = np.concatenate([[0], np.cumsum(np.diff(scan_odom_before) == 0)])
    t = params.nominal_message_period_s * (scan_odom_before + virtual)
    odom_virtual = virtual[np.clip(odom_scan_index - 1, 0, n - 1)]
    odom_t = params.nominal_message_period_s * (np.arange(len(odom_scan_index)) + odom_virtual)
    return t.astype(np.float64), "message_order", 0, odom_t.astype(np.float64)


# ---------------------------------------------------------------- reference trajectories


def reference_from_corrected(corrected: CarmenLog) -> ReferenceTrajectory:
    """The reference trajectory of a SLAM-corrected log: its laser poses at its scan times."""
    return ReferenceTrajectory(
        t_s=corrected.t_s.copy(),
        poses=corrected.laser_poses.copy(),
        scan_index=np.arange(corrected.n_scans),
        unmatched=0,
        source=f"{corrected.source} (corrected poses)",
    )


def attach_reference(raw: CarmenLog, corrected: CarmenLog) -> CarmenLog:
    """``raw`` with a reference trajectory from ``corrected`` (e.g. mit-csail.clf +
    csail-corrected.log.gz): each corrected scan is matched to the raw scan with the identical
    range array (the first such raw scan after the previous match), and its corrected pose
    becomes the reference at that raw scan's timestamp. Corrected scans without a match are
    counted in ``reference.unmatched``."""
    if raw.ranges.shape[1] != corrected.ranges.shape[1]:
        raise CarmenError(
            f"{corrected.source}: {corrected.ranges.shape[1]} beams per scan, "
            f"but {raw.source} has {raw.ranges.shape[1]}"
        )
    by_ranges: dict[bytes, list[int]] = {}
    for i, row in enumerate(raw.ranges):
        by_ranges.setdefault(row.tobytes(), []).append(i)
    raw_index, corrected_index = [], []
    previous = -1
    for j, row in enumerate(corrected.ranges):
        later = [i for i in by_ranges.get(row.tobytes(), ()) if i > previous]
        if later:
            previous = later[0]
            raw_index.append(previous)
            corrected_index.append(j)
    raw_index = np.array(raw_index, np.int64)
    reference = ReferenceTrajectory(
        t_s=raw.t_s[raw_index],
        poses=corrected.laser_poses[np.array(corrected_index, np.int64)].reshape(-1, 3),
        scan_index=raw_index,
        unmatched=corrected.n_scans - len(raw_index),
        source=f"{corrected.source} (corrected poses) matched to {raw.source}",
    )
    return dataclasses.replace(raw, reference=reference)


def from_corrected(corrected: CarmenLog, odometry: OdometryParams, rng: np.random.Generator) -> CarmenLog:
    """A corrected log made replayable: its poses become the reference and the odometry is
    synthesized from the reference increments (``with_synthetic_odometry``)."""
    return with_synthetic_odometry(
        dataclasses.replace(corrected, reference=reference_from_corrected(corrected)), odometry, rng
    )


def with_synthetic_odometry(log: CarmenLog, odometry: OdometryParams, rng: np.random.Generator) -> CarmenLog:
    """Replace the odometry of ``log`` by noisy odometry integrated from its reference.

    The reference must give a pose for every scan, with the laser at the robot's centre. Each
    increment between consecutive reference poses goes through the simulator's odometry model
    (``worldsim.sensors.odometry_step``: Thrun's (rot1, trans, rot2) noise, the draws from
    ``rng``); the odometry frame is the first scan's pose (odometry starts at the origin).
    Laser poses become the odometry poses, the ODOM stream becomes one reading per scan
    (twist as measured), and ``odometry_synthetic`` is set. Note that ``OdometryParams`` is
    tuned per 0.1 s simulator tick and is applied here per scan increment.
    """
    ref = log.reference
    if ref is None or not np.array_equal(ref.scan_index, np.arange(log.n_scans)):
        raise CarmenError(f"{log.source}: synthetic odometry needs a reference pose for every scan")
    offset = between(log.odom_poses, log.laser_poses)
    if np.any(np.abs(offset) > SAME_POSE_TOLERANCE):
        raise CarmenError(
            f"{log.source}: laser and robot poses differ (laser offset "
            f"{np.abs(offset).max():.3g}); a synthetic odometry of the laser would be wrong"
        )
    n = log.n_scans
    # One vectorized draw: each row is a noisy increment from the origin (the motion model is
    # frame-invariant), chained below; the rng stream equals n - 1 single-row calls.
    steps, twist_times_dt = odometry_step(
        np.zeros((n - 1, 3)), ref.poses[:-1], ref.poses[1:], 1.0, odometry, rng
    )
    heading = np.concatenate([[0.0], np.cumsum(steps[:, 2])])
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    xy = np.vstack(
        [
            np.zeros((1, 2)),
            np.cumsum(
                np.stack([c * steps[:, 0] - s * steps[:, 1], s * steps[:, 0] + c * steps[:, 1]], axis=1),
                axis=0,
            ),
        ]
    )
    odom = np.column_stack([xy, wrap(heading)])
    twist = np.vstack([np.zeros((1, 2)), twist_times_dt / np.diff(log.t_s)[:, None]])
    return dataclasses.replace(
        log,
        laser_poses=odom.copy(),
        odom_poses=odom,
        odom_t_s=log.t_s.copy(),
        odom_stream=odom.copy(),
        odom_twist=twist,
        odom_scan_index=np.arange(n),
        odometry_synthetic=True,
    )


# ---------------------------------------------------------------- segments


def split_log(log: CarmenLog, k: int) -> list[CarmenLog]:
    """Cut ``log`` into ``k`` contiguous segments of scans (sizes differ by at most one), one per robot.

    Each segment's odometry (laser and odometry poses, ODOM stream) is re-based onto its own
    frame: the odometry pose of its first scan becomes the origin, so no segment knows where
    the others started. Times stay on the log's clock (a replay that starts all segments
    together offsets each by its first ``t_s``). The reference stays in the world frame,
    restricted to the segment's scans; ``first_scan`` records where the segment starts.
    The ODOM lines kept are those logged between the segment's first and last scans.
    """
    if not 1 <= k <= log.n_scans:
        raise ValueError(f"cannot cut {log.n_scans} scans into {k} segments")
    segments = []
    for part in np.array_split(np.arange(log.n_scans), k):
        a, b = int(part[0]), int(part[-1]) + 1
        T_segment_odom = inverse(log.odom_poses[a])
        odom_keep = (log.odom_scan_index > a) & (log.odom_scan_index < b)
        reference = None
        if log.reference is not None:
            keep = (log.reference.scan_index >= a) & (log.reference.scan_index < b)
            reference = dataclasses.replace(
                log.reference,
                t_s=log.reference.t_s[keep],
                poses=log.reference.poses[keep],
                scan_index=log.reference.scan_index[keep] - a,
            )
        segments.append(
            dataclasses.replace(
                log,
                t_s=log.t_s[a:b],
                ranges=log.ranges[a:b],
                beam_count=log.beam_count[a:b],
                angle_min=log.angle_min[a:b],
                angle_increment=log.angle_increment[a:b],
                range_max=log.range_max[a:b],
                laser_poses=compose(T_segment_odom, log.laser_poses[a:b]),
                odom_poses=compose(T_segment_odom, log.odom_poses[a:b]),
                odom_t_s=log.odom_t_s[odom_keep],
                odom_stream=compose(T_segment_odom, log.odom_stream[odom_keep]).reshape(-1, 3),
                odom_twist=log.odom_twist[odom_keep],
                odom_scan_index=log.odom_scan_index[odom_keep] - a,
                reference=reference,
                first_scan=log.first_scan + a,
            )
        )
    return segments


def T_world_odom(log: CarmenLog) -> np.ndarray:
    """The pose (x, y, theta) of the log's odometry frame in its reference (world) frame,
    T_world_odom = T_world_laser * T_odom_laser^-1 at the first scan with a reference pose.
    Exact when the odometry has not drifted by that scan (for a segment with synthetic
    odometry: its first scan); the truth for scoring a merge of two segments' maps."""
    if log.reference is None or len(log.reference.t_s) == 0:
        raise CarmenError(f"{log.source}: no reference pose to place the odometry frame")
    i = int(log.reference.scan_index[0])
    return compose(log.reference.poses[0], inverse(log.laser_poses[i]))
