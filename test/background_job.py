"""A shell script run in the background by the test session, in a directory of its own.

Test modules start long builds this way when pytest has collected them (``conftest.py`` calls
their ``start_background_build``), so the build overlaps the single-threaded tests before them,
and their fixtures wait for it. The directory is a temporary one, not pytest's tmp_path: pytest
removes old base directories of other sessions of the same user when it starts.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
from pathlib import Path


class BackgroundJob:
    """``bash -c SCRIPT`` in a session of its own, output in ``log_path``.

    Create it, prepare ``directory`` if needed, then :meth:`start` the script there.
    """

    def __init__(self, prefix: str) -> None:
        self._directory = tempfile.TemporaryDirectory(prefix=prefix)
        self.directory = Path(self._directory.name)
        self.log_path = self.directory / 'job.log'
        self.process: subprocess.Popen | None = None

    def start(self, script: str, env: dict[str, str] | None = None) -> None:
        """Run ``script`` in ``directory``, its output (both streams) into ``log_path``."""
        with self.log_path.open('w') as log:
            self.process = subprocess.Popen(
                ['bash', '-c', script],
                cwd=self.directory,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )

    def wait(self, timeout_s: float) -> int:
        """The script's exit code; a script still running after ``timeout_s`` is killed."""
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise

    def stop(self) -> None:
        """Kill the script if it still runs (its whole session) and remove the directory."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()
        self._directory.cleanup()
