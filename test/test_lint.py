"""ruff (settings in pyproject.toml) finds nothing in src, test and bench."""

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_is_clean():
    # git keeps no empty directory: a fresh clone may have no bench/ yet
    paths = [name for name in ('src', 'test', 'bench') if (REPO_ROOT / name).is_dir()]
    done = subprocess.run(
        [sys.executable, '-m', 'ruff', 'check', '--no-cache', *paths],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, (
        f'ruff check found problems (make format fixes some):\n{done.stdout}'
    )
