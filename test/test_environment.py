"""The environment the project gives its processes keeps DDS on this machine.

ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST must be the default everywhere: in the tests (conftest.py),
in `source install/setup.bash` (through the venv underlay's local_setup files), in every make recipe
and in .ci/run. A user who wants a real network sets the variable before and it is respected.
"""

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SETUP_BASH = REPO_ROOT / 'install' / 'setup.bash'


def clean_bash(script: str, **env: str) -> subprocess.CompletedProcess:
    """Run ``script`` in a bash started by ``env -i`` (nothing inherited but ``env``)."""
    assignments = [f'{key}={value}' for key, value in env.items()]
    return subprocess.run(
        ['env', '-i', *assignments, '/bin/bash', '--noprofile', '--norc', '-c', script],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_test_process_is_localhost_only():
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_setup_bash_alone_gives_a_working_localhost_environment():
    assert SETUP_BASH.is_file(), 'run make build first'
    done = clean_bash(
        f'source {SETUP_BASH} && echo "range=$ROS_AUTOMATIC_DISCOVERY_RANGE" && '
        'echo "python=$(command -v python)" && '
        'python -c "import rclpy, ebike_abs_msgs.msg, ebike_abs_msgs.action; print(\'imports ok\')"'
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert 'range=LOCALHOST' in lines
    assert f'python={REPO_ROOT / ".venv" / "bin" / "python"}' in lines
    assert 'imports ok' in lines


def test_setup_bash_respects_a_range_the_user_chose():
    done = clean_bash(
        f'source {SETUP_BASH} && echo "range=$ROS_AUTOMATIC_DISCOVERY_RANGE"',
        ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
    )
    assert done.returncode == 0, done.stderr
    assert 'range=SUBNET' in done.stdout.splitlines()


@pytest.mark.parametrize(('given', 'expected'), [(None, 'LOCALHOST'), ('SUBNET', 'SUBNET')])
def test_make_recipes_run_localhost_only(given, expected):
    env = {'PATH': os.environ['PATH']}
    if given:
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = given
    probe = 'print-discovery-range: ; @echo "range=$$ROS_AUTOMATIC_DISCOVERY_RANGE"'
    done = clean_bash(f"make --no-print-directory -s --eval '{probe}' print-discovery-range", **env)
    assert done.returncode == 0, done.stderr
    assert f'range={expected}' in done.stdout.splitlines()


def test_ci_run_exports_localhost_before_make_test():
    ci_run = REPO_ROOT / '.ci' / 'run'
    assert ci_run.is_file()
    assert os.access(ci_run, os.X_OK), '.ci/run must be executable'
    lines = [line.strip() for line in ci_run.read_text().splitlines()]
    assert lines[0].startswith('#!') and 'bash' in lines[0]
    assert 'set -euo pipefail' in lines
    export = lines.index('export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST')
    make_test = next(i for i, line in enumerate(lines) if re.fullmatch(r'(exec )?make test', line))
    assert export < make_test


def test_venv_underlay_files_default_to_localhost():
    for shell in ('sh', 'bash', 'zsh'):
        text = (REPO_ROOT / '.venv' / f'local_setup.{shell}').read_text()
        assert 'ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"' in text
