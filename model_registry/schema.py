"""The bundle manifest's JSON Schema, published from the pydantic model.

`docs/bundle-manifest.schema.json` is this module's output; a test fails when the two
differ, and `strm models schema --out docs/bundle-manifest.schema.json` regenerates it.
"""

from __future__ import annotations

import json
from pathlib import Path

from strm.bundle.manifest import SCHEMA_VERSION, BundleManifest

SCHEMA_ID = f"urn:strm:bundle-manifest:v{SCHEMA_VERSION}"
DOCS_PATH = Path(__file__).resolve().parent.parent / "docs" / "bundle-manifest.schema.json"


def manifest_schema() -> dict:
    schema = BundleManifest.model_json_schema()
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID, **schema}


def schema_text() -> str:
    return json.dumps(manifest_schema(), indent=2, sort_keys=False) + "\n"


def write_schema(path: str | Path = DOCS_PATH) -> Path:
    path = Path(path)
    path.write_text(schema_text())
    return path
