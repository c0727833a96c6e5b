"""docs/architecture.md names functions that exist: every file and name its frame-path table cites.

A row's module column reads like "`service/core.py` `submit` → `service/admission.py` `InflightQuota`":
a path sets the file the names after it belong to (a directory such as `strm/runtime`, a package
whose modules the names may be in), and a name is a function, class, `Class.method` or method of it.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "architecture.md"
NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def _defined(path: Path) -> set[str]:
    """Top-level functions, classes and assignments of a module, and for what each class defines both
    `Class.member` and the bare `member` (the table cites `submit` in the file of `ServiceCore.submit`)."""
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    names |= {f"{node.name}.{item.name}", item.name}
                elif isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                    names |= {f"{node.name}.{item.target.id}", item.target.id}
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {t.id for t in targets if isinstance(t, ast.Name)}
    return names


def _frame_path_rows() -> list[tuple[str, str]]:
    """(hop number, module column) of each row of the frame-path table."""
    text = DOC.read_text()
    section = text.split("## The path of one frame", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and re.match(r"^\d+[a-z]?$", cells[0]):
            rows.append((cells[0], cells[2]))
    return rows


def _citations(column: str) -> list[tuple[Path, str | None]]:
    """(file or package directory, name or None for the path itself) for each backticked token."""
    cited: list[tuple[Path, str | None]] = []
    here: Path | None = None
    package: Path | None = None
    for token in re.findall(r"`([^`]+)`", column):
        if token.endswith(".py") or "/" in token:
            path = REPO / token
            if not path.exists() and package is not None:
                path = package / token  # `buffer.py` after `strm/runtime`
            cited.append((path, None))
            if path.is_dir():
                package, here = path, None
            else:
                here, package = path, path.parent
        elif NAME.match(token):
            cited.append((here or package or REPO, token))
    return cited


ROWS = _frame_path_rows()


def test_the_table_is_there():
    assert len(ROWS) >= 10, "docs/architecture.md lost its frame-path table"


@pytest.mark.parametrize(("hop", "column"), ROWS, ids=[hop for hop, _ in ROWS])
def test_each_name_the_frame_path_cites_exists(hop: str, column: str):
    cited = _citations(column)
    assert cited, f"hop {hop} names no module"
    for where, name in cited:
        assert where.exists(), f"hop {hop}: {where.relative_to(REPO)} does not exist"
        if name is None:
            continue
        # The name is in the file cited before it, or else in another module of its package (a hop
        # such as "`Batcher._run` → `FramePipeline.__call__`" names the next module's entry point).
        files = [where] if where.is_file() else []
        files += sorted(p for p in (where if where.is_dir() else where.parent).glob("*.py") if p != where)
        assert any(name in _defined(f) for f in files), (
            f"hop {hop}: `{name}` is not defined in {where.relative_to(REPO)} or its package")


def test_the_frame_path_runs_through_at_most_eight_files():
    """The files the hops run in (those a row cites outside its brackets, which name what a hop calls
    there): a newcomer reads at most eight, and the prose under the table names the same, in order."""
    files: list[Path] = []
    for _, column in ROWS:
        outside = column
        while re.search(r"\([^()]*\)", outside):
            outside = re.sub(r"\([^()]*\)", "", outside)
        for path, name in _citations(outside):
            if name is None and path not in files:
                files.append(path)
    assert len(files) <= 8, [str(f.relative_to(REPO)) for f in files]
    prose = DOC.read_text().split("To follow a frame, read eight files", 1)[1].split(". ", 1)[0]
    assert [REPO / p for p in re.findall(r"`([^`]+\.py)`", prose)] == files
