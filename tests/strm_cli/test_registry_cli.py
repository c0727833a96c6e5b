"""`strm models ...` against a local registry directory, and the published JSON Schema."""

from __future__ import annotations

import json

import pytest

from model_registry.schema import DOCS_PATH, manifest_schema, schema_text
from registry_fixtures import CAMPUS, CAMPUS_POINT, CITY, pack
from strm_cli.main import main


@pytest.fixture
def cli(tmp_path, capsys):
    registry = tmp_path / "registry"

    def run(*argv: str, json_out: bool = False):
        args = ["models", "--registry", str(registry), *(["--json"] if json_out else []), *argv]
        code = main(args)
        out = capsys.readouterr()
        return code, (json.loads(out.out) if json_out and code == 0 else out.out), out.err
    return run


def test_models_commands_end_to_end(cli, bundles, tmp_path):
    code, out, _ = cli("upload", str(bundles.make("munich", 1, CITY)), "--alias", "production")
    assert code == 0 and "registered munich@1 (aliases: latest, production)" in out
    code, out, _ = cli("upload", str(bundles.make("munich", 1, CITY)), "--alias", "production")  # the same again
    assert code == 0 and out.startswith("already registered (this very bundle) munich@1")
    code, rec, _ = cli("upload", str(pack(bundles.make("tum", 1, CAMPUS), tmp_path / "tum.tar.gz")), json_out=True)
    assert code == 0 and rec["ref"] == "tum@1"
    cli("upload", str(bundles.make("munich", 2, CITY)))

    code, rows, _ = cli("list", json_out=True)
    assert [r["ref"] for r in rows] == ["munich@1", "munich@2", "tum@1"]
    code, out, _ = cli("list", "munich")
    assert code == 0 and out.splitlines()[0].startswith("REF") and "munich@2" in out and "tum" not in out

    code, shown, _ = cli("show", "munich", json_out=True)  # production
    assert shown["ref"] == "munich@1" and shown["manifest"]["name"] == "munich"
    code, shown, _ = cli("show", "munich@latest", json_out=True)
    assert shown["ref"] == "munich@2"

    code, found, _ = cli("resolve", str(CAMPUS_POINT[0]), str(CAMPUS_POINT[1]), json_out=True)
    assert [r["ref"] for r in found] == ["tum@1", "munich@1"]
    code, _, _ = cli("resolve", "0", "0")
    assert code == 3  # nothing covers it

    code, rec, _ = cli("alias", "munich", "production", "2", json_out=True)
    assert code == 0 and rec["ref"] == "munich@2" and "production" in rec["aliases"]
    code, out, _ = cli("alias", "munich", "production", "--remove")
    assert code == 0
    code, out, _ = cli("retire", "munich@1")
    assert code == 0 and "retired munich@1" in out
    code, rows, _ = cli("list", "--all", json_out=True)
    assert [(r["ref"], r["retired"]) for r in rows] == [("munich@1", True), ("munich@2", False), ("tum@1", False)]
    code, out, _ = cli("delete", "munich@1")
    assert code == 0
    code, out, err = cli("show", "munich@1")
    assert code == 1 and "no model 'munich@1'" in err
    code, report, _ = cli("gc", "--max-age", "0", json_out=True)
    assert code == 0 and set(report) == {"tmp_removed", "bundles_removed", "objects_removed"}


def test_rejected_upload_lists_every_reason(cli, bundles):
    b = bundles.make("broken", 1, (48.0, 170.0, 48.1, -170.0), edit=lambda m: m.update(latent_dim=8))
    code, _, err = cli("upload", str(b))
    assert code == 1 and "rejected" in err
    assert "antimeridian" in err and "axis 1 is 24, the manifest needs 8" in err
    assert err.count("\n  - ") >= 2


def test_published_schema_is_current():
    assert DOCS_PATH.read_text() == schema_text(), (
        "docs/bundle-manifest.schema.json is stale: run `strm models schema --out docs/bundle-manifest.schema.json`")


def test_schema_describes_every_manifest_field(bundles):
    schema = manifest_schema()
    manifest = json.loads((bundles.base / "manifest.json").read_text())
    assert set(manifest) <= set(schema["properties"])
    assert set(schema["required"]) <= set(manifest)
    assert schema["additionalProperties"] is False


def test_schema_command_prints_it(capsys):
    assert main(["models", "schema"]) == 0
    assert json.loads(capsys.readouterr().out) == manifest_schema()


def test_models_and_serve_share_one_default_registry(bundles, tmp_path, monkeypatch, capsys):
    # a bundle uploaded with no --registry is what `strm serve`, also given none, loads
    from model_registry import Registry
    from service.settings import ServiceSettings

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("STRM_REGISTRY_ROOT", raising=False)
    assert main(["models", "upload", str(bundles.make("munich", 1, CITY))]) == 0
    capsys.readouterr()
    served_root = ServiceSettings().registry_root
    reg = Registry(served_root)
    try:
        assert [r.ref for r in reg.list()] == ["munich@1"]
    finally:
        reg.close()
    monkeypatch.setenv("STRM_REGISTRY_ROOT", str(tmp_path / "elsewhere"))
    assert main(["models", "list"]) == 0 and "munich" not in capsys.readouterr().out
    assert ServiceSettings().registry_root == tmp_path / "elsewhere"
