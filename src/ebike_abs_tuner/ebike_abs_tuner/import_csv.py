"""``import_csv`` CLI: a data logger's wheel-speed CSV as a rosbag2 that replay and analyze read.

    import_csv CSV --output BAG [--teeth N] [--sample-rate-hz 1000] [--wheel-radius-m R]
               [--storage mcap|sqlite3]

The CSV layouts (speed samples or tooth edges per wheel) are those of
:mod:`ebike_abs_tuner.logger_csv`. The bag holds ``/wheel/speed`` and, when the log has a rear
wheel, ``/rear_wheel/speed`` (``ebike_abs_msgs/WheelSpeed``, one message per sample, ``step``
counting from 0, stamped with the sample time, the rear sample written before the front one of
the same instant, as the sensor nodes publish them) and, when logged, ``/abs/valve_command``
(``ebike_abs_msgs/ValveCommand``, one per sample); its ``custom_data`` names the source file and
layout. A bad file or value is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.config import ConfigError
from ebike_abs_tuner.bag_io import STORAGES, BagError, BagWriter
from ebike_abs_tuner.logger_csv import LoggedRide, LoggerCsvError, read_logger_csv
from ebike_abs_tuner.wheel_streams import COMMAND_TOPIC, FRONT_TOPIC, REAR_TOPIC, WHEEL_SPEED_TYPE

EXIT_ERROR = 2
VALVE_COMMAND_TYPE = 'ebike_abs_msgs/msg/ValveCommand'
NS_PER_S = 1_000_000_000
METADATA_SOURCE = 'ebike_abs.source'
METADATA_LAYOUT = 'ebike_abs.csv_layout'


def write_ride_bag(ride: LoggedRide, path: Path, *, storage: str, source: str) -> int:
    """Write ``ride`` as a rosbag2 (module docstring); returns the messages written."""
    with BagWriter(path, storage=storage) as writer:
        types = writer.typestore.types
        wheel, header, time = (
            types[WHEEL_SPEED_TYPE],
            types['std_msgs/msg/Header'],
            types['builtin_interfaces/msg/Time'],
        )
        streams = [(REAR_TOPIC, 'rear_wheel', ride.rear), (FRONT_TOPIC, 'front_wheel', ride.front)]
        streams = [stream for stream in streams if stream[2] is not None]
        for topic, _, _ in streams:
            writer.add_topic(topic, WHEEL_SPEED_TYPE)
        if ride.valve_command is not None:
            writer.add_topic(COMMAND_TOPIC, VALVE_COMMAND_TYPE)
            command_type = types[VALVE_COMMAND_TYPE]
        writer.set_custom_data(METADATA_SOURCE, source)
        writer.set_custom_data(METADATA_LAYOUT, ride.layout)
        written = 0
        for step, time_s in enumerate(ride.time_s):
            stamp_ns = round(float(time_s) * NS_PER_S)
            stamp = time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)
            for topic, frame, samples in streams:
                sample = samples[step]
                message = wheel(
                    header=header(stamp=stamp, frame_id=frame),
                    step=step,
                    wheel_speed_radps=float(sample['speed_radps']),
                    valid=bool(sample['valid']),
                    teeth_per_revolution=int(sample['teeth_per_revolution']),
                    edge_count=int(sample['edge_count']),
                    last_tooth_period_s=float(sample['last_tooth_period_s']),
                    time_since_last_edge_s=float(sample['time_since_last_edge_s']),
                )
                writer.write(topic, message, stamp_ns)
                written += 1
            if ride.valve_command is not None:
                command = command_type(
                    header=header(stamp=stamp, frame_id='front_wheel'),
                    step=step,
                    command=int(ride.valve_command[step]),
                )
                writer.write(COMMAND_TOPIC, command, stamp_ns)
                written += 1
    return written


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'{text!r} is not a positive number')
    return value


def _teeth(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'{text!r} teeth: need at least 1')
    return value


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``import_csv``."""
    parser = argparse.ArgumentParser(
        prog='import_csv',
        description='Write the wheel-speed log of a data logger (CSV: speed samples or tooth '
        'edges per wheel) as a rosbag2 for replay and analyze.',
    )
    parser.add_argument('csv', type=Path, metavar='CSV', help='the logger file')
    parser.add_argument('--output', type=Path, required=True, metavar='BAG', help='bag to create')
    parser.add_argument('--teeth', type=_teeth, help='tone-wheel teeth (tooth-edge layout)')
    parser.add_argument(
        '--sample-rate-hz',
        type=_positive,
        default=1000.0,
        help='rate of the samples formed from tooth edges (default: %(default)s)',
    )
    parser.add_argument(
        '--wheel-radius-m', type=_positive, help='for m/s or km/h columns (default: bike.yaml)'
    )
    parser.add_argument('--storage', choices=sorted(STORAGES), default='mcap')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``import_csv`` executable; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        radius_m = args.wheel_radius_m or load_bike_params().vehicle.wheel_radius_m
        ride = read_logger_csv(
            args.csv,
            wheel_radius_m=radius_m,
            teeth_per_revolution=args.teeth,
            sample_rate_hz=args.sample_rate_hz,
        )
        written = write_ride_bag(ride, args.output, storage=args.storage, source=str(args.csv))
    except (LoggerCsvError, BagError, ConfigError, OSError) as err:
        print(f'import_csv: error: {err}', file=sys.stderr)
        return EXIT_ERROR
    wheels = 'front and rear wheel' if ride.rear is not None else 'front wheel'
    commands = ', valve commands' if ride.valve_command is not None else ''
    print(
        f'{args.csv} ({ride.layout}): {ride.time_s.size} samples of the {wheels}{commands}, '
        f'{ride.time_s[-1] - ride.time_s[0]:.3f} s -> {args.output} ({written} messages)'
    )
    return 0


if __name__ == '__main__':
    sys.exit(main())
