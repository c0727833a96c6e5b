"""The wire contract's one Python package: strm-protos (protos/), generated when it is built.

The installed copy must match protos/strm/v1 (else: `make venv` reinstalls it), the build hook
(protos/setup.py) must generate and rewrite the code into the wheel, the client must run without
grpcio-tools, and the service and the client must share one set of modules and descriptors.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import shutil
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import pytest

import strm_protos
from strm_protos import localizer_pb2, localizer_pb2_grpc, model_registry_pb2, model_registry_pb2_grpc

pytestmark = pytest.mark.e2e  # pip builds the protos wheel

ROOT = Path(__file__).resolve().parents[2]
PROTOS = ROOT / "protos"
GENERATED = ("localizer_pb2", "localizer_pb2_grpc", "model_registry_pb2", "model_registry_pb2_grpc")


def test_the_installed_protos_are_the_sources():
    installed = strm_protos.proto_root()
    sources = sorted(p.relative_to(PROTOS).as_posix() for p in (PROTOS / "strm" / "v1").glob("*.proto"))
    assert sources == sorted(strm_protos.PROTO_FILES)
    for name in sources:
        assert (installed / name).read_bytes() == (PROTOS / name).read_bytes(), (
            f"the installed strm-protos was built from another {name}: reinstall it (`make venv`, "
            "or `pip install ./protos`)")
    assert localizer_pb2.DESCRIPTOR.package == "strm.v1"
    assert localizer_pb2.DESCRIPTOR.name == "strm/v1/localizer.proto"
    assert set(localizer_pb2.DESCRIPTOR.services_by_name) == {"Localizer"}
    assert set(model_registry_pb2.DESCRIPTOR.services_by_name["ModelRegistry"].methods_by_name) == {
        "UploadModel", "ListModels", "GetModel", "ResolveRegion", "SetAlias", "DeleteModel"}
    for module in (localizer_pb2_grpc, model_registry_pb2_grpc):
        text = Path(module.__file__).read_text()
        assert "from strm.v1" not in text and "from . import" in text  # strm.v1 would collide with `strm`


def test_nothing_generated_is_committed():
    # tracked, or not ignored (what a commit could take): never a generated module, even after an editable build
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "protos", "service",
                            "clients/python"], capture_output=True, text=True, cwd=ROOT, check=True).stdout.split()
    assert not [p for p in files if "_pb2" in p or "_generated" in p or p.startswith("protos/strm_protos/proto/")]
    assert "protos/strm_protos/__init__.py" in files and "protos/setup.py" in files


def _wheel_from(src: Path, out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "-w", str(out), str(src)], check=True, capture_output=True, text=True)
    (wheel,) = out.glob("strm_protos-*.whl")
    return wheel


def test_the_build_generates_the_code_into_the_wheel(tmp_path):
    import grpc_tools  # noqa: F401  (dev: the build runs with this venv's grpcio-tools)

    src = tmp_path / "protos"
    shutil.copytree(PROTOS, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "*_pb2*", "proto",
                                                               "__pycache__"))
    proto = src / "strm" / "v1" / "localizer.proto"  # the wheel is generated from these very files
    proto.write_text(proto.read_text().replace("bool want_gmp = 7;", "bool want_gmp = 7;\n  string note = 99;"))
    wheel = _wheel_from(src, tmp_path / "dist")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())

        def read(name: str) -> str:
            return z.read(name).decode()

        assert {f"strm_protos/{m}.py" for m in GENERATED} <= names
        assert {"strm_protos/localizer_pb2.pyi", "strm_protos/py.typed", "strm_protos/__init__.py"} <= names
        assert {f"strm_protos/proto/{name}" for name in strm_protos.PROTO_FILES} <= names
        assert "note" in read("strm_protos/localizer_pb2.pyi")
        assert read("strm_protos/proto/strm/v1/localizer.proto") == proto.read_text()
        for m in GENERATED:
            assert "from strm.v1" not in read(f"strm_protos/{m}.py")
        assert "from . import localizer_pb2 as" in read("strm_protos/localizer_pb2_grpc.py")
        (meta,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        requires = [line.split(":", 1)[1].strip() for line in read(meta).splitlines()
                    if line.startswith("Requires-Dist:")]
    # the generated _grpc modules refuse a grpcio older than the grpcio-tools that wrote them
    assert f"grpcio<2,>={md.version('grpcio-tools')}" in requires
    assert any(r.startswith("protobuf") for r in requires) and not any("grpcio-tools" in r for r in requires)
    assert not list(src.glob("strm_protos/*_pb2*")), "a non-editable build writes nothing into the sources"


_CLIENT_ONLY = r"""
import importlib.abc, sys

class NoGrpcTools(importlib.abc.MetaPathFinder):  # as where grpcio-tools is not installed
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "grpc_tools":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, NoGrpcTools())
import grpc
import strm_client, strm_client.aio
from strm_protos import localizer_pb2, localizer_pb2_grpc, model_registry_pb2, model_registry_pb2_grpc
from strm_client import Client

stub = localizer_pb2_grpc.LocalizerStub(grpc.insecure_channel("127.0.0.1:9"))
msg = localizer_pb2.StreamLocalizeRequest()
assert msg.DESCRIPTOR.full_name == "strm.v1.StreamLocalizeRequest"
assert "grpc_tools" not in sys.modules, sorted(m for m in sys.modules if "grpc_tools" in m)
print("ok")
"""

_PLAIN = r"""
import sys
import strm_client, strm_client.aio
from strm_protos import localizer_pb2_grpc, model_registry_pb2_grpc
# grpc itself imports grpc_tools' package as a shim (grpc.tools) where it is installed; protoc, never
print(sorted(m for m in sys.modules if m.startswith("grpc_tools.")))
"""


def test_the_client_needs_no_grpc_tools():
    out = subprocess.run([sys.executable, "-c", _CLIENT_ONLY], capture_output=True, text=True, cwd=ROOT / "tests")
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    out = subprocess.run([sys.executable, "-c", _PLAIN], capture_output=True, text=True, cwd=ROOT / "tests")
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
    for dist in ("strm-client", "strm-protos", "strm"):
        requires = md.requires(dist) or []
        assert not [r for r in requires if r.startswith("grpcio-tools") and "extra ==" not in r], (dist, requires)
    assert any(r.startswith("strm-protos") for r in md.requires("strm-client"))
    assert any(r.startswith("strm-protos") for r in md.requires("strm"))


def _pb2_modules_of(package: str) -> dict[str, types.ModuleType]:
    """Every *_pb2 / *_pb2_grpc module that a module of `package` holds as an attribute."""
    found = {}
    for name, module in list(sys.modules.items()):
        if module is None or not (name == package or name.startswith(package + ".")):
            continue
        for attr in vars(module).values():
            if isinstance(attr, types.ModuleType) and attr.__name__.rsplit(".", 1)[-1].endswith(("_pb2", "_pb2_grpc")):
                found[f"{name}:{attr.__name__}"] = attr
    return found


def test_the_service_and_the_client_share_one_contract():
    from google.protobuf import descriptor_pool

    importlib.import_module("service.grpc_api")
    importlib.import_module("strm_client")
    importlib.import_module("strm_client.aio")
    service_side, client_side = _pb2_modules_of("service"), _pb2_modules_of("strm_client")
    assert service_side and client_side
    ours = {m.__name__ for m in (*service_side.values(), *client_side.values())
            if m.__name__.rsplit(".", 1)[-1].startswith(("localizer", "model_registry"))}
    assert ours == {f"strm_protos.{m}" for m in GENERATED}  # one module each, from strm_protos
    assert {m.__name__ for m in service_side.values()} & {m.__name__ for m in client_side.values()} >= {
        "strm_protos.localizer_pb2", "strm_protos.localizer_pb2_grpc"}
    assert not [n for n in sys.modules if n.endswith(("localizer_pb2", "model_registry_pb2"))
                and not n.startswith("strm_protos.")]
    pool = descriptor_pool.Default()
    assert pool.FindFileByName("strm/v1/localizer.proto") is localizer_pb2.DESCRIPTOR
    assert pool.FindFileByName("strm/v1/model_registry.proto") is model_registry_pb2.DESCRIPTOR
