"""Markdown tables and report of braking runs, next to the thesis's table 3.3.

Runs are given as ``{label: kpis}`` with the dicts of :func:`ebike_abs_tuner.kpis.compute_kpis`.
The thesis comparison needs each run's surface and ABS mode; :func:`parse_run_label` reads them
from labels named like ``wet_abs_on`` / ``ice-abs-off`` (the surface and ``abs_on|abs_off``
anywhere in the label).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path

from ebike_abs_controller.config import ConfigError, config_path, load_yaml

SURFACES = ('dry', 'wet', 'snow', 'ice')
THESIS_TABLE_KEY = 'thesis_table_3_3_m'
KMH_PER_MPS = 3.6

Kpis = Mapping[str, object]


def _number(digits: int, unit: str = '') -> Callable[[object], str]:
    """Formatter of a float KPI with ``digits`` decimals; None -> '-'."""

    def format_value(value: object) -> str:
        if value is None:
            return '-'
        return f'{value:.{digits}f}{unit}'

    return format_value


def _flag(value: object) -> str:
    return '-' if value is None else ('yes' if value else 'no')


#: (kpi key, row title, formatter) of the per-run table
KPI_ROWS: tuple[tuple[str, str, Callable[[object], str]], ...] = (
    ('initial_speed_mps', 'initial speed [m/s]', _number(2)),
    ('braking_distance_m', 'braking distance to stop speed [m]', _number(3)),
    ('supply_bound_m', 'supply bound to stop speed [m]', _number(3)),
    ('epsilon', 'epsilon = distance / supply bound', _number(3)),
    ('stop_time_s', 'time to stop speed [s]', _number(3)),
    ('window_distance_m', 'distance within window [m]', _number(3)),
    ('mfdd_mps2', 'MFDD (R78/R13) [m/s^2]', _number(2)),
    ('mean_decel_mps2', 'mean deceleration [m/s^2]', _number(2)),
    ('peak_fx_n', 'peak abs(F_x) [N]', _number(0)),
    ('adhesion_utilisation', 'adhesion utilisation mean abs(F_x)/F_z', _number(3)),
    ('adhesion_utilisation_ratio_to_oracle', 'adhesion utilisation / oracle', _number(3)),
    ('min_slip', 'min slip', _number(3)),
    ('mean_slip', 'mean slip', _number(3)),
    ('deep_slip_fraction', 'time fraction slip < -0.5', _number(3)),
    ('release_cycles', 'release cycles', lambda v: '-' if v is None else str(v)),
    ('pressure_modulation_hz', 'pressure modulation [Hz]', _number(1)),
    ('locked', 'wheel lock (> 50 ms below -0.9)', _flag),
    ('pitch_over', 'pitched over (two-wheel model)', _flag),
    ('max_pitch_deg', 'max pitch [deg]', _number(2)),
    ('max_rear_lift_m', 'max rear lift [m]', _number(3)),
    ('rear_lift_time_s', 'time with the rear in the air [s]', _number(3)),
)


def parse_run_label(label: str) -> tuple[str | None, bool | None]:
    """Surface and ABS mode named in a run label.

    Parameters
    ----------
    label : str
        e.g. ``wet_abs_on``, ``2026-snow-abs-off``.

    Returns
    -------
    tuple[str or None, bool or None]
        Surface (one of dry, wet, snow, ice) and True/False for ABS on/off; None where the label
        does not say.
    """
    words = re.split(r'[^a-z0-9]+', label.lower())
    surfaces = [w for w in words if w in SURFACES]
    mode = re.search(r'abs[^a-z0-9]?(on|off)(?![a-z])', label.lower())
    return (
        surfaces[0] if len(surfaces) == 1 else None,
        None if mode is None else mode.group(1) == 'on',
    )


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """Render a GitHub-style markdown table (first column left-aligned, others right-aligned)."""
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        padded = [
            cell.ljust(width) if i == 0 else cell.rjust(width)
            for i, (cell, width) in enumerate(zip(cells, widths, strict=True))
        ]
        return '| ' + ' | '.join(padded) + ' |'

    rule = (
        '|'
        + '|'.join(
            ':' + '-' * (width + 1) if i == 0 else '-' * (width + 1) + ':'
            for i, width in enumerate(widths)
        )
        + '|'
    )
    return '\n'.join([line(header), rule, *(line(row) for row in rows)])


def kpi_table(runs: Mapping[str, Kpis]) -> str:
    """Markdown table of the main KPIs, one column per run.

    Parameters
    ----------
    runs : Mapping[str, Mapping]
        Run label -> KPI dict.

    Returns
    -------
    str
        The table.
    """
    header = ['KPI', *runs]
    rows = [
        [title, *(formatter(kpis.get(key)) for kpis in runs.values())]
        for key, title, formatter in KPI_ROWS
    ]
    return markdown_table(header, rows)


def thesis_comparison_table(
    runs: Mapping[str, Kpis], thesis_m: Mapping[str, Mapping[str, float]]
) -> str | None:
    """Thesis table 3.3 next to these runs: distance in the window and to the stop speed.

    Parameters
    ----------
    runs : Mapping[str, Mapping]
        Run label -> KPI dict; only labels naming a surface and an ABS mode are used.
    thesis_m : Mapping[str, Mapping[str, float]]
        Surface -> {'abs_on': m, 'abs_off': m}, thesis table 3.3 (distance within 0.85 s).

    Returns
    -------
    str or None
        Markdown table with a row per surface that has a run; None if no label qualifies.
        A distance marked ``*`` comes from a run that ended before the window did.
    """
    found: dict[tuple[str, bool], Kpis] = {}
    for label, kpis in runs.items():
        surface, abs_on = parse_run_label(label)
        if surface is not None and abs_on is not None:
            found[(surface, abs_on)] = kpis
    if not found:
        return None
    any_kpis = next(iter(found.values()))
    window = f'{any_kpis["window_s"]:g} s'
    stop = f'{any_kpis["stop_speed_mps"] * KMH_PER_MPS:g} km/h'
    header = [
        'road',
        f'ABS on, {window} [m]',
        f'thesis ABS on, {window} [m]',
        f'ABS off, {window} [m]',
        f'thesis ABS off, {window} [m]',
        f'ABS on, to {stop} [m]',
        f'ABS off, to {stop} [m]',
    ]
    rows = []
    for surface in [*SURFACES, *sorted(set(thesis_m) - set(SURFACES))]:
        on, off = found.get((surface, True)), found.get((surface, False))
        if on is None and off is None:
            continue
        thesis = thesis_m.get(surface, {})
        rows.append(
            [
                surface,
                _window_cell(on),
                _number(2)(thesis.get('abs_on')),
                _window_cell(off),
                _number(2)(thesis.get('abs_off')),
                _number(3)(on.get('braking_distance_m') if on else None),
                _number(3)(off.get('braking_distance_m') if off else None),
            ]
        )
    return markdown_table(header, rows)


def _window_cell(kpis: Kpis | None) -> str:
    """Window distance of a run, '*' when the run ended before the window."""
    if kpis is None:
        return '-'
    text = _number(3)(kpis.get('window_distance_m'))
    return text if kpis.get('window_complete', True) else text + '*'


def load_thesis_table(path: str | Path | None = None) -> dict[str, dict[str, float]]:
    """Thesis table 3.3 from ``scenarios.yaml`` (key ``thesis_table_3_3_m``).

    Parameters
    ----------
    path : str or Path, optional
        Scenario file; default the installed ``ebike_abs_tuner`` config/scenarios.yaml.

    Returns
    -------
    dict[str, dict[str, float]]
        Surface -> {'abs_on': m, 'abs_off': m}.

    Raises
    ------
    ConfigError
        If the file is missing or has no such table.
    """
    source = Path(path) if path is not None else config_path('ebike_abs_tuner', 'scenarios.yaml')
    table = load_yaml(source).get(THESIS_TABLE_KEY)
    if not isinstance(table, dict):
        raise ConfigError(f'{source}: no mapping {THESIS_TABLE_KEY!r}')
    return {str(k): {m: float(v) for m, v in modes.items()} for k, modes in table.items()}


def write_report(
    path: str | Path,
    runs: Mapping[str, Kpis],
    *,
    thesis_m: Mapping[str, Mapping[str, float]],
    notes: Mapping[str, str],
    plots: Mapping[str, str],
) -> Path:
    """Write the markdown report of the runs.

    Parameters
    ----------
    path : str or Path
        File to write.
    runs : Mapping[str, Mapping]
        Run label -> KPI dict.
    thesis_m : Mapping[str, Mapping[str, float]]
        Thesis table 3.3 (see :func:`load_thesis_table`).
    notes : Mapping[str, str]
        Run label -> one line on where the data came from (bag, valve command source).
    plots : Mapping[str, str]
        Caption -> PNG file name (relative to the report).

    Returns
    -------
    Path
        The file written.
    """
    lines = ['# Braking runs', '', kpi_table(runs), '']
    comparison = thesis_comparison_table(runs, thesis_m)
    if comparison is not None:
        lines += [
            '## Thesis table 3.3 (braking distance within the window)',
            '',
            comparison,
            '',
            '`*`: the run ended before the window; distance up to its end.',
            '',
        ]
    lines += ['## Runs', '', *(f'- `{label}`: {note}' for label, note in notes.items()), '']
    for caption, file_name in plots.items():
        lines += [f'![{caption}]({file_name})', '']
    mfdd_notes = {label: k['mfdd_note'] for label, k in runs.items() if k.get('mfdd_note')}
    lines += [
        'MFDD per UN ECE R78 annex 3 / R13 annex 4: (v_b^2 - v_e^2) / (25.92 (s_e - s_b)), '
        'v_b = 0.8 v_0, '
        + '; '.join(f'{label}: {note}' for label, note in mfdd_notes.items())
        + '.',
        '',
    ]
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text('\n'.join(lines))
    return target
