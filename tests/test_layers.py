"""One layer per package: strm <- model_registry <- service <- strm_cli, and strm_cli <- strm_client (a sibling of service).

The contracts are `[tool.importlinter]` in pyproject.toml; `lint-imports` checks every import
statement, lazy ones inside functions included (and, inside strm, one package per concern). No
module is in an import cycle, function-level imports counted. The serving path is also checked at
run time: importing `service.server` loads none of the training or data-pipeline libraries.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e  # lint-imports and fresh interpreters

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# What the serving install (the base dependencies) does not have: the `data` and `train` extras.
NOT_SERVING = ("torch", "matplotlib", "rasterio", "h5py", "pynmea2", "tqdm", "safetensors")
FIRST_PARTY = ("strm", "model_registry", "service", "strm_cli")


def test_import_contracts_are_kept():
    lint = BIN / "lint-imports"
    assert lint.exists(), f"{lint} missing: install the dev extra (pip install -e '.[dev]')"
    out = subprocess.run([str(lint), "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"lint-imports failed:\n{out.stdout}\n{out.stderr}"
    assert "0 broken" in out.stdout, out.stdout


def test_no_module_is_in_an_import_cycle():
    """A function-level import may put off a heavy dependency (torch, h5py), never hide a cycle: with
    every import inside a function lifted to the top of its module, the modules still import in order."""
    import grimp

    graph = grimp.build_graph(*FIRST_PARTY, include_external_packages=False, cache_dir=None)
    cycles = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            back = graph.find_shortest_chain(importer=imported, imported=importer)
            if back:
                lines = [d["line_number"] for d in graph.get_import_details(importer=importer, imported=imported)]
                cycles.append(f"{importer} (line {', '.join(map(str, lines))}) -> " + " -> ".join(back))
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_server_imports_none_of_the_extras_or_the_cli():
    script = textwrap.dedent("""
        import json, sys
        import service.server  # noqa: F401
        roots = {name.partition(".")[0] for name in sys.modules}
        print(json.dumps(sorted(roots)))
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert "service" in loaded
    assert loaded.isdisjoint(NOT_SERVING + ("strm_cli",)), sorted(loaded & set(NOT_SERVING + ("strm_cli",)))


def test_strm_help_is_light():
    """`strm --help` lists every command and loads neither torch nor the data libraries."""
    script = textwrap.dedent("""
        import contextlib, io, json, sys
        from strm_cli.main import main
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):
            main(["--help"])
        print(json.dumps({"help": buf.getvalue(), "modules": sorted({m.partition(".")[0] for m in sys.modules})}))
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    for command in ("smoke", "export", "simulate", "dataset", "train", "evaluate", "serve", "models", "stream",
                    "localize", "demo"):
        assert command in got["help"]
    assert set(got["modules"]).isdisjoint(NOT_SERVING), sorted(set(got["modules"]) & set(NOT_SERVING))


def test_python_m_strm_cli_is_the_strm_command():
    out = subprocess.run([sys.executable, "-m", "strm_cli", "--version"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("strm ")


@pytest.mark.parametrize("command", ["smoke", "export", "simulate", "dataset", "train", "evaluate", "serve",
                                     "models", "stream", "localize", "demo"])
def test_every_subcommand_has_help(command, capsys):
    from strm_cli.main import main

    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: strm " + command in capsys.readouterr().out


@pytest.mark.parametrize("blocked, argv, extra", [
    ("torch", ["smoke", "--out", "{tmp}/b", "--frames", "1"], "train"),
    ("h5py", ["dataset", "build", "{tmp}/region", "{tmp}/drive", "--out", "{tmp}/d.h5"], "data"),
])
def test_a_missing_extra_is_named(tmp_path, blocked, argv, extra):
    """Without an extra's package, a command says which extra to install instead of a traceback."""
    argv = [a.format(tmp=tmp_path) for a in argv]
    script = textwrap.dedent(f"""
        import sys
        sys.modules[{blocked!r}] = None  # as if not installed: `import {blocked}` raises ModuleNotFoundError
        from strm_cli.main import main
        sys.exit(main({argv!r}))
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"needs {blocked}" in out.stderr and f"pip install 'strm[{extra}]'" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
