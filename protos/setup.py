"""Build hook of strm-protos: the Python code of `strm/v1/*.proto` is generated into the build.

`build_py` runs grpcio-tools' protoc (a build requirement, see pyproject.toml) over the .proto
files, writes `*_pb2.py`, `*_pb2.pyi` and `*_pb2_grpc.py` into the `strm_protos` package and
copies the .proto files to `strm_protos/proto/` (strm_protos.proto_root()). Nothing generated is
committed. An editable install generates into the source folder `strm_protos/` (git-ignored).

One mechanical step follows protoc: the proto package `strm.v1` makes the generated code import
`strm.v1.*_pb2`, which collides with the `strm` Python package, so those lines are rewritten to
relative imports inside `strm_protos` (what protoletariat does).

The wheel's dependencies are grpcio and protobuf no older than this grpcio-tools' generated code
needs: `*_pb2_grpc.py` refuses a grpcio older than the grpcio-tools that wrote it, and `*_pb2.py`
a protobuf runtime older than its protoc.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from importlib.metadata import PackageNotFoundError, requires, version
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PACKAGE = "strm_protos"
PROTO_DIR = Path("strm") / "v1"
GENERATED = ("*_pb2.py", "*_pb2.pyi", "*_pb2_grpc.py")
DESCRIPTOR_SET = "descriptors.binpb"  # every file with its imports, comments (source info) and json names: reflection serves it
_IMPORT_RE = re.compile(r"^from strm\.v1 import (\w+_pb2)", re.MULTILINE)
# Used where grpcio-tools is absent (metadata of an sdist built without it); same bounds as before.
FLOORS = {"grpcio": "grpcio>=1.66,<2", "protobuf": "protobuf>=5.27,<8"}


def proto_files(root: Path = HERE) -> list[Path]:
    """The .proto files, relative to root (as protoc names them)."""
    return sorted(p.relative_to(root) for p in (root / PROTO_DIR).glob("*.proto"))


def generate(out: Path, root: Path = HERE) -> list[Path]:
    """Compile root/strm/v1/*.proto into the package folder `out`; returns the files written."""
    import grpc_tools
    from grpc_tools import protoc

    protos = proto_files(root)
    if not protos:
        raise FileNotFoundError(f"no .proto files under {root / PROTO_DIR}")
    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    out.mkdir(parents=True, exist_ok=True)
    for pattern in GENERATED:  # a removed .proto leaves nothing behind
        for stale in out.glob(pattern):
            stale.unlink()
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        rc = protoc.main(["grpc_tools.protoc", f"-I{root}", f"-I{include}", f"--python_out={tmp}",
                          f"--pyi_out={tmp}", f"--grpc_python_out={tmp}", f"--descriptor_set_out={out / DESCRIPTOR_SET}",
                          "--include_imports", "--include_source_info", *map(str, protos)])
        if rc != 0:
            raise RuntimeError(f"protoc failed ({rc}) on {root / PROTO_DIR}")
        written.append(out / DESCRIPTOR_SET)
        for path in sorted((Path(tmp) / PROTO_DIR).iterdir()):
            target = out / path.name
            target.write_text(_IMPORT_RE.sub(r"from . import \1", path.read_text()))
            written.append(target)
    return written


def copy_protos(out: Path, root: Path = HERE) -> list[Path]:
    """The .proto files into out/proto/strm/v1 (the wheel's copy, for reflection and other languages)."""
    dest = out / "proto"
    shutil.rmtree(dest, ignore_errors=True)
    written = []
    for rel in proto_files(root):
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        written.append(Path(shutil.copyfile(root / rel, dest / rel)))
    return written


def runtime_requirements() -> list[str]:
    """grpcio and protobuf, no older than the generated code needs (the floors of this grpcio-tools)."""
    try:
        tools = version("grpcio-tools")
    except PackageNotFoundError:
        return list(FLOORS.values())
    reqs = dict(FLOORS, grpcio=f"grpcio>={tools},<2")
    for req in requires("grpcio-tools") or []:
        spec = req.split(";")[0].strip()
        if re.match(r"protobuf\b", spec, re.I):
            reqs["protobuf"] = spec  # grpcio-tools requires the protobuf runtime its protoc generates for
    return list(reqs.values())


class BuildPyWithProtos(build_py):
    """build_py, then protoc into the build folder (or the source folder for an editable install)."""

    def run(self):
        super().run()
        if self.editable_mode:
            self._protos = generate(HERE / PACKAGE)
        else:
            out = Path(self.build_lib) / PACKAGE
            self._protos = generate(out) + copy_protos(out)

    def get_outputs(self, include_bytecode=1):
        return list(super().get_outputs(include_bytecode)) + [str(p) for p in getattr(self, "_protos", [])]


setup(cmdclass={"build_py": BuildPyWithProtos}, install_requires=runtime_requirements())
