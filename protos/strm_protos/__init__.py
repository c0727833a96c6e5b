"""The strm wire contract (proto package `strm.v1`) as Python modules.

    from strm_protos import localizer_pb2, localizer_pb2_grpc, model_registry_pb2, model_registry_pb2_grpc

The modules are generated from `protos/strm/v1/*.proto` once, when this distribution is built
(protos/setup.py runs grpcio-tools' protoc from its build_py step), and are never committed:
importing them needs grpcio and protobuf only. The service and strm-client both import them from
here, so one process holds one copy of each descriptor.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["PROTO_FILES", "descriptor_set", "proto_root"]

# Relative to proto_root(), as protoc and grpc reflection name them.
PROTO_FILES = ("strm/v1/localizer.proto", "strm/v1/model_registry.proto")


def proto_root() -> Path:
    """The folder holding `strm/v1/*.proto`: the copy an installed wheel carries, else the source tree's."""
    here = Path(__file__).resolve().parent
    for root in (here / "proto", here.parent):
        if all((root / name).is_file() for name in PROTO_FILES):
            return root
    raise FileNotFoundError(f"no {PROTO_FILES} under {here / 'proto'} or {here.parent}")


def descriptor_set() -> bytes:
    """The serialized google.protobuf.FileDescriptorSet of the strm.v1 files and their imports, with
    their comments (source info) and json names, as protoc wrote it when this distribution was built."""
    return (Path(__file__).resolve().parent / "descriptors.binpb").read_bytes()
