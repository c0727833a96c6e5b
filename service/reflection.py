"""gRPC server reflection, as `grpc.reflection.v1` and the older `grpc.reflection.v1alpha`.

grpcio-reflection serves only v1alpha, and from descriptors without their comments; newer grpcurl,
Postman and grpcui ask for v1 first, and `grpcurl describe` shows a method's documentation only
when the served descriptors carry it. The two versions are the same messages under two package
names, so one servicer answers both (the v1alpha messages parse and serialise v1's bytes). It serves
the FileDescriptorProtos protoc wrote when strm-protos was built (`strm_protos.descriptor_set()`:
comments and json names included), and, for the other services it lists (health, reflection), the
descriptors the process has of them.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterable

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool
from grpc_reflection.v1alpha import reflection_pb2 as rpb

__all__ = ["SERVICE_NAMES", "add_reflection"]

SERVICE_NAMES = ("grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection")


class Descriptors:
    """FileDescriptorProtos by file name, and which file defines each fully qualified symbol."""

    def __init__(self, descriptor_set: bytes, service_names: Iterable[str]):
        self.files: dict[str, descriptor_pb2.FileDescriptorProto] = {}
        fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
        for fdp in fds.file:
            self.files[fdp.name] = fdp
        pool = descriptor_pool.Default()
        for name in service_names:  # the services the process knows of but the set does not hold
            try:
                self._add_from_pool(pool.FindServiceByName(name).file)
            except KeyError:
                continue
        self.symbols: dict[str, str] = {}
        for fdp in self.files.values():
            prefix = f"{fdp.package}." if fdp.package else ""
            for service in fdp.service:
                self.symbols[prefix + service.name] = fdp.name
                for method in service.method:
                    self.symbols[f"{prefix}{service.name}.{method.name}"] = fdp.name
            for message in fdp.message_type:
                self._messages(prefix, message, fdp.name)
            for enum in fdp.enum_type:
                self.symbols[prefix + enum.name] = fdp.name

    def _add_from_pool(self, file_descriptor) -> None:
        if file_descriptor.name in self.files:
            return
        fdp = descriptor_pb2.FileDescriptorProto()
        file_descriptor.CopyToProto(fdp)
        self.files[fdp.name] = fdp
        for dependency in file_descriptor.dependencies:
            self._add_from_pool(dependency)

    def _messages(self, prefix: str, message, file_name: str) -> None:
        full = prefix + message.name
        self.symbols[full] = file_name
        for nested in message.nested_type:
            self._messages(full + ".", nested, file_name)
        for enum in message.enum_type:
            self.symbols[f"{full}.{enum.name}"] = file_name

    def with_dependencies(self, file_name: str) -> list[bytes]:
        out, seen, todo = [], set(), [file_name]
        while todo:
            name = todo.pop()
            if name in seen or name not in self.files:
                continue
            seen.add(name)
            out.append(self.files[name].SerializeToString())
            todo.extend(self.files[name].dependency)
        return out


class ReflectionServicer:
    def __init__(self, descriptors: Descriptors, service_names: Iterable[str]):
        self.descriptors = descriptors
        self.service_names = sorted(set(service_names))

    async def ServerReflectionInfo(self, requests: AsyncIterator, context) -> AsyncIterator:
        async for request in requests:
            yield self._answer(request)

    def _answer(self, request: rpb.ServerReflectionRequest) -> rpb.ServerReflectionResponse:
        d = self.descriptors
        kind = request.WhichOneof("message_request")
        file_name = None
        if kind == "list_services":
            return rpb.ServerReflectionResponse(original_request=request, list_services_response=rpb.ListServiceResponse(
                service=[rpb.ServiceResponse(name=name) for name in self.service_names]))
        if kind == "file_by_filename":
            file_name = request.file_by_filename if request.file_by_filename in d.files else None
        elif kind == "file_containing_symbol":
            file_name = d.symbols.get(request.file_containing_symbol)
        if file_name is None:
            return rpb.ServerReflectionResponse(original_request=request, error_response=rpb.ErrorResponse(
                error_code=grpc.StatusCode.NOT_FOUND.value[0], error_message="not found"))
        return rpb.ServerReflectionResponse(original_request=request, file_descriptor_response=rpb.FileDescriptorResponse(
            file_descriptor_proto=d.with_dependencies(file_name)))


def add_reflection(server, service_names: Iterable[str], descriptor_set: bytes) -> None:
    """Serve reflection, both versions, for `service_names` (and reflection itself) on `server`."""
    names = [*service_names, *SERVICE_NAMES]
    servicer = ReflectionServicer(Descriptors(descriptor_set, names), names)
    for service in SERVICE_NAMES:
        handler = grpc.stream_stream_rpc_method_handler(
            servicer.ServerReflectionInfo, request_deserializer=rpb.ServerReflectionRequest.FromString,
            response_serializer=rpb.ServerReflectionResponse.SerializeToString)
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service, {"ServerReflectionInfo": handler}),))
