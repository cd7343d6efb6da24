"""Wheel-speed logs of a data logger (CSV) as the samples a WheelSpeed stream carries.

Two layouts, told apart by the header row (column names are case-sensitive, order free, other
columns ignored):

**Speed samples**, one row per sample instant::

    time_s,front_speed_radps,rear_speed_radps,front_valid,rear_valid,valve_command
    0.000,19.74,19.74,1,1,APPLY

``time_s`` (s, >= 0, strictly increasing) and one front speed column are required: the front
speed as ``front_speed_radps`` (wheel angular speed), ``front_speed_mps`` or ``front_speed_kmh``
(circumferential speed, divided by the wheel radius); ``rear_speed_*`` likewise, optional.
``front_valid``/``rear_valid`` (1/0, true/false; default 1; an empty speed cell is an invalid
sample) and ``valve_command`` (APPLY, HOLD, RELEASE or 0, 1, 2: what the logger saw the modulator
commanded) are optional.

**Tooth edges**, one row per tone-wheel edge::

    wheel,edge_time_s
    front,0.001234
    rear,0.001251

``wheel`` is ``front`` or ``rear``, ``edge_time_s`` the edge's time (s). The samples are then
formed at ``sample_rate_hz`` from the first edge to the first instant after the last one, as a
tone-wheel sensor driver forms them (``ebike_abs_plant.wheel_speed_sensor``'s tone_wheel mode):
speed = tooth pitch
(2 pi / teeth) over the time between the last two edges, bounded by pitch / (time since the last
edge) while no edge comes, so it falls toward zero as a wheel locks; invalid before a wheel's
second edge; the raw fields (``edge_count``, ``last_tooth_period_s``,
``time_since_last_edge_s``, ``teeth_per_revolution``) filled in.

Every error is a :class:`LoggerCsvError` naming the file, the row or column and the value.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.commands import COMMAND_NAMES
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE

WHEELS = ('front', 'rear')
SPEED_UNITS = {'radps': None, 'mps': 1.0, 'kmh': 1.0 / 3.6}  # to m/s (then / radius)
TRUE_TEXTS = ('1', 'true', 'yes')
FALSE_TEXTS = ('0', 'false', 'no')


class LoggerCsvError(ValueError):
    """The CSV cannot be read as a wheel-speed log; the message says where and why."""


@dataclass(frozen=True)
class LoggedRide:
    """The samples of a logged ride, at common instants.

    Attributes
    ----------
    time_s : np.ndarray
        Shape (M,): sample instants, strictly increasing, s.
    front : np.ndarray
        Shape (M,) of WHEEL_SAMPLE_DTYPE.
    rear : np.ndarray or None
        Shape (M,) of WHEEL_SAMPLE_DTYPE, None when the log has no rear wheel.
    valve_command : np.ndarray or None
        Shape (M,), int64: the logged command per sample; None when not logged.
    layout : str
        'speed samples' or 'tooth edges'.
    """

    time_s: np.ndarray
    front: np.ndarray
    rear: np.ndarray | None
    valve_command: np.ndarray | None
    layout: str


def _rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    try:
        with path.open(newline='') as stream:
            reader = csv.DictReader(stream)
            rows = list(reader)
            header = [name.strip() for name in reader.fieldnames or []]
    except OSError as err:
        raise LoggerCsvError(f'{path}: cannot read: {err.strerror or err}') from None
    except (csv.Error, UnicodeDecodeError) as err:
        raise LoggerCsvError(f'{path}: not a CSV file: {err}') from None
    rows = [{(k or '').strip(): (v or '').strip() for k, v in row.items()} for row in rows]
    if not rows:
        raise LoggerCsvError(f'{path}: no data rows')
    return header, rows


def _number(path: Path, row: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise LoggerCsvError(f'{path}: row {row}, {column}: {text!r} is not a number') from None
    if not math.isfinite(value):
        raise LoggerCsvError(f'{path}: row {row}, {column}: {text!r} is not finite')
    return value


def _flag(path: Path, row: int, column: str, text: str) -> bool:
    if text.lower() in TRUE_TEXTS:
        return True
    if text.lower() in FALSE_TEXTS:
        return False
    raise LoggerCsvError(f'{path}: row {row}, {column}: {text!r} is not 1/0 or true/false')


def _command(path: Path, row: int, text: str) -> int:
    if text.upper() in COMMAND_NAMES:
        return COMMAND_NAMES.index(text.upper())
    if text in ('0', '1', '2'):
        return int(text)
    raise LoggerCsvError(
        f'{path}: row {row}, valve_command: {text!r} is not one of {", ".join(COMMAND_NAMES)}'
    )


def _check_times(path: Path, time_s: np.ndarray, what: str) -> None:
    if time_s.size and time_s[0] < 0.0:
        raise LoggerCsvError(f'{path}: {what} {time_s[0]!r} is negative (stamps start at 0)')
    backwards = np.flatnonzero(np.diff(time_s) <= 0.0)
    if backwards.size:
        k = int(backwards[0]) + 1
        raise LoggerCsvError(
            f'{path}: {what} not strictly increasing at {time_s[k]!r} (after {time_s[k - 1]!r})'
        )


def read_logger_csv(
    path: str | Path,
    *,
    wheel_radius_m: float,
    teeth_per_revolution: int | None = None,
    sample_rate_hz: float = 1000.0,
) -> LoggedRide:
    """Read a wheel-speed CSV of either layout (module docstring).

    Parameters
    ----------
    path : str or Path
        The CSV file.
    wheel_radius_m : float
        R, to turn m/s or km/h columns into rad/s.
    teeth_per_revolution : int, optional
        Tone-wheel teeth; required for the tooth-edge layout.
    sample_rate_hz : float
        Rate of the samples formed from tooth edges.

    Raises
    ------
    LoggerCsvError
        The file is not a wheel-speed log of either layout, or a value is bad.
    """
    path = Path(path)
    header, rows = _rows(path)
    if 'wheel' in header and 'edge_time_s' in header:
        if teeth_per_revolution is None or teeth_per_revolution < 1:
            raise LoggerCsvError(f'{path}: tooth edges need the tooth count (--teeth N, N >= 1)')
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise LoggerCsvError(f'sample rate {sample_rate_hz!r} Hz must be > 0')
        return _from_edges(path, rows, teeth_per_revolution, sample_rate_hz)
    if 'time_s' in header:
        return _from_speeds(path, header, rows, wheel_radius_m)
    raise LoggerCsvError(
        f'{path}: header {header} has neither time_s (speed samples) nor wheel and edge_time_s '
        '(tooth edges)'
    )


def _speed_column(path: Path, header: list[str], wheel: str) -> tuple[str, float | None] | None:
    present = [f'{wheel}_speed_{unit}' for unit in SPEED_UNITS if f'{wheel}_speed_{unit}' in header]
    if len(present) > 1:
        raise LoggerCsvError(f'{path}: several {wheel} speed columns {present}: keep one')
    if not present:
        return None
    return present[0], SPEED_UNITS[present[0].rsplit('_', 1)[1]]


def _from_speeds(
    path: Path, header: list[str], rows: list[dict[str, str]], wheel_radius_m: float
) -> LoggedRide:
    time_s = np.array([_number(path, n, 'time_s', row['time_s']) for n, row in enumerate(rows, 2)])
    _check_times(path, time_s, 'time_s')
    wheels: dict[str, np.ndarray] = {}
    for wheel in WHEELS:
        column = _speed_column(path, header, wheel)
        if column is None:
            if wheel == 'front':
                raise LoggerCsvError(
                    f'{path}: no front speed column (front_speed_radps, _mps or _kmh)'
                )
            continue
        name, to_mps = column
        samples = np.zeros(len(rows), dtype=WHEEL_SAMPLE_DTYPE)
        samples['present'] = True
        valid_column = f'{wheel}_valid'
        for index, row in enumerate(rows):
            line = index + 2
            text = row.get(name, '')
            valid = True
            if valid_column in header and row.get(valid_column, ''):
                valid = _flag(path, line, valid_column, row[valid_column])
            if not text:
                samples[index]['speed_radps'] = 0.0
                samples[index]['valid'] = False
                continue
            speed = _number(path, line, name, text)
            samples[index]['speed_radps'] = (
                speed if to_mps is None else speed * to_mps / wheel_radius_m
            )
            samples[index]['valid'] = valid
        wheels[wheel] = samples
    commands = None
    if 'valve_command' in header:
        commands = np.array(
            [_command(path, n, row['valve_command']) for n, row in enumerate(rows, 2)],
            dtype=np.int64,
        )
    return LoggedRide(time_s, wheels['front'], wheels.get('rear'), commands, 'speed samples')


def _from_edges(
    path: Path, rows: list[dict[str, str]], teeth: int, sample_rate_hz: float
) -> LoggedRide:
    edges: dict[str, list[float]] = {wheel: [] for wheel in WHEELS}
    for line, row in enumerate(rows, 2):
        wheel = row['wheel'].lower()
        if wheel not in edges:
            raise LoggerCsvError(
                f'{path}: row {line}, wheel: {row["wheel"]!r} is not front or rear'
            )
        edges[wheel].append(_number(path, line, 'edge_time_s', row['edge_time_s']))
    if len(edges['front']) < 2:
        raise LoggerCsvError(f'{path}: {len(edges["front"])} front edge(s), need at least 2')
    times = {wheel: np.array(values) for wheel, values in edges.items()}
    for wheel, values in times.items():
        _check_times(path, values, f'{wheel} edge_time_s')
    start_s = min(values[0] for values in times.values() if values.size)
    end_s = max(values[-1] for values in times.values() if values.size)
    count = int(math.ceil((end_s - start_s) * sample_rate_hz - 1e-9)) + 1  # up to the last edge
    time_s = start_s + np.arange(count) / sample_rate_hz
    front = samples_from_edges(times['front'], time_s, teeth)
    rear = samples_from_edges(times['rear'], time_s, teeth) if times['rear'].size else None
    return LoggedRide(time_s, front, rear, None, 'tooth edges')


def samples_from_edges(edge_time_s: np.ndarray, time_s: np.ndarray, teeth: int) -> np.ndarray:
    """Tone-wheel samples at ``time_s`` from a wheel's edge times (module docstring).

    Parameters
    ----------
    edge_time_s : np.ndarray
        Shape (E,): the wheel's tooth-edge times, strictly increasing, s.
    time_s : np.ndarray
        Shape (M,): sample instants, s.
    teeth : int
        Teeth per revolution (pitch 2 pi / teeth).

    Returns
    -------
    np.ndarray
        Shape (M,) of WHEEL_SAMPLE_DTYPE.
    """
    pitch_rad = 2.0 * math.pi / teeth
    seen = np.searchsorted(edge_time_s, time_s, side='right')  # edges at or before each sample
    samples = np.zeros(time_s.size, dtype=WHEEL_SAMPLE_DTYPE)
    samples['present'] = True
    samples['teeth_per_revolution'] = teeth
    samples['edge_count'] = seen
    valid = seen >= 2
    last = np.where(seen >= 1, edge_time_s[np.maximum(seen - 1, 0)], np.nan)
    previous = np.where(valid, edge_time_s[np.maximum(seen - 2, 0)], np.nan)
    period_s = np.where(valid, last - previous, 0.0)
    since_s = np.where(seen >= 1, time_s - last, 0.0)
    speed = np.zeros(time_s.size)
    speed[valid] = pitch_rad / np.maximum(period_s[valid], since_s[valid])
    samples['valid'] = valid
    samples['speed_radps'] = speed
    samples['last_tooth_period_s'] = period_s
    samples['time_since_last_edge_s'] = since_s
    return samples
