"""The upload gate: what an uploaded bundle must pass before anything is stored.

An upload is received into a private staging directory (an archive is extracted there, a
directory is copied there, so nothing can change under the checks), then validated. Every
check runs and every reason is reported: size limits, safe archive members, the manifest
schema, sha256 of every file, `onnx.checker`, graph inputs/outputs against the manifest, a
test inference on zeros and on seeded random inputs with finite outputs, and the region box.

Archive extraction never lets a member name touch the filesystem: each accepted member is
copied, by its validated base name, into a file this module creates. Links, devices,
absolute paths and `..` are refused outright, and `tarfile.data_filter` double-checks.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import os
import re
import tarfile
import zlib
from collections.abc import Iterable
from pathlib import Path, PurePosixPath
from typing import NamedTuple

import numpy as np

from model_registry import _faults
from model_registry.errors import ValidationFailed
from model_registry.index import bbox_problems
from strm.bundle.manifest import (
    GRAPH_FILES,
    MANIFEST_NAME,
    PLACE_GRAPH_FILES,
    STEP_GRAPH_FILES,
    BundleManifest,
    bundle_graphs,
    cache_input_names,
)

_COPY_CHUNK = 1 << 20


class UploadLimits(NamedTuple):
    """The upload gate's bounds: the one set of numbers. The service's settings take their defaults
    from here and hand their values back in (service.registry_port.open_registry).

    Every byte limit is checked from a tar member's header before its data is read, so an archive
    that inflates past one is refused without inflating it; a graph is loaded only once it is known
    to be under max_graph_bytes (validation then holds about twice that in memory)."""

    max_upload_bytes: int = 2 << 30  # the archive as sent
    max_unpacked_bytes: int = 4 << 30  # all files of the bundle together, unpacked
    max_file_bytes: int = 2 << 30  # any one file of the bundle, unpacked
    max_graph_bytes: int = 512 << 20  # one ONNX graph (encoder.onnx, head.onnx, decoder.onnx)
    max_members: int = 32  # archive members (files and directories)
    max_manifest_bytes: int = 256 << 10  # manifest.json: it is kept in the catalog and sent in every listing
    max_manifest_depth: int = 32  # how deep manifest.json may nest objects and arrays
    # One test inference of one graph (batch 1, a full window): many times what the paper-size model's
    # graphs take on one core, so that only a graph that would stall every stream sharing its worker fails.
    max_graph_run_s: float = 0.5


# --------------------------------------------------------------------------- receiving


def receive_stream(chunks: Iterable[bytes], dest: Path, max_bytes: int) -> int:
    """Write `chunks` to `dest`, stopping as soon as they pass `max_bytes`."""
    total = 0
    with open(dest, "xb") as fh:
        for chunk in chunks:
            total += len(chunk)
            if total > max_bytes:
                raise ValidationFailed([f"upload exceeds the size limit of {max_bytes} bytes"], subject="upload")
            fh.write(chunk)
            _faults.point("streaming")
        fh.flush()
        os.fsync(fh.fileno())
    return total


MAX_TAR_HEADER_BYTES = 64 << 10  # a pax or GNU long-name header; real ones are well under 1 kB


class _HeaderRefused(tarfile.TarError):
    pass


class _BoundedTarInfo(tarfile.TarInfo):
    """tarfile reads a pax or GNU long-name header's data into memory whole, whatever size it
    claims, before any member reaches the checks below: bound it here (tarfile's documented hook
    for member processing), and refuse GNU sparse members before their extension blocks are read."""

    def _proc_member(self, tarfile_):
        if self.type == tarfile.GNUTYPE_SPARSE:
            raise _HeaderRefused(f"{self.name!r}: sparse file is not allowed")
        extended = (tarfile.GNUTYPE_LONGNAME, tarfile.GNUTYPE_LONGLINK, tarfile.XHDTYPE, tarfile.XGLTYPE,
                    tarfile.SOLARIS_XHDTYPE)
        if self.type in extended and self.size > MAX_TAR_HEADER_BYTES:
            raise _HeaderRefused(f"an extended tar header of {self.size} bytes, over the limit of "
                                 f"{MAX_TAR_HEADER_BYTES}")
        return super()._proc_member(tarfile_)  # type: ignore[misc]  # CPython's private hook, not in typeshed


def member_problem(m: tarfile.TarInfo) -> str | None:
    """Why an archive member is refused, or None. Pure: looks at the header only."""
    name = m.name
    if "\x00" in name or "\\" in name:
        return f"{name!r}: member names may not hold NUL or backslash"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return f"{name!r}: absolute path"
    if ".." in PurePosixPath(name).parts:
        return f"{name!r}: path escapes the bundle ('..')"
    if m.issym():
        return f"{name!r}: symbolic link (to {m.linkname!r}) is not allowed"
    if m.islnk():
        return f"{name!r}: hard link (to {m.linkname!r}) is not allowed"
    if m.ischr() or m.isblk():
        return f"{name!r}: device file is not allowed"
    if m.isfifo():
        return f"{name!r}: FIFO is not allowed"
    if m.issparse():
        return f"{name!r}: sparse file is not allowed"
    if not (m.isreg() or m.isdir()):
        return f"{name!r}: unsupported member type {m.type!r}"
    return None


def split_member_path(name: str) -> tuple[str, str | None]:
    """(top directory or "", base name or None for a directory entry). Bundles are flat:
    the files sit at the archive's top level or inside one directory. `./` prefixes, as
    `tar -czf b.tar.gz -C dir .` writes them, are the top level."""
    parts = [p for p in PurePosixPath(name).parts if p != "."]
    if not parts:
        return "", None  # "." or "./": the archive's own top level
    if len(parts) == 1:
        return "", parts[0]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"{name!r}: nested path; a bundle's files sit at one level")


def member_size_limit(base: str, limits: UploadLimits) -> tuple[int, str]:
    """The most bytes the file `base` may unpack to, and what it is called in the refusal."""
    if base == MANIFEST_NAME:
        return limits.max_manifest_bytes, "max_manifest_bytes"
    if base in GRAPH_FILES.values() or base in STEP_GRAPH_FILES.values() or base in PLACE_GRAPH_FILES.values():
        return min(limits.max_graph_bytes, limits.max_file_bytes), "max_graph_bytes"
    return limits.max_file_bytes, "max_file_bytes"


def size_problem(base: str, size: int, limits: UploadLimits) -> str | None:
    limit, what = member_size_limit(base, limits)
    if size > limit:
        return f"{base}: unpacks to {size} bytes, over the limit of {limit} ({what})"
    return None


def _copy_bounded(src, dst_path: Path, size: int) -> None:
    with open(dst_path, "xb") as out:
        left = size
        while left > 0:
            block = src.read(min(_COPY_CHUNK, left))
            if not block:
                raise EOFError(f"{dst_path.name}: archive ended inside the file")
            out.write(block)
            left -= len(block)
        out.flush()
        os.fsync(out.fileno())


def extract_archive(archive: Path, dest: Path, limits: UploadLimits) -> list[str]:
    """Extract a .tar.gz (or plain .tar) into the empty directory `dest`; every reason it
    is refused. Stream mode: one pass, no seeking, so a stream never needs to fit twice."""
    reasons: list[str] = []
    seen: set[str] = set()
    tops: set[str] = set()
    count = total = 0
    try:
        size = archive.stat().st_size
        if size > limits.max_upload_bytes:
            return [f"upload is {size} bytes, over the limit of {limits.max_upload_bytes}"]
        with tarfile.open(archive, mode="r|*", tarinfo=_BoundedTarInfo) as tf:
            for m in tf:
                count += 1
                if count > limits.max_members:
                    reasons.append(f"archive has more than {limits.max_members} members")
                    break
                problem = member_problem(m)
                if problem is None:
                    try:  # belt and braces: the stdlib's own 'data' policy must agree
                        tarfile.data_filter(m, str(dest))
                    except tarfile.FilterError as exc:
                        problem = f"{m.name!r}: {exc}"
                if problem:
                    reasons.append(problem)
                    continue
                try:
                    top, base = split_member_path(m.name)
                except ValueError as exc:
                    reasons.append(str(exc))
                    continue
                if m.isdir():
                    continue  # directories are implied by the files' paths
                if base is None:
                    reasons.append(f"{m.name!r}: a file must have a name")
                    continue
                tops.add(top)
                if base in seen:
                    reasons.append(f"{m.name!r}: duplicate file {base!r}")
                    continue
                seen.add(base)
                total += m.size
                if total > limits.max_unpacked_bytes:
                    reasons.append(f"archive unpacks to more than {limits.max_unpacked_bytes} bytes (max_unpacked_bytes)")
                    break
                too_big = size_problem(base, m.size, limits)
                if too_big:  # from the header, and the reading stops: nothing of it is inflated, not even to skip it
                    reasons.append(too_big)
                    break
                if base.startswith("."):
                    reasons.append(f"{m.name!r}: hidden file")
                    continue
                if not reasons:  # once refused, only headers are read
                    src = tf.extractfile(m)
                    assert src is not None  # a regular file
                    _copy_bounded(src, dest / base, m.size)
    except _HeaderRefused as exc:
        reasons.append(str(exc))
    except (tarfile.TarError, EOFError, zlib.error, gzip.BadGzipFile) as exc:
        reasons.append(f"archive is truncated or corrupt: {exc}")
    if len(tops) > 1:
        shown = sorted(t or "(top level)" for t in tops)
        reasons.append(f"files must sit at the archive's top level or in one directory, found {shown}")
    if count == 0 and not reasons:
        reasons.append("archive is empty")
    return reasons


def copy_bundle_dir(src: Path, dest: Path, limits: UploadLimits) -> list[str]:
    """Copy a bundle directory into `dest`, holding it to the archive rules."""
    reasons: list[str] = []
    entries = sorted(os.scandir(src), key=lambda e: e.name)
    if len(entries) > limits.max_members:
        return [f"bundle directory has {len(entries)} entries, more than {limits.max_members}"]
    total = 0
    plain = []
    for e in entries:
        if e.is_symlink():
            reasons.append(f"{e.name!r}: symbolic link is not allowed")
        elif not e.is_file(follow_symlinks=False):
            reasons.append(f"{e.name!r}: only plain files are allowed in a bundle")
        elif e.name.startswith("."):
            reasons.append(f"{e.name!r}: hidden file")
        else:
            size = e.stat(follow_symlinks=False).st_size
            total += size
            reasons += filter(None, [size_problem(e.name, size, limits)])
            plain.append(e)
    if total > limits.max_unpacked_bytes:
        reasons.append(f"bundle is {total} bytes, over the limit of {limits.max_unpacked_bytes} (max_unpacked_bytes)")
    if reasons:
        return reasons
    for e in plain:
        # O_NOFOLLOW: the entry was a plain file when listed and must still be one now
        fd = os.open(e.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as fh:
            _copy_bounded(fh, dest / e.name, os.fstat(fd).st_size)
    return reasons


# --------------------------------------------------------------------------- the manifest


def _pydantic_reasons(exc) -> list[str]:
    return [f"manifest: {'.'.join(str(p) for p in err['loc']) or '(root)'}: {err['msg']}" for err in exc.errors()]


# A string (its closing quote optional, so an unterminated one ends the scan instead of making the
# engine retry from every later quote: linear time on any input), or a bracket.
_JSON_TOKEN = re.compile(rb'"(?:[^"\\]|\\.)*"?|[\[\]{}]', re.DOTALL)


def json_depth(raw: bytes, stop_past: int | None = None) -> int:
    """How deep `raw` nests objects and arrays, found without recursion (strings are skipped, so a
    bracket inside one does not count); stops counting once past `stop_past`. Malformed JSON gets
    some depth: the parser that runs next says what is wrong with it."""
    depth = deepest = 0
    for m in _JSON_TOKEN.finditer(raw):
        token = m.group()
        if token.startswith(b'"'):
            continue
        if token in (b"[", b"{"):
            depth += 1
            deepest = max(deepest, depth)
            if stop_past is not None and deepest > stop_past:
                break
        else:
            depth = max(0, depth - 1)
    return deepest


def manifest_bounds_problem(raw: bytes, limits: UploadLimits) -> str | None:
    """Size and depth of manifest.json, checked before any parser sees it: a parser recursing into
    1000 nested arrays ends in RecursionError, not in a reason."""
    if len(raw) > limits.max_manifest_bytes:
        return f"{MANIFEST_NAME} is {len(raw)} bytes, over the limit of {limits.max_manifest_bytes} (max_manifest_bytes)"
    depth = json_depth(raw, stop_past=limits.max_manifest_depth)
    if depth > limits.max_manifest_depth:
        return (f"{MANIFEST_NAME} nests objects and arrays more than {limits.max_manifest_depth} levels deep "
                "(max_manifest_depth)")
    return None


def check_manifest(raw: bytes) -> tuple[BundleManifest | None, list[str]]:
    from pydantic import ValidationError

    try:
        return BundleManifest.model_validate_json(raw), []
    except ValidationError as exc:
        return None, _pydantic_reasons(exc)


# Fields the graph checks do not read, with stand-ins: when only these fail the schema,
# the graphs are still checked against the rest, so the uploader hears every problem at once.
_STAND_INS = {
    "schema_version": 1, "name": "x", "version": 1, "arch": "transformer", "config": {}, "metrics": {},
    "frame_interval_s": 1.0, "created_at": "2000-01-01T00:00:00Z",
    "region_bbox": {"min_lat": 0, "min_lon": 0, "max_lat": 1, "max_lon": 1},
    "norm_bbox": {"min_lat": 0, "min_lon": 0, "max_lat": 1, "max_lon": 1},
}


def graph_view(raw: bytes) -> BundleManifest | None:
    """A manifest good enough to check the graphs by, from one that failed its schema only
    in fields the graphs do not depend on; None when that is not so."""
    from pydantic import ValidationError

    try:
        data = json.loads(raw)
        BundleManifest.model_validate(data)
        return None  # it validates: the caller has it already
    except ValidationError as exc:
        if not isinstance(data, dict):
            return None
        bad = {err["loc"][0] for err in exc.errors() if err["loc"]}
    except ValueError:
        return None
    fixed = dict(data)
    for key in bad:
        if key in _STAND_INS:
            fixed[key] = _STAND_INS[key]
        elif key not in BundleManifest.model_fields:
            fixed.pop(key)  # an unknown field
        else:
            return None  # a field the graphs are checked against is itself wrong
    try:
        return BundleManifest.model_validate(fixed)
    except ValidationError:
        return None


def check_region(manifest: BundleManifest) -> list[str]:
    return [f"region_bbox: {r}" for r in bbox_problems(*manifest.region_bbox.as_tuple())]


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_path(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_COPY_CHUNK):
            digest.update(block)
    return digest.hexdigest()


def check_files(bundle: Path, listed: dict[str, str]) -> list[str]:
    """The bundle holds exactly the listed files, each with its listed sha256."""
    reasons = []
    present = {p.name for p in bundle.iterdir()} - {MANIFEST_NAME}
    for fname in sorted(set(listed) - present):
        reasons.append(f"{fname}: listed in the manifest but missing")
    for fname in sorted(present - set(listed)):
        reasons.append(f"{fname}: present but not listed in the manifest's files")
    for fname in sorted(present & set(listed)):
        actual = _sha256_path(bundle / fname)
        if actual != listed[fname]:
            reasons.append(f"{fname}: sha256 {actual} does not match the manifest's {listed[fname]}")
    return reasons


# --------------------------------------------------------------------------- the graphs

DYN = None  # a dimension that must be dynamic (batch, window)
ANY = -1  # a dimension the manifest does not fix (a head cache's layers, heads, width)


class TensorSpec(NamedTuple):
    name: str
    dims: tuple[int | None, ...]


class GraphSpec(NamedTuple):
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]


def expected_graphs(m: BundleManifest) -> dict[str, GraphSpec]:
    """What strm.export.onnx_export writes and strm.runtime feeds, from the manifest alone."""
    d = m.latent_dim
    gmp = TensorSpec("gmp", (DYN, 3, m.gmp.height, m.gmp.width) if m.with_recon else (DYN, 0))
    slots = m.head_mode == "slots"
    head_in = (TensorSpec("mu", (DYN, DYN, d)),) + ((TensorSpec("offsets", (DYN, DYN)),) if slots else ())
    specs = {
        "encoder": GraphSpec((TensorSpec("fpp", (DYN, m.fpp.channels, m.fpp.height, m.fpp.width)),),
                             (TensorSpec("mu", (DYN, d)),)),
        "head": GraphSpec(head_in,
                          (TensorSpec("coords", (DYN, DYN, 2)), TensorSpec("coord_logvar", (DYN, DYN, 2)),
                           TensorSpec("latent", (DYN, DYN, d)))),
        "decoder": GraphSpec((TensorSpec("latent", (DYN, d)),), (gmp,)),
    }
    if slots:  # the cache's other sizes come from the model's width, which the manifest does not fix
        # transformer (2 n_layer, batch, heads, slots, width / heads); RNN (states, batch, width)
        n = m.cache_entries
        assert n is not None, "BundleManifest requires cache_entries of a slots-mode head"
        entry = (DYN, ANY, DYN, ANY) if m.arch == "transformer" else (DYN, ANY)
        specs["prefix"] = GraphSpec(head_in, (TensorSpec("cache", (n, *entry)),))
        entries = tuple(TensorSpec(name, entry) for name in cache_input_names(n))
        token_cache = (TensorSpec("token_cache", (n, *entry)),) if m.step_token_cache else ()
        specs["step"] = GraphSpec((TensorSpec("mu", (DYN, d)), TensorSpec("offset", (DYN,)), *entries),
                                  (TensorSpec("coords", (DYN, 2)), TensorSpec("coord_logvar", (DYN, 2)),
                                   TensorSpec("latent", (DYN, d)), *token_cache))
    if m.place is not None:
        specs["place"] = GraphSpec((TensorSpec("fpp", (DYN, m.fpp.channels, m.fpp.height, m.fpp.width)),),
                                   (TensorSpec("descriptor", (DYN, m.place.dim)),))
    return specs


STEP_TOLERANCE = 1e-4  # normalised coordinates: step(prefix(slots)) against head(slots + newest)


STEP_BATCHES = (1, 2, 3, 8)  # the runtime steps any number of streams at once: a graph may not behave at one size only
STEP_SEEDS = 3


def check_step_graphs(bundle: Path, m: BundleManifest, seed: int | None = None) -> list[str]:
    """A slots-mode head streams through prefix.onnx and step.onnx, as the runtime calls them: at each
    batch size of STEP_BATCHES and on STEP_SEEDS seeds of random slots, every output of the step
    (coords, coord_logvar, latent) must be finite and what head.onnx gives for the same window's last
    row, within STEP_TOLERANCE (relative to the value's size); and where the step says what its token
    adds to the cache, the prefix of S - 1 slots extended by the S-th must be the prefix of S."""
    import onnxruntime as ort

    seed = TEST_SEED if seed is None else seed
    S, d = m.seq_len - 1, m.latent_dim
    if S < 1:
        return [f"a slots-mode head needs seq_len >= 2, the manifest says {m.seq_len}"]
    if (S + 1) * d * max(STEP_BATCHES) > MAX_TEST_INPUT_VALUES:
        return [f"the test window of {S + 1} x {d} latents is implausibly large"]
    try:
        files = {**STEP_GRAPH_FILES, **GRAPH_FILES}
        sessions = {key: ort.InferenceSession(str(bundle / files[key]),
                                              sess_options=session_options_for_check(), providers=["CPUExecutionProvider"])
                    for key in ("head", "prefix", "step")}
    except Exception as exc:  # onnxruntime raises its own untyped errors
        return [f"prefix.onnx / step.onnx: cannot load: {str(exc).strip()[:300]}"]
    for k in range(STEP_SEEDS):
        for batch in STEP_BATCHES:
            reasons = _step_against_head(sessions, m, S, d, batch, seed + k)
            if reasons:
                return reasons  # one case that shows the fault is enough
    return []


def session_options_for_check():
    from strm.runtime.engine import session_options

    return session_options(1)


def _step_against_head(sessions: dict, m: BundleManifest, S: int, d: int, batch: int, seed: int) -> list[str]:
    from strm.runtime.engine import extended_cache

    rng = np.random.default_rng(seed)
    mu = rng.standard_normal((batch, S + 1, d), dtype=np.float32)
    offsets = np.concatenate([rng.uniform(-0.5, 0.0, (batch, S)), rng.uniform(0.0, 1.0, (batch, 1))],
                             axis=1).astype(np.float32)
    where = f"batch {batch}, random inputs (seed {seed})"
    try:
        full = sessions["head"].run(None, {"mu": mu, "offsets": offsets})
        cache = sessions["prefix"].run(None, {"mu": mu[:, :S], "offsets": offsets[:, :S]})[0]
        if len(cache) != m.cache_entries:
            return [f"prefix.onnx: its cache has {len(cache)} entries, the manifest's cache_entries says {m.cache_entries}"]
        step = sessions["step"].run(None, {"mu": mu[:, S], "offset": offsets[:, S],
                                           **dict(zip(cache_input_names(len(cache)), cache))})
        extended = None
        if m.step_token_cache and S > 1:
            shorter = sessions["prefix"].run(None, {"mu": mu[:, :S - 1], "offsets": offsets[:, :S - 1]})[0]
            token_cache, = sessions["step"].run(["token_cache"], {
                "mu": mu[:, S - 1], "offset": offsets[:, S - 1], **dict(zip(cache_input_names(len(shorter)), shorter))})
            extended = extended_cache(m.arch, shorter, token_cache)
    except Exception as exc:  # onnxruntime raises its own untyped errors
        return [f"prefix.onnx / step.onnx: test inference failed at {where}: {str(exc).strip()[:300]}"]
    reasons = []
    if extended is not None:
        if extended.shape != cache.shape:
            reasons.append(f"step.onnx: its token_cache extends a prefix to {extended.shape}, prefix.onnx gives "
                           f"{cache.shape} for one slot more ({where})")
        elif not np.isfinite(extended).all() or _off(extended, cache) > STEP_TOLERANCE:
            reasons.append(f"step.onnx: its token_cache disagrees with prefix.onnx: a prefix extended by one slot "
                           f"differs from the prefix of that many slots by {_off(extended, cache):.2e} "
                           f"(> {STEP_TOLERANCE}) at {where}")
    for name, a, b in zip(("coords", "coord_logvar", "latent"), full, step):
        if b.shape != a[:, -1].shape:
            reasons.append(f"step.onnx: output {name!r} has shape {b.shape}, head.onnx's last row {a[:, -1].shape} ({where})")
        elif not np.isfinite(b).all():
            reasons.append(f"step.onnx: output {name!r} is not finite at {where}")
        elif _off(a[:, -1], b) > STEP_TOLERANCE:
            reasons.append(f"prefix.onnx + step.onnx disagree with head.onnx: {name} differs by "
                           f"{_off(a[:, -1], b):.2e} (> {STEP_TOLERANCE}) at {where}")
    return reasons


def _off(a: np.ndarray, b: np.ndarray) -> float:
    """The largest difference, relative to the values' size where they are over 1."""
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)))) if a.size else 0.0


def _dims(value_info) -> list[int | str | None]:
    """A graph tensor's dims: an int (fixed), a str (symbolic) or None (unknown)."""
    out: list[int | str | None] = []
    for dim in value_info.type.tensor_type.shape.dim:
        if dim.HasField("dim_value"):
            out.append(dim.dim_value)
        else:
            out.append(dim.dim_param or None)
    return out


def compare_io(fname: str, kind: str, actual: list, expected: tuple[TensorSpec, ...]) -> list[str]:
    """Names, element types and shapes of a graph's inputs or outputs against the spec.
    A symbolic dimension where a size is expected passes here; the test inference checks it."""
    from onnx import TensorProto

    names = [vi.name for vi in actual]
    want = [t.name for t in expected]
    if names != want:
        return [f"{fname}: {kind} are {names}, the manifest needs {want}"]
    reasons = []
    for vi, spec in zip(actual, expected):
        if vi.type.tensor_type.elem_type != TensorProto.FLOAT:
            reasons.append(f"{fname}: {kind[:-1]} {vi.name!r} is not float32")
        dims = _dims(vi)
        if len(dims) != len(spec.dims):
            reasons.append(f"{fname}: {kind[:-1]} {vi.name!r} has rank {len(dims)}, the manifest needs {len(spec.dims)}")
            continue
        for axis, (got, need) in enumerate(zip(dims, spec.dims)):
            if need is DYN and isinstance(got, int):
                reasons.append(f"{fname}: {kind[:-1]} {vi.name!r} axis {axis} is fixed at {got} but must be dynamic")
            elif need is not DYN and need != ANY and isinstance(got, int) and got != need:
                reasons.append(f"{fname}: {kind[:-1]} {vi.name!r} axis {axis} is {got}, the manifest needs {need}")
    return reasons


def _all_tensors(graph) -> Iterable:
    """Initializers and constant-attribute tensors, subgraphs included."""
    from onnx import AttributeProto

    yield from graph.initializer
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == AttributeProto.TENSOR:
                yield attr.t
            elif attr.type == AttributeProto.TENSORS:
                yield from attr.tensors
            elif attr.type == AttributeProto.GRAPH:
                yield from _all_tensors(attr.g)
            elif attr.type == AttributeProto.GRAPHS:
                for g in attr.graphs:
                    yield from _all_tensors(g)


# Ops whose cost the graph's shapes do not bound: a loop's trip count, a branch, a data-dependent
# output size are all decided by values at run time.
UNBOUNDED_OPS = frozenset({"Loop", "Scan", "If", "SequenceMap"})


def unbounded_ops(model) -> list[str]:
    """Names of the nodes (and local functions' nodes) whose op is in UNBOUNDED_OPS."""
    nodes = [*model.graph.node, *(n for f in model.functions for n in f.node)]
    return [f"{n.op_type} ({n.name or 'unnamed'})" for n in nodes if n.op_type in UNBOUNDED_OPS]


def check_graph(path: Path, spec: GraphSpec | None, max_bytes: int = UploadLimits().max_graph_bytes) -> list[str]:
    """onnx.checker plus the I/O contract. spec None (the manifest is unusable): checker only.
    The graph is loaded only when it is under max_bytes, and one copy of it is held at a time."""
    import onnx
    from onnx import external_data_helper

    fname = path.name
    size = path.stat().st_size
    if size > max_bytes:
        return [f"{fname}: {size} bytes, over the limit of {max_bytes} for a graph (max_graph_bytes)"]
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf's DecodeError and friends: anything that is not ONNX
        return [f"{fname}: not an ONNX model ({type(exc).__name__}: {str(exc)[:200]})"]
    # External data would make onnxruntime read files named inside the graph: refuse it.
    external = any(external_data_helper.uses_external_data(t) for t in _all_tensors(model.graph))
    unbounded = unbounded_ops(model)
    initializers = {i.name for i in model.graph.initializer}
    inputs = [vi for vi in model.graph.input if vi.name not in initializers]
    outputs = list(model.graph.output)
    del model  # the checker reads the file itself: no second copy beside this one
    if external:
        return [f"{fname}: uses external data files; a bundle's graphs must be self-contained"]
    if unbounded:
        return [f"{fname}: uses {', '.join(unbounded[:5])}: a bundle's graphs must be straight-line, with a cost "
                f"their shapes bound ({', '.join(sorted(UNBOUNDED_OPS))} are refused)"]
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except Exception as exc:  # onnx.checker.ValidationError, shape-inference errors
        return [f"{fname}: onnx.checker: {str(exc).strip().splitlines()[0][:300]}"]
    if spec is None:
        return []
    return compare_io(fname, "inputs", inputs, spec.inputs) + compare_io(fname, "outputs", outputs, spec.outputs)


def _test_shape(t: TensorSpec, window: int) -> list[int]:
    """Batch 1; a dynamic axis after the batch is the window, at its longest."""
    return [1] + [window if d is DYN else d for d in t.dims[1:]]


def zero_inputs(spec: GraphSpec, window: int) -> dict[str, np.ndarray]:
    return {t.name: np.zeros(_test_shape(t, window), dtype=np.float32) for t in spec.inputs}


# A test input no real bundle needs: a 4096 x 4096 RGB frame is 48 Mi values, a window of 1024 latents
# of 65536 is 64 Mi. The manifest sets these sizes, and a graph's symbolic axes would take any.
MAX_TEST_INPUT_VALUES = 64 << 20
TEST_SEED = 0  # the random test inputs are the same on every upload: a refusal can be reproduced


def random_inputs(spec: GraphSpec, window: int, pixel_scale: float, seed: int = TEST_SEED) -> dict[str, np.ndarray]:
    """Inputs like real ones: a frame of random uint8 pixels times the manifest's scale, and latents
    from a standard normal. A graph can be finite on zeros and NaN on anything else (a sqrt of a
    negated sum, a log): zeros alone do not show that."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for t in spec.inputs:
        shape = _test_shape(t, window)
        if t.name == "fpp":
            feeds[t.name] = (rng.integers(0, 256, shape).astype(np.float32) * np.float32(pixel_scale))
        else:
            feeds[t.name] = rng.standard_normal(shape, dtype=np.float32)
    return feeds


def check_inference(path: Path, spec: GraphSpec, window: int, pixel_scale: float = 1.0 / 255.0,
                    max_run_s: float = UploadLimits().max_graph_run_s) -> list[str]:
    """Run the graph on zeros and on seeded random inputs: outputs must have the manifest's shapes
    and be finite on both, and each run must end within max_run_s (a run past it is stopped)."""
    import onnxruntime as ort

    from strm.runtime.engine import session_options
    from strm.runtime.watchdog import InferenceTimeout, run_with_deadline

    fname = path.name
    for t in spec.inputs:  # the manifest's sizes make these: bound them before allocating anything
        shape = _test_shape(t, window)
        if math.prod(shape) > MAX_TEST_INPUT_VALUES:
            return [f"{fname}: the test input {t.name!r} would have shape {tuple(shape)}, more than "
                    f"{MAX_TEST_INPUT_VALUES} values; the manifest's sizes are implausible"]
    runs = (("zeros", lambda: zero_inputs(spec, window)),
            (f"random inputs (seed {TEST_SEED})", lambda: random_inputs(spec, window, pixel_scale)))
    try:
        session = ort.InferenceSession(str(path), sess_options=session_options(1), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        return [f"{fname}: onnxruntime cannot load the graph: {str(exc).strip()[:300]}"]
    reasons: list[str] = []
    for label, make_feeds in runs:  # one set of inputs at a time
        feeds = make_feeds()
        try:
            outputs = run_with_deadline(session, [t.name for t in spec.outputs], feeds, max_run_s, f"{fname} on {label}")
        except InferenceTimeout:
            reasons.append(f"{fname}: test inference on {label} ran past {max_run_s:g} s and was stopped: the graph "
                           f"costs more than a served model may (max_graph_run_s)")
            break
        except Exception as exc:
            reasons.append(f"{fname}: test inference on {label} failed: {str(exc).strip()[:300]}")
            break
        for t, out in zip(spec.outputs, outputs):
            want = tuple(1 if i == 0 else (window if d is DYN else d) for i, d in enumerate(t.dims))
            if tuple(out.shape) != want:
                reasons.append(f"{fname}: output {t.name!r} has shape {tuple(out.shape)} on {label}, "
                               f"the manifest needs {want}")
            elif out.size and not np.isfinite(out).all():
                bad = int(out.size - np.isfinite(out).sum())
                reasons.append(f"{fname}: output {t.name!r} is not finite on {label} "
                               f"({bad} of {out.size} values are NaN or infinite)")
        if reasons:
            break  # one input that shows the fault is enough
    return reasons


def check_latent_map(bundle: Path, manifest: BundleManifest) -> list[str]:
    """A latent map must load as the plain arrays it should be, sized as the manifest says."""
    from strm.bundle.errors import BundleError
    from strm.runtime.engine import descriptor_dim
    from strm.runtime.latent_map import LatentMap

    spec = manifest.latent_map
    if spec is None or not (bundle / spec.file).is_file():
        return []  # no map, or check_files already said it is missing
    try:  # streamed: what a model cache will later load, checked without holding it here
        LatentMap.inspect(bundle / spec.file, descriptor_dim(manifest, spec.descriptor), spec.frames)
    except BundleError as exc:
        return [f"{spec.file}: {str(exc).removeprefix(str(bundle / spec.file) + ': ')}"]
    return []


def check_tracker(bundle: Path, manifest: BundleManifest) -> list[str]:
    """A ground map (and the terrain) must load as the one plain array each should be, and a tracker
    must be able to look through the bundle's camera at it."""
    from strm.bundle.errors import BundleError
    from strm.runtime.ground_map import GroundMap
    from strm.runtime.terrain import GroundHeights
    from strm.runtime.tracker import Tracker

    spec = manifest.ground_map
    if spec is None or not (bundle / spec.file).is_file():
        return []
    try:
        ground_map = GroundMap.load(bundle / spec.file, spec)
    except BundleError as exc:
        return [f"{spec.file}: {str(exc).removeprefix(str(bundle / spec.file) + ': ')}"]
    terrain = None
    if manifest.terrain is not None and (bundle / manifest.terrain.file).is_file():
        path = bundle / manifest.terrain.file
        try:
            terrain = GroundHeights.load(path, manifest.terrain)
        except BundleError as exc:
            return [f"{manifest.terrain.file}: {str(exc).removeprefix(str(path) + ': ')}"]
    if manifest.tracker is not None and manifest.camera is not None:  # BundleManifest: a tracker has a camera
        try:
            Tracker(manifest.tracker, manifest.camera.scaled_to(manifest.fpp.width, manifest.fpp.height), ground_map,
                    None, terrain)
        except ValueError as exc:
            return [f"tracker: {exc}"]
    return []


# --------------------------------------------------------------------------- the whole bundle


def _raw_files(raw: bytes) -> dict[str, str]:
    """The manifest's `files`, read leniently, so sha256 is checked even when the manifest
    fails its schema for another reason."""
    try:
        files = json.loads(raw).get("files")
    except (ValueError, AttributeError):
        return {}
    if not isinstance(files, dict):
        return {}
    return {k: v for k, v in files.items() if isinstance(k, str) and isinstance(v, str)
            and "/" not in k and not k.startswith(".")}


class Inspection(NamedTuple):
    dir: Path
    manifest: BundleManifest | None  # None: manifest.json is missing or fails its schema
    manifest_sha256: str | None
    reasons: list[str]  # empty: the bundle may go live


def inspect_staged(bundle: Path, limits: UploadLimits, test_inference: bool = True) -> Inspection:
    """Every check over a staged bundle directory, collecting every reason."""
    mpath = bundle / MANIFEST_NAME
    if not mpath.is_file():
        return Inspection(bundle, None, None, [f"no {MANIFEST_NAME} in the bundle"])
    size = mpath.stat().st_size
    if size > limits.max_manifest_bytes:
        return Inspection(bundle, None, None, [f"{MANIFEST_NAME} is {size} bytes, over the limit of "
                                               f"{limits.max_manifest_bytes} (max_manifest_bytes)"])
    raw = mpath.read_bytes()
    problem = manifest_bounds_problem(raw, limits)
    if problem:
        return Inspection(bundle, None, None, [problem])
    manifest, reasons = check_manifest(raw)
    if manifest is not None:
        reasons += check_region(manifest)
        reasons += check_latent_map(bundle, manifest)
        reasons += check_tracker(bundle, manifest)
    view = manifest if manifest is not None else graph_view(raw)
    listed = view.files if view is not None else _raw_files(raw)
    reasons += check_files(bundle, listed)
    specs = expected_graphs(view) if view is not None else {}
    graph_ok = {}
    graphs = bundle_graphs(view) if view is not None else dict(GRAPH_FILES)
    for key, fname in graphs.items():
        path = bundle / fname
        if not path.is_file():
            if view is None:
                reasons.append(f"{fname}: missing")
            continue  # with a manifest, check_files already said so
        problems = check_graph(path, specs.get(key), limits.max_graph_bytes)
        reasons += problems
        graph_ok[key] = not problems
    if test_inference and view is not None:
        for key, fname in {**GRAPH_FILES, **(PLACE_GRAPH_FILES if view.place is not None else {})}.items():
            if graph_ok.get(key):  # onnxruntime only sees graphs that passed the checker
                reasons += check_inference(bundle / fname, specs[key], view.seq_len, view.fpp.scale,
                                           limits.max_graph_run_s)
        if view.head_mode == "slots" and all(graph_ok.get(k) for k in ("head", *STEP_GRAPH_FILES)) and not reasons:
            reasons += check_step_graphs(bundle, view)
    return Inspection(bundle, manifest, sha256_bytes(raw), reasons)


__all__ = [
    "UploadLimits", "check_files", "check_graph", "check_inference", "check_latent_map", "check_manifest",
    "check_step_graphs",
    "check_tracker",
    "Inspection", "copy_bundle_dir", "expected_graphs", "extract_archive", "inspect_staged", "json_depth",
    "manifest_bounds_problem", "member_problem", "random_inputs", "UNBOUNDED_OPS", "unbounded_ops",
    "receive_stream",
]
