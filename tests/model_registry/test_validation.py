"""The upload gate: every attack and defect is refused with every reason, and a refused
upload leaves the store and the catalog exactly as they were."""

from __future__ import annotations

import io
import json
import math
import tarfile

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from hostile_bundles import costly_encoder, hostile_uploads, nan_on_anything_but_zeros, tamper_step_output
from model_registry import Registry, UploadLimits
from model_registry.errors import ValidationFailed, VersionExists
from model_registry.validate import member_problem
from registry_fixtures import CITY, add_member, catalog_snapshot, pack, tree_digest
from strm.bundle.manifest import MANIFEST_NAME


@pytest.fixture
def reg(tmp_path, bundles):
    r = Registry(tmp_path / "registry", durable=False)
    r.upload(bundles.make("existing", 1, CITY), aliases=["production"])  # something for a rejection to leave alone
    yield r
    r.close()


def rejected(reg: Registry, upload, *args) -> ValidationFailed:
    """Run a rejected upload; assert the store and catalog did not change; return the error."""
    before_tree, before_catalog = tree_digest(reg.root), catalog_snapshot(reg)
    with pytest.raises(ValidationFailed) as info:
        upload(*args)
    assert tree_digest(reg.root) == before_tree
    assert catalog_snapshot(reg) == before_catalog
    fresh = Registry(reg.root, durable=False)  # and so does what a restart reads
    try:
        assert catalog_snapshot(fresh) == before_catalog
    finally:
        fresh.close()
    return info.value


def assert_reason(err: ValidationFailed, *words: str) -> None:
    for w in words:
        assert any(w in r for r in err.reasons), (w, err.reasons)


# ----------------------------------------------------------------------------- accepted forms


def test_directory_archive_and_stream_uploads_are_accepted(reg, bundles, tmp_path):
    a = reg.upload(bundles.make("alpha", 1, CITY))
    b = reg.upload(pack(bundles.make("beta", 1, CITY), tmp_path / "beta.tar.gz", top="beta"))
    c = reg.upload(pack(bundles.make("gamma", 1, CITY), tmp_path / "gamma.tar.gz", top=None))
    data = pack(bundles.make("delta", 1, CITY), tmp_path / "delta.tar.gz").read_bytes()
    d = reg.upload_stream(data[i:i + 1000] for i in range(0, len(data), 1000))
    e = reg.upload(bundles.make("norecon", 1, CITY, recon=False))
    assert [r.ref for r in (a, b, c, d, e)] == ["alpha@1", "beta@1", "gamma@1", "delta@1", "norecon@1"]
    assert not e.manifest.with_recon


# ----------------------------------------------------------------------------- archive attacks


def _archive(tmp_path, bundle, extra, name="evil.tar.gz"):
    out = tmp_path / name
    with tarfile.open(out, "w:gz") as tf:
        for f in sorted(bundle.iterdir()):
            tf.add(f, arcname=f.name)
        extra(tf)
    return out


@pytest.mark.parametrize("attack, words", [
    (lambda tf: add_member(tf, "../escape.txt", b"x"), "'..'"),
    (lambda tf: add_member(tf, "bundle/../../escape.txt", b"x"), "'..'"),
    (lambda tf: add_member(tf, "/etc/cron.d/evil", b"x"), "absolute path"),
    (lambda tf: add_member(tf, "link.onnx", type=tarfile.SYMTYPE, linkname="/etc/passwd"), "symbolic link"),
    (lambda tf: add_member(tf, "hard.onnx", type=tarfile.LNKTYPE, linkname="encoder.onnx"), "hard link"),
    (lambda tf: add_member(tf, "dev", type=tarfile.CHRTYPE, devmajor=1, devminor=3), "device"),
    (lambda tf: add_member(tf, "blk", type=tarfile.BLKTYPE, devmajor=8, devminor=0), "device"),
    (lambda tf: add_member(tf, "fifo", type=tarfile.FIFOTYPE), "FIFO"),
    (lambda tf: add_member(tf, "a/b/c.onnx", b"x"), "nested path"),
    (lambda tf: add_member(tf, ".hidden", b"x"), "hidden"),
    (lambda tf: add_member(tf, "encoder.onnx", b"again"), "duplicate"),
])
def test_archive_attacks_are_refused(reg, bundles, tmp_path, attack, words):
    archive = _archive(tmp_path, bundles.make("evil", 1, CITY), attack)
    err = rejected(reg, reg.upload, archive)
    assert_reason(err, words)
    assert not (tmp_path / "escape.txt").exists() and not (reg.root / "escape.txt").exists()


def test_every_bad_member_is_reported(reg, bundles, tmp_path):
    def attacks(tf):
        add_member(tf, "../up", b"x")
        add_member(tf, "s", type=tarfile.SYMTYPE, linkname="x")
        add_member(tf, "/abs", b"x")
    err = rejected(reg, reg.upload, _archive(tmp_path, bundles.make("evil", 1, CITY), attacks))
    assert_reason(err, "'..'", "symbolic link", "absolute path")


def test_symlink_in_a_bundle_directory_is_refused(reg, bundles):
    b = bundles.make("linky", 1, CITY)
    (b / "extra").symlink_to("/etc/passwd")
    assert_reason(rejected(reg, reg.upload, b), "symbolic link")


def test_member_problem_is_pure():
    assert member_problem(tarfile.TarInfo("ok.onnx")) is None
    assert "absolute" in member_problem(tarfile.TarInfo("C:/x"))


# ----------------------------------------------------------------------------- size limits


def test_oversize_archive_is_refused(tmp_path, bundles):
    archive = pack(bundles.make("big", 1, CITY), tmp_path / "big.tar.gz")
    reg = Registry(tmp_path / "r", durable=False, limits=UploadLimits(max_upload_bytes=archive.stat().st_size - 1))
    assert_reason(rejected(reg, reg.upload, archive), "over the limit")
    data = archive.read_bytes()
    consumed = []

    def chunks():
        for i in range(0, len(data), 4096):
            consumed.append(i)
            yield data[i:i + 4096]
    assert_reason(rejected(reg, reg.upload_stream, chunks()), "size limit")
    assert len(consumed) < math.ceil(len(data) / 4096) + 1  # stopped at the limit, not after the stream
    reg.close()


def test_unpacked_size_and_member_count_are_bounded(tmp_path, bundles):
    b = bundles.make("big", 1, CITY)
    total = sum(f.stat().st_size for f in b.iterdir())
    archive = pack(b, tmp_path / "b.tar.gz")
    reg = Registry(tmp_path / "r1", durable=False, limits=UploadLimits(max_unpacked_bytes=total - 1))
    assert_reason(rejected(reg, reg.upload, archive), "unpacks to more than")
    assert_reason(rejected(reg, reg.upload, b), "over the limit")
    reg.close()
    reg = Registry(tmp_path / "r2", durable=False, limits=UploadLimits(max_members=3))
    assert_reason(rejected(reg, reg.upload, archive), "more than 3 members")
    reg.close()


def test_gzip_bomb_header_is_refused_before_reading(tmp_path, bundles):
    # a member claiming 1 TB: refused from its header, nothing is inflated
    out = tmp_path / "bomb.tar.gz"
    with tarfile.open(out, "w:gz") as tf:
        info = tarfile.TarInfo("encoder.onnx")
        info.size = 1 << 40
        tf.addfile(info)  # header only
    reg = Registry(tmp_path / "r", durable=False)
    assert_reason(rejected(reg, reg.upload, out), "unpacks to more than")
    reg.close()


# ----------------------------------------------------------------------------- broken archives and files


def test_truncated_archive_is_refused(reg, bundles, tmp_path):
    data = pack(bundles.make("cut", 1, CITY), tmp_path / "full.tar.gz").read_bytes()
    for cut in (len(data) // 2, len(data) - 30, 10):
        part = tmp_path / f"cut{cut}.tar.gz"
        part.write_bytes(data[:cut])
        assert_reason(rejected(reg, reg.upload, part), "truncated or corrupt")
    junk = tmp_path / "junk.tar.gz"
    junk.write_bytes(b"this is not an archive" * 10)
    assert_reason(rejected(reg, reg.upload, junk), "truncated or corrupt")


def test_non_onnx_file_is_refused(reg, bundles):
    b = bundles.make("fake", 1, CITY)
    (b / "encoder.onnx").write_bytes(b"\x89PNG\r\n\x1a\n not a graph at all")
    bundles.rehash(b)  # the sha256 matches: the ONNX check is what refuses it
    err = rejected(reg, reg.upload, b)
    assert_reason(err, "encoder.onnx: not an ONNX model")
    assert not any("sha256" in r for r in err.reasons)


def test_sha256_mismatch_missing_and_unlisted_files(reg, bundles):
    b = bundles.make("tampered", 1, CITY)
    with open(b / "head.onnx", "ab") as fh:
        fh.write(b"\0")  # still parses as ONNX? does not matter: the sha256 must catch it
    (b / "decoder.onnx").unlink()
    (b / "notes.txt").write_text("hello")
    err = rejected(reg, reg.upload, b)
    assert_reason(err, "head.onnx: sha256", "decoder.onnx: listed in the manifest but missing",
                  "notes.txt: present but not listed")


def test_missing_or_invalid_manifest(reg, bundles):
    b = bundles.make("nomanifest", 1, CITY)
    (b / MANIFEST_NAME).unlink()
    assert_reason(rejected(reg, reg.upload, b), "no manifest.json")
    b = bundles.make("badmanifest", 1, CITY)
    (b / MANIFEST_NAME).write_text("{not json")
    assert_reason(rejected(reg, reg.upload, b), "manifest:")


def test_manifest_schema_errors_are_all_reported(reg, bundles):
    def edit(m):
        m["name"] = "Not A Slug"
        m["version"] = 0
        m["seq_len"] = -1
        m["surprise"] = True
    err = rejected(reg, reg.upload, bundles.make("x", 1, CITY, edit=edit))
    assert_reason(err, "manifest: name", "manifest: version", "manifest: seq_len", "manifest: surprise")
    assert err.subject == "bundle"


@pytest.mark.parametrize("field, path", [("accuracy_scale", ("accuracy_scale",)),
                                         ("frame_interval_s", ("frame_interval_s",)),
                                         ("gmp.meters_per_pixel", ("gmp", "meters_per_pixel"))])
def test_a_manifest_number_that_overflows_to_infinity_is_refused_naming_it(reg, bundles, field, path):
    """1e400 parses to infinity: it must not pass as a number and get a model registered."""
    def edit(m):
        target = m
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = 1e300  # replaced by the literal 1e400 below: json.dumps cannot write it
    b = bundles.make("inf", 1, CITY, edit=edit)
    text = (b / MANIFEST_NAME).read_text()
    (b / MANIFEST_NAME).write_text(text.replace("1e+300", "1e400"))
    assert "1e400" in (b / MANIFEST_NAME).read_text()
    err = rejected(reg, reg.upload, b)
    assert_reason(err, f"manifest: {field}")


def test_a_stored_manifest_with_an_infinity_is_still_listed(tmp_path, bundles):
    """One stored before non-finite numbers were refused: the registry reads it clamped and lists it."""
    import sqlite3

    root = tmp_path / "registry"
    r = Registry(root, durable=False)
    r.upload(bundles.make("legacy", 1, CITY))
    r.close()
    with sqlite3.connect(root / "catalog.sqlite") as db:
        tables = [t for (t,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        table = next(t for t in tables if "manifest_json" in [c[1] for c in db.execute(f"PRAGMA table_info({t})")])
        (text,) = db.execute(f"SELECT manifest_json FROM {table}").fetchone()
        db.execute(f"UPDATE {table} SET manifest_json = ?", (json.dumps({**json.loads(text), "accuracy_scale": math.inf}),))
    fresh = Registry(root, durable=False)
    try:
        [rec] = fresh.list()
        assert rec.ref == "legacy@1" and math.isfinite(rec.manifest.accuracy_scale)
        json.dumps(rec.manifest.model_dump(mode="json"), allow_nan=False)  # what an answer can carry
    finally:
        fresh.close()


# ----------------------------------------------------------------------------- graphs against the manifest


def test_shape_mismatch_is_refused(reg, bundles):
    def edit(m):
        m["latent_dim"] = 8  # the graphs are 24 wide
        m["fpp"]["height"] = 64  # the encoder takes 32
    err = rejected(reg, reg.upload, bundles.make("shapes", 1, CITY, edit=edit))
    assert_reason(err, "encoder.onnx: input 'fpp' axis 2 is 32, the manifest needs 64",
                  "encoder.onnx: output 'mu' axis 1 is 24, the manifest needs 8", "head.onnx", "decoder.onnx")


def test_gmp_size_mismatch_is_caught_by_the_test_inference(reg, bundles):
    # the decoder's output H, W are symbolic in the graph: only running it shows the size
    def edit(m):
        m["gmp"]["height"] = 64
    err = rejected(reg, reg.upload, bundles.make("gmp", 1, CITY, edit=edit))
    assert_reason(err, "decoder.onnx: output 'gmp' has shape (1, 3, 32, 32) on zeros, the manifest needs (1, 3, 64, 32)")


def test_renamed_graph_input_is_refused(reg, bundles):
    b = bundles.make("renamed", 1, CITY)
    model = onnx.load(str(b / "head.onnx"))
    old = model.graph.input[0].name
    model.graph.input[0].name = "frames"
    for node in model.graph.node:
        node.input[:] = ["frames" if i == old else i for i in node.input]
    onnx.save(model, str(b / "head.onnx"))
    bundles.rehash(b)
    assert_reason(rejected(reg, reg.upload, b), "head.onnx: inputs are ['frames'], the manifest needs ['mu']")


def test_non_finite_outputs_are_refused(reg, bundles):
    b = bundles.make("nan", 1, CITY)
    model = onnx.load(str(b / "encoder.onnx"))
    # poison every bias: the output on zeros is then NaN whatever the weights do
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        if arr.ndim == 1 and arr.dtype == np.float32:
            init.CopyFrom(numpy_helper.from_array(np.full_like(arr, np.nan), init.name))
    onnx.save(model, str(b / "encoder.onnx"))
    bundles.rehash(b)
    assert_reason(rejected(reg, reg.upload, b), "encoder.onnx: output 'mu' is not finite on zeros")


def test_a_loop_is_refused_before_anything_runs_it(reg, bundles):
    b = bundles.make("loop", 1, CITY)
    costly_encoder(b / "encoder.onnx", loop=True, matmuls=100_000)  # hours, were it run
    bundles.rehash(b)
    assert_reason(rejected(reg, reg.upload, b), "encoder.onnx: uses Loop", "straight-line")


def test_a_graph_that_costs_more_than_the_budget_is_stopped_and_refused(tmp_path, bundles):
    b = bundles.make("costly", 1, CITY)
    costly_encoder(b / "encoder.onnx", loop=False, matmuls=200, size=512)  # straight-line, a third of a second a call
    bundles.rehash(b)
    strict = Registry(tmp_path / "strict", durable=False, limits=UploadLimits(max_graph_run_s=0.05))
    lenient = Registry(tmp_path / "lenient", durable=False, limits=UploadLimits(max_graph_run_s=600))
    try:
        assert_reason(rejected(strict, strict.upload, b), "encoder.onnx: test inference on zeros ran past 0.05 s",
                      "max_graph_run_s")
        assert lenient.upload(b).ref == "costly@1"  # the same graph within a budget it fits
    finally:
        strict.close()
        lenient.close()


def test_external_data_is_refused(reg, bundles):
    from onnx import external_data_helper

    b = bundles.make("external", 1, CITY)
    model = onnx.load(str(b / "encoder.onnx"))
    big = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    external_data_helper.set_external_data(big, location="../../etc/passwd")
    big.ClearField("raw_data")
    big.data_location = onnx.TensorProto.EXTERNAL
    (b / "encoder.onnx").write_bytes(model.SerializeToString())
    bundles.rehash(b)
    assert_reason(rejected(reg, reg.upload, b), "external data")


# ----------------------------------------------------------------------------- region boxes


@pytest.mark.parametrize("region, words", [
    ((48.3, 11.0, 48.1, 11.5), "min_lat"),  # min > max
    ((95.0, 11.0, 96.0, 11.5), "less than or equal to 90"),
    ((48.0, -190.0, 48.1, 11.5), "greater than or equal to -180"),
    ((48.0, 170.0, 48.1, -170.0), "antimeridian"),
    ((84.0, 11.0, 86.0, 11.5), "Web-Mercator"),
    ((48.0, 11.0, 48.0000001, 11.5), "degenerate"),
])
def test_bad_region_bbox_is_refused(reg, bundles, region, words):
    err = rejected(reg, reg.upload, bundles.make("badbox", 1, region))
    assert_reason(err, words)


def test_all_reasons_together(reg, bundles):
    def edit(m):
        m["region_bbox"] = {"min_lat": 84.0, "min_lon": 11.0, "max_lat": 86.0, "max_lon": 11.5}
        m["latent_dim"] = 8
    b = bundles.make("many", 1, edit=edit)
    (b / "decoder.onnx").write_bytes(b"garbage")
    err = rejected(reg, reg.upload, b, ["BAD ALIAS"])
    assert_reason(err, "Web-Mercator", "encoder.onnx: output 'mu'", "decoder.onnx: sha256",
                  "decoder.onnx: not an ONNX model", "alias 'BAD ALIAS'")


# ----------------------------------------------------------------------------- versions at the gate


def test_taken_and_lower_versions_are_refused(reg, bundles):
    town = bundles.make("town", 2, CITY)
    first = reg.upload(town)
    # the same bundle, byte for byte, again: idempotent (a retry after a lost reply)
    again = reg.upload(town, aliases=["canary"])
    assert again.ref == "town@2" and again.manifest_sha256 == first.manifest_sha256
    assert again.aliases == ("canary", "latest") and again.created_at == first.created_at
    err = rejected(reg, reg.upload, bundles.make("town", 2, CITY, edit=lambda m: m["metrics"].update(auc=0.5)))
    assert isinstance(err, VersionExists)
    assert_reason(err, "already exists with different content")
    assert_reason(rejected(reg, reg.upload, bundles.make("town", 1, CITY)), "must be above 2")


def test_a_refused_upload_says_what_it_was(reg, bundles):
    err = rejected(reg, reg.upload, bundles.make("shapes", 3, CITY, edit=lambda m: m.update(latent_dim=8)))
    assert err.subject == "shapes@3"
    assert str(err).startswith("shapes@3 failed validation: ")
    assert json.dumps(err.reasons)  # plain strings, ready for an API body


def test_upload_of_a_missing_path(reg, tmp_path):
    assert_reason(rejected(reg, reg.upload, tmp_path / "nope.tar.gz"), "no such file")


def test_stream_of_garbage(reg):
    assert_reason(rejected(reg, reg.upload_stream, iter([b"\x1f\x8b garbage"])), "truncated or corrupt")
    assert_reason(rejected(reg, reg.upload_stream, iter([io.BytesIO(b"").read()])), "")


# ----------------------------------------------------------------------------- archives made the ordinary way


def test_an_archive_made_by_tar_c_dot_is_accepted(reg, bundles, tmp_path):
    import shutil
    import subprocess

    assert shutil.which("tar"), "the tar program is missing: this test packs the way users do, with tar -C dir ."
    b = bundles.make("dotted", 1, CITY)
    archive = tmp_path / "b.tar.gz"
    subprocess.run(["tar", "-czf", str(archive), "-C", str(b), "."], check=True)
    with tarfile.open(archive) as tf:
        assert "./" in tf.getnames() or "." in tf.getnames()  # the archive really has the `.` entry
    assert reg.upload(archive).ref == "dotted@1"
    # tarfile's own way of adding a directory as ".": members "." and "./manifest.json"
    out = tmp_path / "py.tar.gz"
    with tarfile.open(out, "w:gz") as tf:
        tf.add(bundles.make("dotted", 2, CITY), arcname=".")
    assert reg.upload(out).ref == "dotted@2"


@pytest.mark.parametrize("attack, words", [
    (lambda tf: add_member(tf, "./../escape.txt", b"x"), "'..'"),
    (lambda tf: add_member(tf, "./a/b/c.onnx", b"x"), "nested path"),
    (lambda tf: add_member(tf, "./link.onnx", type=tarfile.SYMTYPE, linkname="/etc/passwd"), "symbolic link"),
    (lambda tf: add_member(tf, "./.hidden", b"x"), "hidden"),
    (lambda tf: add_member(tf, "./encoder.onnx", b"again"), "duplicate"),
    (lambda tf: add_member(tf, ".", b"x"), "must have a name"),  # a regular file named "."
])
def test_the_dot_prefix_hides_no_attack(reg, bundles, tmp_path, attack, words):
    b = bundles.make("evil", 1, CITY)
    out = tmp_path / "evil.tar.gz"
    with tarfile.open(out, "w:gz") as tf:
        add_member(tf, ".", type=tarfile.DIRTYPE)
        for f in sorted(b.iterdir()):
            tf.add(f, arcname=f"./{f.name}")
        attack(tf)
    assert_reason(rejected(reg, reg.upload, out), words)
    assert not (tmp_path / "escape.txt").exists()


# ----------------------------------------------------------------------------- manifest size and depth


def _replace_config(bundle, config_json: str) -> None:
    """Put raw JSON text in as the manifest's config (json.dumps cannot write 1000 levels)."""
    m = json.loads((bundle / MANIFEST_NAME).read_text())
    m["config"] = "@CONFIG@"
    (bundle / MANIFEST_NAME).write_text(json.dumps(m).replace('"@CONFIG@"', config_json))


def test_a_deeply_nested_manifest_is_refused_with_a_reason(reg, bundles, tmp_path):
    for nest in ("[" * 1000 + "]" * 1000, '{"a":' * 1000 + "1" + "}" * 1000, "[" * 100_000):
        b = bundles.make("deep", 1, CITY)
        _replace_config(b, nest)
        for upload in (b, pack(b, tmp_path / "deep.tar.gz")):
            err = rejected(reg, reg.upload, upload)
            assert err.reasons == [f"{MANIFEST_NAME} nests objects and arrays more than 32 levels deep "
                                   "(max_manifest_depth)"], err.reasons


def test_manifest_depth_limit_is_exact_and_brackets_in_strings_do_not_count(tmp_path, bundles):
    reg = Registry(tmp_path / "r", durable=False, limits=UploadLimits(max_manifest_depth=6))

    def nested(levels: int) -> str:  # config is the manifest's level 2
        return '{"a":' * levels + "1" + "}" * levels

    at_limit = bundles.make("depth", 1, CITY)
    _replace_config(at_limit, nested(5))  # 1 (the manifest) + 5 = 6
    assert reg.upload(at_limit).ref == "depth@1"
    in_strings = bundles.make("depth", 2, CITY)
    _replace_config(in_strings, json.dumps({"brackets": "[[[[[[[[{{{{{{{{" * 10, "quoted": 'a \\" [[[[ {{{{'}))
    assert reg.upload(in_strings).ref == "depth@2"
    over = bundles.make("depth", 3, CITY)
    _replace_config(over, nested(6))
    assert_reason(rejected(reg, reg.upload, over), "more than 6 levels deep")
    reg.close()


def test_json_depth_counts_without_recursion():
    from model_registry.validate import json_depth

    assert json_depth(b"1") == 0 and json_depth(b"{}") == 1 and json_depth(b'{"a": [1, {"b": []}]}') == 4
    assert json_depth(b'["]]]]", "\\"[[[["]') == 1  # escaped quotes do not end a string
    assert json_depth(b"[" * 10**6) == 10**6
    assert json_depth(b"[" * 10**6, stop_past=40) == 41
    # quotes that never close: a scanner that retried from every later quote would take hours on this
    assert json_depth(b'"\\' * (128 << 10)) == 0 and json_depth(b'["' + b'\\"[' * (64 << 10)) == 1


def test_an_oversize_manifest_is_refused_before_it_is_parsed(reg, bundles, tmp_path):
    limit = UploadLimits().max_manifest_bytes
    assert limit == 256 << 10
    b = bundles.make("fat", 1, CITY, edit=lambda m: m["config"].update(pad="x" * limit))
    size = (b / MANIFEST_NAME).stat().st_size
    err = rejected(reg, reg.upload, b)  # a directory: from its size on disk
    assert err.reasons == [f"{MANIFEST_NAME}: unpacks to {size} bytes, over the limit of {limit} (max_manifest_bytes)"]
    err = rejected(reg, reg.upload, pack(b, tmp_path / "fat.tar.gz"))  # an archive: from the member's header
    assert_reason(err, f"{MANIFEST_NAME}: unpacks to {size} bytes, over the limit of {limit}")
    small = bundles.make("fat", 1, CITY, edit=lambda m: m["config"].update(pad="x" * (limit - 4096)))
    assert reg.upload(small).ref == "fat@1"  # just under: accepted


# ----------------------------------------------------------------------------- what validation holds in memory


def test_a_graph_over_its_limit_is_refused_from_the_header(tmp_path, bundles):
    b = bundles.make("inflating", 1, CITY)
    (b / "encoder.onnx").write_bytes(bytes(8 << 20))  # 8 MiB of zeros: a few kB gzipped
    bundles.rehash(b)
    archive = pack(b, tmp_path / "bomb.tar.gz", top=None)
    assert archive.stat().st_size < (8 << 20) // 40  # it inflates forty times over and more
    reg = Registry(tmp_path / "r", durable=False, limits=UploadLimits(max_graph_bytes=4 << 20))
    want = f"encoder.onnx: unpacks to {8 << 20} bytes, over the limit of {4 << 20} (max_graph_bytes)"
    assert_reason(rejected(reg, reg.upload, archive), want)
    assert_reason(rejected(reg, reg.upload, b), want)
    data = archive.read_bytes()
    assert_reason(rejected(reg, reg.upload_stream, iter([data])), want)
    reg.close()


def test_default_limits_refuse_a_graph_of_one_and_a_half_gib_from_its_header(tmp_path, bundles):
    b = bundles.make("claims", 1, CITY)
    out = tmp_path / "claims.tar.gz"
    with tarfile.open(out, "w:gz") as tf:
        for f in sorted(b.iterdir()):
            if f.name != "encoder.onnx":
                tf.add(f, arcname=f.name)
        info = tarfile.TarInfo("encoder.onnx")
        info.size = 3 << 29  # 1.5 GiB claimed, nothing sent: the header alone refuses it
        tf.addfile(info)
    reg = Registry(tmp_path / "r", durable=False)
    assert_reason(rejected(reg, reg.upload, out), "encoder.onnx: unpacks to 1610612736 bytes", "(max_graph_bytes)")
    reg.close()


def test_check_graph_refuses_a_big_file_without_loading_it(tmp_path):
    from model_registry.validate import check_graph

    path = tmp_path / "encoder.onnx"
    path.write_bytes(b"\x00" * 5000)  # not ONNX: loading it would say so
    assert check_graph(path, None, max_bytes=4999) == [
        "encoder.onnx: 5000 bytes, over the limit of 4999 for a graph (max_graph_bytes)"]
    assert "not an ONNX model" in check_graph(path, None, max_bytes=5000)[0]


def test_each_file_and_the_total_are_bounded(tmp_path, bundles):
    b = bundles.make("files", 1, CITY)
    (b / "notes.bin").write_bytes(bytes(300_000))  # bigger than any file of the tiny bundle
    reg = Registry(tmp_path / "r", durable=False, limits=UploadLimits(max_file_bytes=299_999))
    archive = pack(b, tmp_path / "files.tar.gz")
    for upload in (b, archive):
        err = rejected(reg, reg.upload, upload)
        assert err.reasons[-1] == "notes.bin: unpacks to 300000 bytes, over the limit of 299999 (max_file_bytes)"
    reg.close()


# ----------------------------------------------------------------------------- finite on real input, not only zeros


def test_a_graph_finite_on_zeros_but_not_on_frames_is_refused(reg, bundles):
    import onnxruntime as ort

    b = bundles.make("sneaky", 1, CITY)
    nan_on_anything_but_zeros(b / "encoder.onnx")
    bundles.rehash(b)
    sess = ort.InferenceSession(str(b / "encoder.onnx"), providers=["CPUExecutionProvider"])
    assert np.isfinite(sess.run(None, {"fpp": np.zeros((1, 3, 32, 32), np.float32)})[0]).all()  # zeros pass
    err = rejected(reg, reg.upload, b)
    assert_reason(err, "encoder.onnx: output 'mu' is not finite on random inputs (seed 0) (24 of 24 values")
    assert not any("on zeros" in r for r in err.reasons)


def test_random_test_inputs_are_seeded_and_like_frames():
    from model_registry.validate import GraphSpec, TensorSpec, random_inputs

    spec = GraphSpec((TensorSpec("fpp", (None, 3, 4, 5)),), ())
    a, b = random_inputs(spec, 7, 1 / 255), random_inputs(spec, 7, 1 / 255)
    assert np.array_equal(a["fpp"], b["fpp"]) and a["fpp"].shape == (1, 3, 4, 5) and a["fpp"].dtype == np.float32
    assert 0 <= a["fpp"].min() and a["fpp"].max() <= 1 and a["fpp"].std() > 0.1
    latent = random_inputs(GraphSpec((TensorSpec("mu", (None, None, 6)),), ()), 7, 1.0)["mu"]
    assert latent.shape == (1, 7, 6) and latent.std() > 0.3


# ----------------------------------------------------------------------------- one set of limits


def test_the_service_settings_are_the_registrys_limits(tmp_path):
    from service.registry_port import open_registry
    from service.settings import ServiceSettings, load_settings

    defaults = ServiceSettings().upload_limits
    assert defaults == UploadLimits()  # one set: the service's defaults are the registry's
    assert defaults.max_upload_bytes == 2 << 30 and defaults.max_manifest_bytes == 256 << 10
    s = load_settings(registry_root=tmp_path / "r", max_upload_bytes=1000, max_unpacked_bytes=2000,
                      max_bundle_file_bytes=300, max_graph_bytes=200, max_archive_members=5, max_manifest_bytes=100,
                      max_manifest_depth=4)
    reg = open_registry(s)
    try:
        assert reg.limits == UploadLimits(1000, 2000, 300, 200, 5, 100, 4)
    finally:
        reg.close()


def _zeros_member(tf: tarfile.TarFile, name: str, size: int, kind=tarfile.REGTYPE) -> None:
    """A member of `size` zero bytes, written without holding them."""

    class Zeros(io.RawIOBase):
        def __init__(self):
            self.left = size

        def readable(self):
            return True

        def readinto(self, b):
            k = min(len(b), self.left)
            b[:k] = bytes(k)
            self.left -= k
            return k

    info = tarfile.TarInfo(name)
    info.size, info.type = size, kind
    tf.addfile(info, io.BufferedReader(Zeros(), 1 << 20))


@pytest.mark.parametrize("kind, words", [
    (tarfile.GNUTYPE_LONGNAME, "an extended tar header of 67108864 bytes, over the limit of 65536"),
    (tarfile.XHDTYPE, "an extended tar header of 67108864 bytes, over the limit of 65536"),
    (tarfile.GNUTYPE_SPARSE, "sparse file is not allowed"),
])
def test_extended_headers_cannot_make_tarfile_hold_an_inflated_blob(tmp_path, bundles, kind, words):
    import tracemalloc

    out = tmp_path / "header-bomb.tar.gz"
    with tarfile.open(out, "w:gz", compresslevel=1) as tf:
        _zeros_member(tf, "encoder.onnx", 64 << 20, kind)  # tarfile would read all 64 MiB as the header
    reg = Registry(tmp_path / "r", durable=False)
    tracemalloc.start()
    try:
        err = rejected(reg, reg.upload, out)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        reg.close()
    assert_reason(err, words)
    assert peak < 16 << 20, peak  # far under the 64 MiB the header claims


def test_every_hostile_upload_is_refused_with_its_reason(reg, bundles, tmp_path):
    for case in hostile_uploads(bundles.make("hostile", 1, CITY), tmp_path):
        err = rejected(reg, reg.upload_stream, iter([case.blob[i:i + 65536] for i in range(0, len(case.blob), 65536)]))
        assert_reason(err, case.words)


def test_test_inputs_are_bounded_before_they_are_allocated(reg, bundles, tmp_path):
    from model_registry.validate import GraphSpec, TensorSpec, check_inference

    huge = GraphSpec((TensorSpec("mu", (None, None, 1 << 30)),), ())  # a latent_dim no graph of a bundle has
    reasons = check_inference(bundles.base / "head.onnx", huge, 1024)
    assert reasons == ["head.onnx: the test input 'mu' would have shape (1, 1024, 1073741824), more than 67108864 "
                       "values; the manifest's sizes are implausible"]


@pytest.mark.parametrize("output, how, words", [("coord_logvar", "const", "coord_logvar differs"),
                                                ("latent", "zero", "latent differs"),
                                                ("coords", "batch", "coords differs")])
def test_a_step_graph_that_lies_in_any_output_or_at_any_batch_size_is_refused(reg, tmp_path, output, how, words):
    """The slots gate runs step against head as the runtime calls it: every output, several batch sizes
    and seeds. A radius of centimetres, a zeroed latent, or coordinates off only when the batch is not 2
    would each serve wrong fixes."""
    from strm.bundle.manifest import read_manifest, sha256_file, write_manifest
    from strm.export.testing import make_tiny_bundle

    bundle = make_tiny_bundle(tmp_path / "slots", name="slots", window_mode="slots", seed=2)
    tamper_step_output(bundle / "step.onnx", output, how)
    m = read_manifest(bundle)
    write_manifest(bundle, m.model_copy(update={"files": {**m.files, "step.onnx": sha256_file(bundle / "step.onnx")}}))
    assert_reason(rejected(reg, reg.upload, bundle), words)


def test_a_latent_map_bomb_is_checked_a_chunk_at_a_time(tmp_path):
    """A map that inflates to hundreds of MB from a tiny archive is checked without being held: the
    gate's peak allocation stays a few chunks, whatever the map inflates to; one whose size does not
    match its declared shape, or that holds a NaN, is refused."""
    import tracemalloc
    import zipfile

    from strm.bundle.errors import BundleError
    from strm.runtime.latent_map import LatentMap

    n, d = 60_000, 2048  # 245 MB of float16 zeros: a few hundred kB compressed
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("descriptors.npy", "w", force_zip64=True) as fh:
            fh.write(_npy_header((n, d), np.float16))
            for _ in range(n // 1000):
                fh.write(bytes(1000 * d * 2))
        for name in ("lat", "lon"):
            with zf.open(f"{name}.npy", "w") as fh:
                np.lib.format.write_array(fh, np.zeros(n))
    assert bomb.stat().st_size < 2 << 20
    tracemalloc.start()
    assert LatentMap.inspect(bomb, d, n) == n
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 64 << 20, peak  # against 245 MB inflated
    with pytest.raises(BundleError, match="the manifest says"):
        LatentMap.inspect(bomb, d, n + 1)
    short = tmp_path / "short.npz"
    with zipfile.ZipFile(short, "w") as zf:
        with zf.open("descriptors.npy", "w") as fh:
            fh.write(_npy_header((10, 4), np.float16))
            fh.write(bytes(10 * 4 * 2 - 2))  # two bytes short of its shape
        for name in ("lat", "lon"):
            with zf.open(f"{name}.npy", "w") as fh:
                np.lib.format.write_array(fh, np.zeros(10))
    with pytest.raises(BundleError, match="needs 80"):
        LatentMap.inspect(short, 4, 10)
    nan = tmp_path / "nan.npz"
    np.savez(nan, descriptors=np.full((3, 4), np.nan, np.float16), lat=np.zeros(3), lon=np.zeros(3))
    with pytest.raises(BundleError, match="NaN"):
        LatentMap.inspect(nan, 4, 3)


def _npy_header(shape, dtype) -> bytes:
    out = io.BytesIO()  # the magic and the header, as numpy writes them before an array's bytes
    np.lib.format.write_array_header_1_0(out, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
    return out.getvalue()
