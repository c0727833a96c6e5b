"""The README's Commands section, as a newcomer follows it (parsed from README.md, never copied here).

Every command line of its first block must parse with the real `strm` parser: the subcommands and
flags it shows exist and take the values it gives. The ones that make and use a model then run, in
the README's order, in one empty folder: simulate a campus, build the dataset, train, tune, train
the tuned configuration, export, evaluate, upload, resolve. Each runs as written, with flags that
shrink the work appended (a later flag wins in argparse), so a renamed flag, a path that no step
makes or a step that stopped working fails here. The second block (keys, `strm serve`, the listing
and a stream) then runs as one shell script against the bundle the first block made.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e  # virtualenvs, the CLI, a live server

REPO = Path(__file__).resolve().parents[2]

# Appended to a command to make its work small; the command's own flags and paths stay as written.
SMALLER = {
    "simulate": ["--duration-s", "300", "--size", "64", "--quiet"],
    "train": ["--epochs", "1"],
    "tune": ["--samples", "1", "--seeds", "1", "--epochs", "1", "--no-progress", "--cpus", "2", "--stream-interval", "3"],
    "evaluate": ["--stream-interval", "3"],
}
# Commands of the first block shown with placeholder inputs or a server, or covered by their own
# tests (the demo, an orthophoto world): they are parsed, not run here.
PARSE_ONLY = re.compile(r"^strm (demo|stream|localize|serve|simulate \S+ --ortho|models --server)\b")


def commands_section() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```sh\n(.*?)```", section, flags=re.S)


def command_lines(block: str) -> list[str]:
    """The block's commands, comments cut ('  # ...' after a command)."""
    lines = [re.sub(r"\s+#.*$", "", ln).strip() for ln in block.splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def test_every_command_of_the_readme_parses():
    from strm_cli.main import build_parser

    first = command_lines(commands_section()[0])
    assert len(first) >= 10 and all(ln.startswith("strm ") for ln in first), first
    parser = build_parser()
    for line in first:
        argv = shlex.split(line)[1:]
        try:
            parser.parse_args(argv)
        except SystemExit as exc:  # argparse's way to refuse (2), or --help (0)
            assert exc.code == 0 and "--help" in argv, f"README command does not parse: {line}"


@pytest.fixture(scope="module")
def followed(tmp_path_factory):
    """The first block's runnable commands, run in order in an empty folder."""
    work = tmp_path_factory.mktemp("readme")
    env = {**os.environ, "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]]),
           "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    for name in ("STRM_API_KEY", "STRM_API_KEYS", "STRM_REGISTRY_ROOT"):
        env.pop(name, None)
    ran = []
    for line in command_lines(commands_section()[0]):
        if PARSE_ONLY.match(line):
            continue
        sub = shlex.split(line)[1] if len(shlex.split(line)) > 1 else ""
        command = " ".join([line, *SMALLER.get(sub, [])])
        out = subprocess.run(["bash", "-c", command], cwd=work, env=env, capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, f"README command failed: {command}\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
        ran.append((line, out.stdout))
    return work, env, ran


def test_the_readme_commands_make_train_export_evaluate_and_register_a_model(followed):
    work, _, ran = followed
    subcommands = [shlex.split(line)[1] for line, _ in ran]
    for sub in ("simulate", "dataset", "train", "tune", "export", "evaluate", "models", "smoke"):
        assert sub in subcommands, f"the README's Commands no longer run `strm {sub}`"
    assert (work / "bundles" / "campus" / "manifest.json").is_file()
    assert (work / "report" / "report.md").is_file() and "tuned" in (work / "report" / "report.md").read_text()
    resolved = next(out for line, out in ran if line.startswith("strm models resolve"))
    assert "campus@1" in resolved  # the README's position lies in the model it registered


def test_the_readme_serve_and_stream_script_runs(followed):
    work, env, _ = followed
    script = commands_section()[1]
    assert "strm serve &" in script and "strm stream" in script
    # One shell, as a reader's terminal; the server it starts in the background is stopped after.
    wrapped = "set -euo pipefail\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + script
    proc = subprocess.Popen(["bash", "-c", wrapped], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, f"the README's serve script failed:\n{stdout[-3000:]}\n{stderr[-3000:]}"
    assert "campus@1" in stdout  # listed by the running service
    fixes = re.search(r"(\d+) frames, (\d+) fixes", stderr + stdout)
    assert fixes and int(fixes.group(2)) > 0 and fixes.group(1) == fixes.group(2), stderr[-2000:]
