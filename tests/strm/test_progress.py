"""Progress bars are drawn on terminals only: a log file gets no tqdm redraws."""

from __future__ import annotations

import io
import os
import subprocess
import sys

import pytest

from strm.data.progress import progress_bar


def test_a_bar_on_a_file_that_is_not_a_terminal_is_hidden():
    log = io.StringIO()
    assert list(progress_bar(range(3), file=log)) == [0, 1, 2]
    assert log.getvalue() == ""


def test_a_bar_on_a_terminal_draws_unless_disabled():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    shown, hidden = Tty(), Tty()
    list(progress_bar(range(3), file=shown, desc="x"))
    list(progress_bar(range(3), file=hidden, enabled=False))
    assert "3/3" in shown.getvalue() and hidden.getvalue() == ""


@pytest.mark.e2e  # the CLI as a process
def test_the_cli_writes_no_redraws_to_a_log(tmp_path):
    out = subprocess.run([sys.executable, "-m", "strm_cli", "simulate", str(tmp_path / "w"), "--preset", "tiny",
                          "--drives", "1", "--duration-s", "20"], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert "\r" not in out.stderr and "frame/s" not in out.stderr
