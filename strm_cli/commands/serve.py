"""strm serve: the localisation service, REST (:8080) and gRPC (:50051) in one process."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the localisation service (REST + gRPC in one process)",
        description="Configuration comes from STRM_* environment variables and an optional TOML/JSON file "
        "(see service/settings.py); the flags below override both. SIGTERM drains and stops.",
    )
    p.add_argument("--config", help="TOML or JSON settings file (also STRM_CONFIG_FILE)")
    p.add_argument("--host", help="listen address (default 0.0.0.0)")
    p.add_argument("--rest-port", type=int, help="REST port (default 8080; 0 = any free port)")
    p.add_argument("--grpc-port", type=int, help="gRPC port (default 50051; 0 = any free port)")
    p.add_argument("--registry", help="model registry directory (STRM_REGISTRY_ROOT)")
    p.add_argument("--port-file", help="write {rest, grpc, pid} as JSON here once listening")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from service.server import run as run_server
    from service.settings import load_settings

    overrides = {k: v for k, v in (("host", args.host), ("rest_port", args.rest_port), ("grpc_port", args.grpc_port),
                                   ("registry_root", args.registry)) if v is not None}
    return run_server(load_settings(args.config, **overrides), port_file=args.port_file)
