"""
Motion-capture poses of the robot's rigid body, from a bag or from an OptiTrack Motive CSV.

The robot's pose arrives in ROS as ``geometry_msgs/msg/PoseStamped`` (how vrpn_mocap and
mocap4r2 publish a rigid body; ``msg_docs/robot_pose.md``). :func:`from_columns` turns the
bag's table of that topic (:func:`periwave_ros.core.bag.to_arrays`) into a :class:`PoseTrack`;
:func:`read_motive_csv` reads a Motive CSV export of a rigid body for labs that record motion
capture outside ROS. Tracks are in the ROS convention (REP 103): metres, z up, quaternions
(x, y, z, w). Nothing here imports rclpy.
"""

import csv
from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np


class MocapError(ValueError):
    """A pose stream or file that cannot be read; the message names the file and the reason."""


@dataclass(frozen=True)
class PoseTrack:
    """
    Poses over time: ``t`` [s] (N,), ``position`` [m] (N, 3), ``orientation`` (N, 4) xyzw.

    ``invalid_t``: times of the samples left out because a value was not a number (NaN, inf,
    a zero quaternion), so the pose check can count them.
    """

    t: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    source: str = ''
    invalid_t: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.t)

    def window(self, start: float, end: float) -> 'PoseTrack':
        """Return the samples with ``start <= t <= end``."""
        keep = (self.t >= start) & (self.t <= end)
        return PoseTrack(self.t[keep], self.position[keep], self.orientation[keep], self.source,
                         self.invalid_t[(self.invalid_t >= start) & (self.invalid_t <= end)])

    def position_at(self, time: float, max_gap: float) -> Optional[np.ndarray]:
        """
        Return the position at ``time``, linearly interpolated, or None if not covered.

        Covered means a sample within ``max_gap`` seconds on each side (or one that close at
        ``time`` itself), so a boundary in a tracking dropout is not guessed.
        """
        t = self.t
        if len(t) == 0:
            return None
        right = int(np.searchsorted(t, time, side='left'))
        if right < len(t) and abs(t[right] - time) <= 1e-9:
            return self.position[right].copy()
        left = right - 1
        if left < 0 or right >= len(t):
            nearest = 0 if left < 0 else len(t) - 1
            if abs(t[nearest] - time) <= min(max_gap, 1e-3):
                return self.position[nearest].copy()
            return None
        if time - t[left] > max_gap or t[right] - time > max_gap:
            return None
        share = (time - t[left]) / (t[right] - t[left])
        return self.position[left] + share * (self.position[right] - self.position[left])

    def orientation_near(self, time: float) -> np.ndarray:
        """Return the orientation of the sample nearest to ``time``."""
        index = int(np.argmin(np.abs(self.t - time)))
        return self.orientation[index]


def heading(quaternion, forward=(1.0, 0.0, 0.0)) -> np.ndarray:
    """
    Return the horizontal unit vector the body's ``forward`` axis points along (z up).

    Raises MocapError if that axis points straight up or down (no heading).
    """
    x, y, z, w = (float(v) for v in quaternion)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if norm == 0.0:
        raise MocapError('orientation is the zero quaternion')
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    axis = rotation @ np.asarray(forward, dtype=float)
    horizontal = np.array([axis[0], axis[1], 0.0])
    length = float(np.linalg.norm(horizontal))
    if length < 1e-6:
        raise MocapError('the body axis points straight up or down: no heading')
    return horizontal / length


def yaw_quaternion(yaw: float) -> np.ndarray:
    """Return the quaternion (x, y, z, w) of a rotation by ``yaw`` [rad] about z."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


_POSE_COLUMNS = ('pose.position.x', 'pose.position.y', 'pose.position.z',
                 'pose.orientation.x', 'pose.orientation.y', 'pose.orientation.z',
                 'pose.orientation.w')


def from_columns(table: Dict[str, np.ndarray], *, clock: str = 'stamp',
                 source: str = '') -> PoseTrack:
    """
    Build a track from a PoseStamped topic table of :func:`periwave_ros.core.bag.to_arrays`.

    ``clock``: 'stamp' (the message header stamp) or 'log' (when the recorder received it).
    """
    missing = [c for c in _POSE_COLUMNS if c not in table]
    if missing:
        raise MocapError(f'{source}: not a geometry_msgs/msg/PoseStamped table '
                         f'(no {missing[0]})')
    t = table['t'] if clock == 'stamp' else table['log_time'].astype(np.float64) / 1e9
    position = np.column_stack([table[c] for c in _POSE_COLUMNS[:3]]).astype(np.float64)
    orientation = np.column_stack([table[c] for c in _POSE_COLUMNS[3:]]).astype(np.float64)
    return _sorted(PoseTrack(np.asarray(t, dtype=np.float64), position, orientation, source))


def _sorted(track: PoseTrack) -> PoseTrack:
    """Return the track in time order without the samples that are not a number (noted)."""
    has_time = np.isfinite(track.t)
    finite = (np.all(np.isfinite(track.position), axis=1)
              & np.all(np.isfinite(track.orientation), axis=1) & has_time)
    finite &= np.linalg.norm(np.nan_to_num(track.orientation), axis=1) > 1e-9
    order = np.argsort(track.t[finite], kind='stable')
    invalid = np.sort(np.concatenate([track.invalid_t, track.t[~finite & has_time]]))
    return PoseTrack(track.t[finite][order], track.position[finite][order],
                     track.orientation[finite][order], track.source, invalid)


# -- OptiTrack Motive CSV ------------------------------------------------------------------

_UNITS = {'meters': 1.0, 'centimeters': 0.01, 'millimeters': 0.001}


def read_motive_csv(path, *, rigid_body: Optional[str] = None, time_offset_s: float = 0.0,
                    up_axis: str = 'y') -> PoseTrack:
    """
    Read one rigid body of a Motive CSV export (rotation type quaternion) into a track.

    ``time_offset_s`` is the time, on the bag's clock [s since the epoch], of the take's
    ``Time (Seconds)`` = 0: every sample gets ``t = time + time_offset_s``. ``up_axis`` is the
    take's up axis ('y', Motive's default, or 'z'); a y-up take is turned into z up
    (x, y, z) -> (x, -z, y), a proper rotation, so headings keep their sense. Frames where the
    body was not tracked (empty cells) are left out. Lengths are converted to metres from the
    header's ``Length Units``. Raises MocapError naming the file and what is wrong.
    """
    path = Path(path)
    with open(path, newline='', encoding='utf-8-sig') as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise MocapError(f'{path}: empty file')
    info = {rows[0][i].strip(): rows[0][i + 1].strip() for i in range(0, len(rows[0]) - 1, 2)}
    if info.get('Rotation Type', 'Quaternion').lower() != 'quaternion':
        raise MocapError(f'{path}: Rotation Type is {info["Rotation Type"]!r}; export with '
                         'Rotation Type = Quaternion')
    scale = _UNITS.get(info.get('Length Units', 'Meters').lower())
    if scale is None:
        raise MocapError(f'{path}: unknown Length Units {info["Length Units"]!r}')
    header_row = next((i for i, row in enumerate(rows) if row and row[0].strip() == 'Frame'),
                      None)
    if header_row is None:
        raise MocapError(f'{path}: no "Frame, Time (Seconds), ..." header row')
    labels = {}
    for row in rows[1:header_row]:
        if len(row) > 1 and row[1].strip() in ('Type', 'Name', 'ID'):
            labels[row[1].strip()] = row
    category = next((row for row in rows[1:header_row]
                     if any(c.strip() in ('Rotation', 'Position') for c in row)), None)
    if 'Type' not in labels or 'Name' not in labels or category is None:
        raise MocapError(f'{path}: the Type, Name and Rotation/Position header rows are missing')
    columns, body = _motive_columns(path, rows, header_row, labels, category, rigid_body)
    times, positions, quaternions = _motive_samples(rows[header_row + 1:], columns,
                                                    time_offset_s, scale)
    if not times:
        raise MocapError(f'{path}: no tracked frame of {body!r}')
    position = np.array(positions)
    quaternion = np.array(quaternions)
    if up_axis == 'y':
        position = np.column_stack([position[:, 0], -position[:, 2], position[:, 1]])
        quaternion = np.column_stack([quaternion[:, 0], -quaternion[:, 2], quaternion[:, 1],
                                      quaternion[:, 3]])
    elif up_axis != 'z':
        raise MocapError(f'up_axis = {up_axis!r}: must be y or z')
    return _sorted(PoseTrack(np.array(times), position, quaternion, str(path)))


_MOTIVE_NEEDED = ('Rotation.X', 'Rotation.Y', 'Rotation.Z', 'Rotation.W',
                  'Position.X', 'Position.Y', 'Position.Z')


def _motive_columns(path: Path, rows, header_row: int, labels, category,
                    rigid_body: Optional[str]) -> Tuple[Dict[str, int], str]:
    """Return the column of each value of the rigid body (the first one if None), and its name."""
    axes = rows[header_row]
    columns: Dict[str, int] = {}
    bodies: List[str] = []
    for col in range(2, len(axes)):
        if _cell(labels['Type'], col) != 'Rigid Body':
            continue
        name = _cell(labels['Name'], col)
        if name not in bodies:
            bodies.append(name)
        if name != (rigid_body if rigid_body is not None else bodies[0]):
            continue
        columns.setdefault(f'{_cell(category, col)}.{axes[col].strip()}', col)
    if not bodies:
        raise MocapError(f'{path}: no rigid body columns (export with Rigid Bodies on)')
    if rigid_body is not None and rigid_body not in bodies:
        raise MocapError(f'{path}: no rigid body {rigid_body!r} (found: {", ".join(bodies)})')
    body = rigid_body or bodies[0]
    absent = [k for k in _MOTIVE_NEEDED if k not in columns]
    if absent:
        raise MocapError(f'{path}: rigid body {body!r} has no {absent[0]} column')
    return columns, body


def _motive_samples(rows, columns: Dict[str, int], time_offset_s: float, scale: float):
    """Return times, positions [m] and quaternions (xyzw) of the frames with the body tracked."""
    times: List[float] = []
    positions: List[List[float]] = []
    quaternions: List[List[float]] = []
    for row in rows:
        if len(row) < 2 or not row[1].strip():
            continue
        try:
            values = [float(row[columns[k]]) for k in _MOTIVE_NEEDED]
            time = float(row[1])
        except (ValueError, IndexError):
            continue  # not tracked in this frame
        times.append(time + time_offset_s)
        quaternions.append(values[:4])
        positions.append([v * scale for v in values[4:]])
    return times, positions, quaternions


def _cell(row: List[str], col: int) -> str:
    return row[col].strip() if col < len(row) else ''


def write_motive_csv(path, track: PoseTrack, *, rigid_body: str = 'robot',
                     up_axis: str = 'y', time_offset_s: float = 0.0) -> None:
    """Write a track as a Motive-style CSV (for tests and for exchanging data)."""
    position = track.position
    quaternion = track.orientation
    if up_axis == 'y':  # inverse of the reader's (x, y, z) -> (x, -z, y)
        position = np.column_stack([position[:, 0], position[:, 2], -position[:, 1]])
        quaternion = np.column_stack([quaternion[:, 0], quaternion[:, 2], -quaternion[:, 1],
                                      quaternion[:, 3]])
    with open(path, 'w', newline='', encoding='utf-8') as handle:
        out = csv.writer(handle)
        out.writerow(['Format Version', '1.23', 'Take Name', 'synthetic', 'Rotation Type',
                      'Quaternion', 'Length Units', 'Meters', 'Coordinate Space', 'Global'])
        out.writerow([])
        out.writerow(['', 'Type'] + ['Rigid Body'] * 7)
        out.writerow(['', 'Name'] + [rigid_body] * 7)
        out.writerow(['', 'ID'] + ['1'] * 7)
        out.writerow(['', ''] + ['Rotation'] * 4 + ['Position'] * 3)
        out.writerow(['Frame', 'Time (Seconds)', 'X', 'Y', 'Z', 'W', 'X', 'Y', 'Z'])
        for frame, time in enumerate(track.t):
            out.writerow([frame, f'{time - time_offset_s:.6f}']
                         + [f'{v:.9g}' for v in quaternion[frame]]
                         + [f'{v:.9g}' for v in position[frame]])
