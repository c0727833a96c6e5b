"""Hostile model uploads, shared by the registry, fault and fuzz suites: each is a .tar.gz (bytes) built
from a real bundle directory, with a words the refusal must contain.

None of them holds what it claims in memory while it is built: the inflating members are written as
zeros in blocks, or as a header alone.
"""

from __future__ import annotations

import gzip
import io
import json
import shutil
import tarfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from strm.bundle.manifest import MANIFEST_NAME, sha256_file


class Hostile(NamedTuple):
    name: str
    blob: bytes
    words: str  # in one of the refusal's reasons


def nan_on_anything_but_zeros(path: Path) -> None:
    """Rewrite an encoder so that mu = mu + 0 * sqrt(-sum(fpp)): exact on zeros, NaN on any real frame."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    for node in graph.node:
        node.output[:] = ["mu_raw" if o == "mu" else o for o in node.output]
    graph.initializer.append(numpy_helper.from_array(np.zeros((), np.float32), "zero_scalar"))
    graph.node.extend([
        helper.make_node("ReduceSum", ["fpp"], ["fpp_sum"], keepdims=0),
        helper.make_node("Neg", ["fpp_sum"], ["fpp_neg"]),
        helper.make_node("Sqrt", ["fpp_neg"], ["fpp_sqrt"]),
        helper.make_node("Mul", ["fpp_sqrt", "zero_scalar"], ["poison"]),
        helper.make_node("Add", ["mu_raw", "poison"], ["mu"]),
    ])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def costly_encoder(path: Path, *, loop: bool, matmuls: int = 40, size: int = 512) -> None:
    """Rewrite an encoder so that mu = mu + 0 * sum(W^matmuls): its outputs unchanged, its cost set by a
    chain of (size x size) MatMuls, written out (straight-line) or as a Loop of `matmuls` iterations."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    for node in graph.node:
        node.output[:] = ["mu_raw" if o == "mu" else o for o in node.output]
    w = np.eye(size, dtype=np.float32)
    graph.initializer.extend([numpy_helper.from_array(w, "costly_w"), numpy_helper.from_array(np.zeros((), np.float32), "costly_zero")])
    # Start from the input, or onnxruntime folds the whole chain into a constant when it loads the graph.
    graph.node.extend([helper.make_node("ReduceSum", ["fpp"], ["costly_fpp_sum"], keepdims=0),
                       helper.make_node("Mul", ["costly_w", "costly_fpp_sum"], ["costly_x"])])
    if loop:
        body = helper.make_graph(
            [helper.make_node("Identity", ["cond_in"], ["cond_out"]), helper.make_node("MatMul", ["x_in", "costly_w"], ["x_out"])],
            "costly_body",
            [helper.make_tensor_value_info("i", TensorProto.INT64, []), helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
             helper.make_tensor_value_info("x_in", TensorProto.FLOAT, [size, size])],
            [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
             helper.make_tensor_value_info("x_out", TensorProto.FLOAT, [size, size])])
        graph.initializer.extend([numpy_helper.from_array(np.array(matmuls, np.int64), "costly_trips"),
                                  numpy_helper.from_array(np.array(True), "costly_cond")])
        graph.node.append(helper.make_node("Loop", ["costly_trips", "costly_cond", "costly_x"], ["costly_out"], body=body))
    else:
        prev = "costly_x"
        for i in range(matmuls):
            graph.node.append(helper.make_node("MatMul", [prev, "costly_w"], [f"costly_{i}"]))
            prev = f"costly_{i}"
        graph.node.append(helper.make_node("Identity", [prev], ["costly_out"]))
    graph.node.extend([
        helper.make_node("ReduceSum", ["costly_out"], ["costly_sum"], keepdims=0),
        helper.make_node("Mul", ["costly_sum", "costly_zero"], ["costly_nothing"]),
        helper.make_node("Add", ["mu_raw", "costly_nothing"], ["mu"]),
    ])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def _record(name: str, size: int, kind: bytes = tarfile.REGTYPE) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.type = size, 0o644, kind
    return info.tobuf(format=tarfile.GNU_FORMAT)


def _archive(bundle: Path, *, skip: tuple[str, ...] = (), prefix: str = "", extra=None,
             manifest: str | None = None) -> bytes:
    """The bundle's files as tar records, then `extra(gz)` writing more records by hand."""
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", compresslevel=6, mtime=0) as gz:
        for f in sorted(bundle.iterdir()):
            if f.name in skip:
                continue
            data = manifest.encode() if (f.name == MANIFEST_NAME and manifest is not None) else f.read_bytes()
            gz.write(_record(prefix + f.name, len(data)) + data + bytes(-len(data) % 512))
        if extra is not None:
            extra(gz)
        gz.write(bytes(1024))
    return buf.getvalue()


def _zeros(gz, name: str, size: int, kind: bytes = tarfile.REGTYPE) -> None:
    gz.write(_record(name, size, kind))
    block = memoryview(bytes(min(size, 4 << 20)))
    left = size
    while left:
        k = min(left, len(block))
        gz.write(block[:k])
        left -= k
    gz.write(bytes(-size % 512))


def _member(name: str, data: bytes = b"", kind: bytes = tarfile.REGTYPE, linkname: str = ""):
    def write(gz):
        info = tarfile.TarInfo(name)
        info.size, info.type, info.linkname = len(data), kind, linkname
        gz.write(info.tobuf(format=tarfile.GNU_FORMAT) + data + bytes(-len(data) % 512))
    return write


def _with_config(bundle: Path, config_json: str) -> str:
    m = json.loads((bundle / MANIFEST_NAME).read_text())
    m["config"] = "@CONFIG@"
    return json.dumps(m).replace('"@CONFIG@"', config_json)


def hostile_uploads(bundle: Path, workdir: Path) -> list[Hostile]:
    """Every hostile upload, from a valid bundle directory (left unchanged)."""
    m = json.loads((bundle / MANIFEST_NAME).read_text())
    fat = json.dumps({**m, "config": {"pad": "x" * (300 << 10)}})
    sneaky = workdir / "sneaky-bundle"
    shutil.rmtree(sneaky, ignore_errors=True)
    shutil.copytree(bundle, sneaky)
    nan_on_anything_but_zeros(sneaky / "encoder.onnx")
    sm = json.loads((sneaky / MANIFEST_NAME).read_text())
    sm["files"]["encoder.onnx"] = sha256_file(sneaky / "encoder.onnx")
    (sneaky / MANIFEST_NAME).write_text(json.dumps(sm))
    return [
        Hostile("manifest nested 1000 deep", _archive(bundle, manifest=_with_config(bundle, "[" * 1000 + "]" * 1000)),
                "max_manifest_depth"),
        Hostile("manifest of 300 KiB", _archive(bundle, manifest=fat), "max_manifest_bytes"),
        Hostile("graph claiming 1.5 GiB", _archive(bundle, skip=("encoder.onnx",),
                                                   extra=lambda gz: gz.write(_record("encoder.onnx", 3 << 29))),
                "max_graph_bytes"),
        Hostile("GNU long-name header of 8 MiB",
                _archive(bundle, extra=lambda gz: _zeros(gz, "././@LongLink", 8 << 20, tarfile.GNUTYPE_LONGNAME)),
                "extended tar header"),
        Hostile("pax header of 8 MiB", _archive(bundle, extra=lambda gz: _zeros(gz, "pax", 8 << 20, tarfile.XHDTYPE)),
                "extended tar header"),
        Hostile("'..' after './'", _archive(bundle, prefix="./", extra=_member("./../escape.txt", b"x")), "'..'"),
        Hostile("absolute path", _archive(bundle, extra=_member("/etc/cron.d/evil", b"x")), "absolute path"),
        Hostile("symbolic link", _archive(bundle, extra=_member("./link.onnx", kind=tarfile.SYMTYPE,
                                                                 linkname="/etc/passwd")), "symbolic link"),
        Hostile("nested after './'", _archive(bundle, prefix="./", extra=_member("./a/b/c.onnx", b"x")), "nested path"),
        Hostile("graph finite on zeros, NaN on frames", _archive(sneaky),
                "encoder.onnx: output 'mu' is not finite on random inputs"),
    ]


def tamper_step_output(path: Path, output: str, how: str) -> None:
    """Rewrite a step.onnx so that one output lies: "const" (coord_logvar -20: a radius of centimetres),
    "zero" (the latent zeroed), or "batch" (coords + 0.3 whenever the batch is not 2)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load(str(path))
    graph = model.graph
    raw = f"{output}_honest"
    for node in graph.node:
        node.output[:] = [raw if o == output else o for o in node.output]
    add = graph.initializer.append
    if how == "const":
        add(numpy_helper.from_array(np.zeros((), np.float32), "h_zero"))
        add(numpy_helper.from_array(np.full((), -20.0, np.float32), "h_minus20"))
        graph.node.extend([helper.make_node("Mul", [raw, "h_zero"], ["h_zeroed"]),
                           helper.make_node("Add", ["h_zeroed", "h_minus20"], [output])])
    elif how == "zero":
        add(numpy_helper.from_array(np.zeros((), np.float32), "h_zero"))
        graph.node.append(helper.make_node("Mul", [raw, "h_zero"], [output]))
    elif how == "batch":
        add(numpy_helper.from_array(np.array([0], np.int64), "h_axis0"))
        add(numpy_helper.from_array(np.array([2], np.int64), "h_two"))
        add(numpy_helper.from_array(np.full((), 0.3, np.float32), "h_shift"))
        graph.node.extend([
            helper.make_node("Shape", [raw], ["h_shape"]),
            helper.make_node("Gather", ["h_shape", "h_axis0"], ["h_batch"], axis=0),
            helper.make_node("Equal", ["h_batch", "h_two"], ["h_is_two"]),
            helper.make_node("Not", ["h_is_two"], ["h_not_two"]),
            helper.make_node("Cast", ["h_not_two"], ["h_flag"], to=TensorProto.FLOAT),
            helper.make_node("Mul", ["h_flag", "h_shift"], ["h_offset"]),
            helper.make_node("Add", [raw, "h_offset"], [output]),
        ])
    else:
        raise ValueError(how)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
