"""``replay`` CLI: what the controller would have commanded on a recorded ride.

    replay BAG [--gains FILE | -p name:=value ...] [--front-topic T] [--rear-topic T]
           [--output DIR] [--json] [--compare FILE]

Reads the WheelSpeed streams of any rosbag2 (MCAP or sqlite3; :mod:`ebike_abs_tuner.wheel_streams`)
and replays them open-loop through the ``cbm`` node's controller core
(:mod:`ebike_abs_tuner.open_loop_replay`). Settings, each layer over the one before:

1. the installed ``config/cbm.params.yaml`` (the node's defaults);
2. the controller parameters recorded in the bag's metadata (``ebike_abs.controller_parameters``,
   written by every graph episode), so a project bag replays with the settings it ran with;
3. ``--gains FILE``: a gain table (the schema of ``config/cbm_gains.yaml``, as ``tune`` writes it;
   it becomes the table of the mode that runs, ``gain_table_file`` or, for ``mode: thesis``,
   ``thesis_gain_table_file``, and replaces recorded gain overrides) or a ROS parameters file of
   the ``cbm`` node (``ros__parameters``);
4. ``-p name:=value``, as for the node (``-p surface:=wet -p k1_mps2:=20.0``).

Prints the samples, the releases and their moments, the phases, the friction estimate and, when
the bag holds the ``abs/valve_command`` that was sent, how often the replayed command equals it
(``--json``: the keys ``samples``, ``releases``, ``command_match_fraction`` (null without
commands), ``first_differing_command_s``, ``first_release_s``, ``friction_estimate_final``,
...). ``--compare FILE`` replays a
second gain file (in place of ``--gains``) on the same bag, side by side. Writes ``replay.json``
and ``replay.png`` (wheel speeds, estimated deceleration, recorded and replayed commands) to
``--output`` (default: the directory holding the bag). Bad input is one line on stderr and exit
code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ebike_abs_controller.config import ConfigError, from_mapping, load_yaml
from ebike_abs_controller.controller import (
    GAIN_NAMES,
    ControllerParams,
    load_ros_parameters,
    settings_from_parameters,
)
from ebike_abs_controller.fault_monitor import FaultSettings
from ebike_abs_controller.gain_table import load_gain_table
from ebike_abs_tuner.bag_io import BagError
from ebike_abs_tuner.graph_episode import METADATA_CONTROLLER, METADATA_CONTROLLER_PARAMETERS
from ebike_abs_tuner.open_loop_replay import ReplayTrace, replay_ride
from ebike_abs_tuner.plots import plot_replay
from ebike_abs_tuner.report import markdown_table
from ebike_abs_tuner.wheel_streams import RecordedRide, read_ride

EXIT_ERROR = 2
REPLAYED_KIND = 'cbm'  # the node that goes on a bike; the reference controllers need true slip
FAULT_PARAMETERS = ('sensor_timeout_s', 'fault_recovery_samples')
THESIS_MODE = 'thesis'  # round 1's controller, with a gain table of its own
THESIS_TABLE_KEY = 'thesis_gain_table_file'


@dataclass(frozen=True)
class ReplaySettings:
    """One set of controller settings to replay with, and where each came from.

    Attributes
    ----------
    label : str
        Short name (the gain file's name, or ``recorded``).
    parameters : dict
        The ``cbm`` node's parameters (``ros__parameters`` keys).
    sources : list of str
        The layers applied (module docstring).
    ignored : list of str
        Recorded parameters the installed controller does not have (left out).
    defaulted : list of str
        Parameters of the installed controller the recording lacks (an older bag): their
        installed defaults are used.
    """

    label: str
    parameters: dict[str, Any]
    sources: list[str]
    ignored: list[str]
    defaulted: list[str]

    def controller_params(self) -> ControllerParams:
        """The resolved controller settings; ConfigError names the bad value."""
        source = ' + '.join(self.sources)
        return settings_from_parameters(self.parameters, source).controller_params(REPLAYED_KIND)

    @property
    def rear_timeout_s(self) -> float:
        """The node's ``rear_timeout_s`` (infinite when the controller has no such parameter)."""
        value = self.parameters.get('rear_timeout_s')
        if value is None:
            return math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0.0:
            raise ConfigError(f'rear_timeout_s: expected a number > 0, got {value!r}')
        return float(value)

    def fault_settings(self) -> FaultSettings:
        """The node's fail-safe settings."""
        values = {name: self.parameters[name] for name in FAULT_PARAMETERS}
        return from_mapping(FaultSettings, values, ' + '.join(self.sources))


def parse_assignment(text: str) -> tuple[str, Any]:
    """``name:=value`` with the value read as YAML (as ``ros2 run ... -p`` does)."""
    name, separator, value = text.partition(':=')
    if not separator or not name:
        raise ConfigError(f'-p {text!r}: expected name:=value')
    try:
        return name, yaml.safe_load(value)
    except yaml.YAMLError:
        raise ConfigError(f'-p {text!r}: the value is not valid YAML') from None


def _table_key(
    parameters: Mapping[str, Any], assigned: Sequence[tuple[str, Any]], defaults: Mapping[str, Any]
) -> str:
    """The gain-table parameter of the mode that will run (``-p mode:=...`` counts)."""
    mode = dict(assigned).get('mode', parameters.get('mode'))
    if mode == THESIS_MODE and THESIS_TABLE_KEY in defaults:
        return THESIS_TABLE_KEY
    return 'gain_table_file'


def resolve_settings(
    custom_data: Mapping[str, str],
    gains_file: Path | None,
    assignments: Sequence[str],
) -> ReplaySettings:
    """Layer the settings of the module docstring.

    Raises
    ------
    ConfigError
        A file or value is invalid, or a parameter is unknown (the message names it).
    """
    defaults = load_ros_parameters()
    assigned = [parse_assignment(text) for text in assignments]
    parameters = dict(defaults)
    sources = ['installed cbm.params.yaml']
    ignored: list[str] = []
    defaulted: list[str] = []
    recorded = custom_data.get(METADATA_CONTROLLER_PARAMETERS)
    if recorded is not None:
        try:
            values = json.loads(recorded)
        except ValueError:
            raise ConfigError(
                f'bag metadata {METADATA_CONTROLLER_PARAMETERS} is not JSON'
            ) from None
        ignored = sorted(set(values) - set(defaults))
        defaulted = sorted(set(defaults) - set(values))
        parameters.update({k: v for k, v in values.items() if k in defaults})
        sources.append(f'recorded ({custom_data.get(METADATA_CONTROLLER, "?")} controller)')
    label = 'recorded' if recorded is not None else 'defaults'
    if gains_file is not None:
        data = load_yaml(gains_file)
        if any(isinstance(v, dict) and 'ros__parameters' in v for v in data.values()):
            values = load_ros_parameters(gains_file)
            unknown = sorted(set(values) - set(defaults))
            if unknown:
                raise ConfigError(f'{gains_file}: unknown cbm parameter(s) {unknown}')
            parameters.update(values)
        else:
            load_gain_table(gains_file)  # refuse a bad table here, with its own message
            parameters[_table_key(parameters, assigned, defaults)] = str(gains_file)
            for name in GAIN_NAMES:
                parameters.pop(name, None)  # the table's entry, not the recorded overrides
        sources.append(f'--gains {gains_file}')
        label = gains_file.stem
    for text, (name, value) in zip(assignments, assigned, strict=True):
        if name not in defaults and name not in GAIN_NAMES and name != 'wheel_radius_m':
            raise ConfigError(f'-p {name}: not a cbm parameter; known: {sorted(defaults)}')
        parameters[name] = value
        sources.append(f'-p {text}')
    return ReplaySettings(label, parameters, sources, ignored, defaulted)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``replay``."""
    parser = argparse.ArgumentParser(
        prog='replay',
        description='Replay the wheel-speed streams of a rosbag2 through the CBM controller core '
        'and report what it would have commanded.',
    )
    parser.add_argument('bag', type=Path, metavar='BAG', help='rosbag2 directory')
    parser.add_argument('--gains', type=Path, metavar='FILE', help='gain table or cbm params file')
    parser.add_argument(
        '-p',
        dest='assignments',
        action='append',
        default=[],
        metavar='NAME:=VALUE',
        help='a cbm node parameter (repeatable)',
    )
    parser.add_argument('--front-topic', metavar='T', help='front WheelSpeed topic')
    parser.add_argument('--rear-topic', metavar='T', help='rear WheelSpeed topic')
    parser.add_argument('--output', type=Path, metavar='DIR', help='where replay.json/png go')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    parser.add_argument(
        '--compare', type=Path, metavar='FILE', help='a second gain file, side by side'
    )
    return parser


def _summary(ride: RecordedRide, settings: ReplaySettings, trace: ReplayTrace) -> dict[str, object]:
    return {
        **trace.summary(),
        'label': settings.label,
        'settings_sources': settings.sources,
        'ignored_recorded_parameters': settings.ignored,
        'defaulted_parameters': settings.defaulted,
        'parameters': settings.parameters,
    }


def replay(args: argparse.Namespace) -> dict[str, object]:
    """Read the bag, replay it with one or two settings, write replay.json and replay.png.

    Raises
    ------
    BagError, ConfigError, OSError, ValueError
        Bad bag, settings or output directory.
    """
    ride = read_ride(args.bag, front_topic=args.front_topic, rear_topic=args.rear_topic)
    runs = [resolve_settings(ride.custom_data, args.gains, args.assignments)]
    if args.compare is not None:
        runs.append(resolve_settings(ride.custom_data, args.compare, args.assignments))
        if runs[0].label == runs[1].label:
            runs[1] = dataclasses.replace(runs[1], label=f'{runs[1].label}-2')
    traces = []
    for settings in runs:
        traces.append(
            replay_ride(
                ride,
                settings.controller_params(),
                settings.fault_settings(),
                settings.rear_timeout_s,
            )
        )
    summary: dict[str, object] = {
        'bag': str(ride.bag_path),
        'front_topic': ride.front.topic,
        'rear_topic': ride.rear.topic if ride.rear is not None else None,
        'command_topic': ride.commands.topic if ride.commands is not None else None,
        'recorded_controller': ride.custom_data.get(METADATA_CONTROLLER),
        **_summary(ride, runs[0], traces[0]),
    }
    if len(runs) > 1:
        summary['compare'] = _summary(ride, runs[1], traces[1])
    output = args.output if args.output is not None else ride.bag_path.resolve().parent
    output.mkdir(parents=True, exist_ok=True)
    radius_m = runs[0].controller_params().cbm.wheel_radius_m
    plot_replay(
        traces, [s.label for s in runs], output / 'replay.png', wheel_radius_m=radius_m,
        title=str(ride.bag_path),
    )  # fmt: skip
    (output / 'replay.json').write_text(json.dumps(summary, indent=2, allow_nan=False) + '\n')
    summary['output'] = str(output)
    return summary


def _format(value: object, digits: int = 3) -> str:
    if value is None:
        return '-'
    if isinstance(value, float):
        return f'{value:.{digits}f}'
    return str(value)


def summary_table(summary: Mapping[str, Any]) -> str:
    """Markdown table of the replay(s), one column per settings."""
    columns = [summary] + ([summary['compare']] if 'compare' in summary else [])
    rows = [
        ('samples', lambda s: _format(s['samples'])),
        ('replayed releases', lambda s: _format(s['releases'])),
        ('recorded releases', lambda s: _format(s['recorded_releases'])),
        ('first release [s]', lambda s: _format(s['first_release_s'])),
        ('release moments [s]', lambda s: ' '.join(f'{t:.3f}' for t in s['release_times_s'][:8])
         + (' ...' if len(s['release_times_s']) > 8 else '')),
        ('commands equal to recorded', lambda s: '-' if s['command_match_fraction'] is None
         else f'{100.0 * s["command_match_fraction"]:.2f} % of {s["commands_compared"]}'),
        ('first differing command [s]', lambda s: _format(s['first_differing_command_s'])),
        ('friction estimate (final)', lambda s: _format(s['friction_estimate_final'])),
        ('phases (samples)', lambda s: ', '.join(
            f'{name} {count}' for name, count in s['phase_samples'].items() if count)),
    ]  # fmt: skip
    return markdown_table(
        ['', *(str(s['label']) for s in columns)],
        [[title, *(cell(s) for s in columns)] for title, cell in rows],
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``replay`` executable; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        summary = replay(args)
    except (BagError, ConfigError, OSError, ValueError) as err:
        print(f'replay: error: {err}', file=sys.stderr)
        return EXIT_ERROR
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    topics = ', '.join(
        f'{what} {summary[f"{key}_topic"] or "-"}'
        for what, key in (('front', 'front'), ('rear', 'rear'), ('commands', 'command'))
    )
    print(f'replay of {summary["bag"]} ({topics})')
    print(f'settings: {" + ".join(summary["settings_sources"])}')
    if summary['defaulted_parameters']:
        print(f'not in the recording, installed defaults used: {summary["defaulted_parameters"]}')
    if summary['ignored_recorded_parameters']:
        print(f'recorded, unknown to this controller: {summary["ignored_recorded_parameters"]}')
    if 'compare' in summary:
        print(f'compare:  {" + ".join(summary["compare"]["settings_sources"])}')
    recorded = summary['recorded_controller']
    if recorded not in (None, REPLAYED_KIND, 'none'):
        print(f'note: recorded with the {recorded} controller; the replay runs the cbm controller')
    print(summary_table(summary))
    print(f'\nwrote replay.json and replay.png to {summary["output"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
