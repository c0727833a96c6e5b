"""strm models upload|list|show|resolve|alias|retire|delete|gc|schema

Works against a local registry directory (`--registry DIR`, default $STRM_REGISTRY_ROOT or
./.strm-registry, the same one `strm serve` reads) with its SQLite catalog, or the shared Redis catalog (`--catalog redis`),
or against a running service (`--server URL`, its REST address, with `--api-key KEY`,
default $STRM_API_KEY: `localize` scope to read, `admin` to upload, alias and delete).

Every handler talks to a *target* returned by `open_target(args)`: anything with the
methods of `RegistryTarget` below. `model_registry.Registry` is the local one; `RemoteTarget`
adapts the REST client (`strm_client.rest.RestClient`) to it. Records may be `ModelRecord`s
or plain dicts shaped like `ModelRecord.summary()`. The service's API has no retire, alias
removal or gc: against a server those actions say so and exit 1.
"""

from __future__ import annotations

import argparse
import builtins
import json
import os
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any, NoReturn, Protocol


class RegistryTarget(Protocol):
    def upload(self, bundle_path: str, aliases: Sequence[str] = ()) -> Any: ...
    def list(self, name: str | None = None, include_retired: bool = False) -> list: ...
    def get(self, ref: str) -> Any: ...
    def resolve(self, lat: float, lon: float) -> builtins.list: ...
    def set_alias(self, name: str, alias: str, version: int) -> Any: ...
    def remove_alias(self, name: str, alias: str) -> None: ...
    def retire(self, ref: str) -> Any: ...
    def delete(self, ref: str) -> None: ...
    def close(self) -> None: ...


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("models", help="the model registry: upload, list, show, resolve, alias, delete")
    from model_registry import DEFAULT_REGISTRY_ROOT

    p.add_argument("--registry", default=os.environ.get("STRM_REGISTRY_ROOT", str(DEFAULT_REGISTRY_ROOT)),
                   help=f"registry directory (default: $STRM_REGISTRY_ROOT or ./{DEFAULT_REGISTRY_ROOT}, as for strm serve)")
    p.add_argument("--catalog", choices=("sqlite", "redis"), default=os.environ.get("STRM_REGISTRY_CATALOG", "sqlite"),
                   help="catalog backend (default: sqlite, in the registry directory)")
    p.add_argument("--redis-url", default=os.environ.get("STRM_REDIS_URL"), help="Redis URL for --catalog redis")
    p.add_argument("--redis-prefix", default=os.environ.get("STRM_REGISTRY_PREFIX", "strm:registry"),
                   help="Redis key prefix for --catalog redis")
    p.add_argument("--server", metavar="URL", default=None,
                   help="act on a running service (its REST address, e.g. http://127.0.0.1:8080) instead of --registry")
    p.add_argument("--api-key", metavar="KEY", default=None,
                   help="API key for --server (default: $STRM_API_KEY)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sub = p.add_subparsers(dest="models_command", metavar="ACTION", required=True)

    s = sub.add_parser("upload", help="validate and register a bundle directory or .tar.gz")
    s.add_argument("bundle")
    s.add_argument("--alias", action="append", default=[], help="also point this alias at it (repeatable)")
    s.set_defaults(handler=_upload)

    s = sub.add_parser("list", help="list versions")
    s.add_argument("name", nargs="?")
    s.add_argument("--all", action="store_true", help="include retired versions")
    s.set_defaults(handler=_list)

    s = sub.add_parser("show", help="one version's record and manifest: NAME, NAME@VERSION or NAME@ALIAS")
    s.add_argument("ref")
    s.set_defaults(handler=_show)

    s = sub.add_parser("resolve", help="the models serving a position, most specific first")
    s.add_argument("lat", type=float)
    s.add_argument("lon", type=float)
    s.set_defaults(handler=_resolve)

    s = sub.add_parser("alias", help="point NAME@ALIAS at VERSION (or --remove it)")
    s.add_argument("name")
    s.add_argument("alias")
    s.add_argument("version", type=int, nargs="?")
    s.add_argument("--remove", action="store_true")
    s.set_defaults(handler=_alias)

    s = sub.add_parser("retire", help="stop serving a version (kept, listed with --all)")
    s.add_argument("ref")
    s.set_defaults(handler=_retire)

    s = sub.add_parser("delete", help="remove a version and its artifacts")
    s.add_argument("ref")
    s.set_defaults(handler=_delete)

    s = sub.add_parser("gc", help="remove staging leftovers and unreferenced artifacts")
    s.add_argument("--max-age", type=float, default=3600.0, help="only what is older than this, seconds")
    s.set_defaults(handler=_gc)

    s = sub.add_parser("schema", help="print (or --out write) the bundle manifest's JSON Schema")
    s.add_argument("--out")
    s.set_defaults(handler=_schema)


def open_target(args: argparse.Namespace) -> RegistryTarget:
    """The registry the command acts on: a service's (`--server`) or a local one."""
    if getattr(args, "server", None):
        from strm_client.rest import RestClient  # lazily: the local commands need no HTTP client

        return RemoteTarget(RestClient(args.server, api_key=args.api_key, timeout_s=300.0), args.server)
    from model_registry import Registry

    return Registry(args.registry, catalog=args.catalog, redis_url=args.redis_url, redis_prefix=args.redis_prefix,
                    cache_budget_bytes=0)


class RemoteTarget:
    """`RegistryTarget` over a running service's REST API (a `strm_client.rest.RestClient`).

    Records come back as dicts shaped like `ModelRecord.summary()` (without the server-side
    manifest_sha256 and artifact_dir); `get` adds the manifest. Server errors propagate as
    `RestError`, which `strm_cli.main` prints; an unreachable server is a `STRMError`.
    """

    def __init__(self, client: Any, url: str):
        self.client = client
        self.url = url

    @staticmethod
    def _summary(model: Any, with_manifest: bool = False) -> dict:
        m = model.manifest or {}
        b = model.region
        s = {"ref": model.ref, "name": model.name, "version": model.version, "aliases": list(model.aliases),
             "retired": model.retired, "created_at": model.created_at or str(m.get("created_at", "")),
             "arch": model.arch, "region_bbox": [b.min_lat, b.min_lon, b.max_lat, b.max_lon],
             "seq_len": model.seq_len, "frame_interval_s": model.frame_interval_s, "with_recon": model.with_recon,
             "metrics": m.get("metrics")}
        if with_manifest:
            s["manifest"] = m
        return s

    def _call(self, fn, *a, **kw):
        import httpx

        try:
            return fn(*a, **kw)
        except httpx.TransportError as exc:
            from strm.bundle.errors import STRMError

            raise STRMError(f"cannot reach the service at {self.url}: {str(exc) or type(exc).__name__}") from None

    def _unsupported(self, what: str, hint: str) -> NoReturn:
        from strm.bundle.errors import STRMError

        raise STRMError(f"the service's API has no way to {what}; run it on the registry directory instead "
                        f"(strm models --registry DIR {hint})")

    def upload(self, bundle_path: str, aliases: Sequence[str] = ()) -> dict:
        # A directory is packed as .tar.gz by the client (strm_client.bundle), an archive sent as is.
        try:
            return self._summary(self._call(self.client.upload_model, bundle_path, aliases=list(aliases)))
        except FileNotFoundError as exc:  # neither a bundle directory nor a .tar.gz
            from strm.bundle.errors import STRMError

            raise STRMError(str(exc)) from None

    def list(self, name: str | None = None, include_retired: bool = False) -> list:
        return [self._summary(m) for m in self._call(self.client.list_models, name, include_retired=include_retired)]

    def get(self, ref: str) -> dict:
        return self._summary(self._call(self.client.get_model, ref), with_manifest=True)

    def resolve(self, lat: float, lon: float) -> builtins.list:
        return [self._summary(m) for m in self._call(self.client.resolve, lat, lon)]

    def set_alias(self, name: str, alias: str, version: int) -> dict:
        return self._summary(self._call(self.client.set_alias, name, alias, version))

    def remove_alias(self, name: str, alias: str) -> None:
        self._unsupported("remove an alias", f"alias {name} {alias} --remove")

    def retire(self, ref: str) -> dict:
        self._unsupported("retire a version", f"retire {ref}")

    def delete(self, ref: str) -> None:
        self._call(self.client.delete_model, ref)

    def gc(self, max_age_s: float = 3600.0):
        self._unsupported("collect garbage", "gc")

    def close(self) -> None:
        self.client.close()


def summary(record: Any) -> dict:
    return record if isinstance(record, dict) else record.summary()


def _table(records: list) -> str:
    rows = [summary(r) for r in records]
    if not rows:
        return "(none)"
    head = ("REF", "ALIASES", "RETIRED", "REGION (min_lat min_lon max_lat max_lon)", "REGISTERED")
    body = [(r["ref"], ",".join(r["aliases"]) or "-", "yes" if r["retired"] else "",
             " ".join(f"{v:.5f}" for v in r["region_bbox"]), r["created_at"][:19]) for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(line, widths)).rstrip() for line in (head, *body))


def _emit(args: argparse.Namespace, data: Any, text: str) -> None:
    print(json.dumps(data, indent=2, default=str) if args.json else text)


def _with_target(fn):
    def run(args: argparse.Namespace) -> int:
        target = open_target(args)
        try:
            return fn(args, target) or 0
        finally:
            target.close()
    return run


@_with_target
def _upload(args, target) -> int:
    from model_registry.errors import ValidationFailed

    started = datetime.now(UTC)
    try:
        rec = target.upload(args.bundle, aliases=args.alias)
    except ValidationFailed as exc:
        print(f"strm models upload: {exc.subject} rejected:", file=sys.stderr)
        for reason in exc.reasons:
            print(f"  - {reason}", file=sys.stderr)
        return 1
    s = summary(rec)
    try:
        created = datetime.fromisoformat(str(s.get("created_at", "")))
        before = (created if created.tzinfo else created.replace(tzinfo=UTC)) < started
    except (TypeError, ValueError):  # a server that does not say when: take it as new
        before = False
    # An identical bundle under the same version is the version already there: nothing was added.
    verb = "already registered (this very bundle)" if before else "registered"
    _emit(args, s, f"{verb} {s['ref']} (aliases: {', '.join(s['aliases']) or '-'})")
    return 0


@_with_target
def _list(args, target) -> int:
    recs = target.list(args.name, include_retired=args.all)
    _emit(args, [summary(r) for r in recs], _table(recs))
    return 0


@_with_target
def _show(args, target) -> int:
    rec = target.get(args.ref)
    s = summary(rec)
    manifest = rec["manifest"] if isinstance(rec, dict) else json.loads(rec.manifest.model_dump_json())
    data = {**s, "manifest": manifest}
    _emit(args, data, json.dumps(data, indent=2, default=str))
    return 0


@_with_target
def _resolve(args, target) -> int:
    recs = target.resolve(args.lat, args.lon)
    _emit(args, [summary(r) for r in recs], _table(recs))
    return 0 if recs else 3  # 3: nothing covers the position


@_with_target
def _alias(args, target) -> int:
    if args.remove:
        target.remove_alias(args.name, args.alias)
        _emit(args, {"removed": f"{args.name}@{args.alias}"}, f"removed {args.name}@{args.alias}")
        return 0
    if args.version is None:
        print("strm models alias: give VERSION, or --remove", file=sys.stderr)
        return 2
    rec = target.set_alias(args.name, args.alias, args.version)
    _emit(args, summary(rec), f"{args.name}@{args.alias} -> {summary(rec)['ref']}")
    return 0


@_with_target
def _retire(args, target) -> int:
    rec = target.retire(args.ref)
    _emit(args, summary(rec), f"retired {summary(rec)['ref']}")
    return 0


@_with_target
def _delete(args, target) -> int:
    target.delete(args.ref)
    _emit(args, {"deleted": args.ref}, f"deleted {args.ref}")
    return 0


@_with_target
def _gc(args, target) -> int:
    report = target.gc(max_age_s=args.max_age)
    _emit(args, report._asdict(), ", ".join(f"{k}={v}" for k, v in report._asdict().items()))
    return 0


def _schema(args) -> int:
    from model_registry.schema import schema_text, write_schema

    if args.out:
        print(f"wrote {write_schema(args.out)}")
    else:
        sys.stdout.write(schema_text())
    return 0
