"""deploy/: the manifests parse, and every port and STRM_* name they use exists in the service settings.

Docker and Kubernetes do not run here; these tests read the files (PyYAML) and check them against
`service.settings.ServiceSettings` and the REST app's routes.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from service.settings import ServiceSettings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
K8S = DEPLOY / "k8s"
FIELDS = {f"STRM_{name.upper()}" for name in ServiceSettings.model_fields}
DEFAULTS = ServiceSettings.model_fields
# Env names the manifests may set besides the settings: not ours, on purpose.
OTHER_ENV = {"OMP_NUM_THREADS", "PYTHONUNBUFFERED", "PATH"}
PLACEHOLDER_KEYS = json.dumps([{"name": "t", "sha256": "0" * 64, "scopes": ["admin"]}])


def k8s_docs() -> list[dict]:
    docs = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def of_kind(kind: str) -> list[dict]:
    return [d for d in k8s_docs() if d["kind"] == kind]


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())


def strm_services(c: dict) -> dict[str, dict]:
    return {name: s for name, s in c["services"].items() if s.get("image", "").startswith("strm")}


def settings_from(env: dict[str, str]) -> ServiceSettings:
    """What a replica started with this environment would run with (validates names and values)."""
    env = {k: v for k, v in env.items() if k.startswith("STRM_")}
    unknown = set(env) - FIELDS
    assert not unknown, f"not ServiceSettings fields: {sorted(unknown)}"
    if str(env.get("STRM_API_KEYS", "")).startswith("${"):
        env["STRM_API_KEYS"] = PLACEHOLDER_KEYS
    values = {}
    for k, v in env.items():
        name = k[len("STRM_"):].lower()
        v = str(v)
        if name in ("api_keys", "warm_models"):
            v = json.loads(v)
        values[name] = v
    return ServiceSettings(**values)


def rest_routes() -> set[str]:
    from service.metrics import Metrics
    from service.rest.app import create_app
    from service.rest.deps import served_routes

    app = create_app(SimpleNamespace(settings=ServiceSettings(allow_anonymous=True), metrics=Metrics()), None)
    return {getattr(r, "path", "") for r in served_routes(app)}


# ----------------------------------------------------------------------------- everything parses


def test_every_manifest_parses_and_names_a_kind():
    docs = k8s_docs()
    kinds = {d["kind"] for d in docs}
    assert {"Deployment", "Service", "HorizontalPodAutoscaler", "ConfigMap", "Secret", "StatefulSet"} <= kinds
    for d in docs:
        assert d.get("apiVersion") and d.get("metadata", {}).get("name"), d
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    listed = set(kust["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert compose()["services"] and yaml.safe_load((DEPLOY / "envoy.yaml").read_text())["static_resources"]


# ----------------------------------------------------------------------------- env names and values


def test_k8s_env_names_and_values_are_settings():
    cm = of_kind("ConfigMap")[0]["data"]
    secret = of_kind("Secret")[0]["stringData"]
    dep = of_kind("Deployment")[0]
    container = dep["spec"]["template"]["spec"]["containers"][0]
    refs = {r.get("configMapRef", r.get("secretRef"))["name"] for r in container["envFrom"]}
    assert refs == {of_kind("ConfigMap")[0]["metadata"]["name"], of_kind("Secret")[0]["metadata"]["name"]}
    extra = {e["name"]: e.get("value", "") for e in container.get("env", [])}
    assert set(extra) - FIELDS <= OTHER_ENV
    assert set(secret) == {"STRM_API_KEYS"} and not set(cm) & set(secret)  # keys never in the ConfigMap
    s = settings_from({**cm, **secret, **extra})
    assert s.session_backend == "redis" and s.registry_catalog == "redis"  # sessions survive a replica
    assert len(s.api_keys) >= 1


def test_compose_env_names_and_values_are_settings():
    c = compose()
    services = strm_services(c)
    assert len(services) >= 2, "two service replicas"
    assert "redis" in c["services"] and any("envoy" in s.get("image", "") for s in c["services"].values())
    for name, svc in services.items():
        env = svc["environment"]
        assert set(env) - FIELDS <= OTHER_ENV, name
        s = settings_from(env)
        assert s.session_backend == "redis" and "redis:6379" in s.redis_url, name
        assert s.registry_catalog == "redis", name
        mounts = [v.split(":")[1] for v in svc["volumes"]]
        assert str(s.registry_root) in mounts, f"{name}: the registry root is the shared volume"


# ----------------------------------------------------------------------------- ports


def _effective_ports(env: dict) -> tuple[int, int]:
    s = settings_from(env)
    return s.rest_port, s.grpc_port


def test_k8s_ports_probes_and_services_line_up_with_the_settings():
    cm = of_kind("ConfigMap")[0]["data"]
    rest_port, grpc_port = _effective_ports({**cm, "STRM_API_KEYS": PLACEHOLDER_KEYS})
    dep = of_kind("Deployment")[0]
    pod = dep["spec"]["template"]
    container = pod["spec"]["containers"][0]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"rest": rest_port, "grpc": grpc_port}
    routes = rest_routes()
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        get = container[probe]["httpGet"]
        assert get["port"] in ports and get["path"] in routes, probe
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    ann = pod["metadata"]["annotations"]
    assert int(ann["prometheus.io/port"]) == rest_port and ann["prometheus.io/path"] in routes
    labels = pod["metadata"]["labels"]
    grpc_services = []
    for svc in of_kind("Service"):
        if svc["metadata"]["name"] == "redis":
            continue
        assert svc["spec"]["selector"].items() <= labels.items(), svc["metadata"]["name"]
        for p in svc["spec"]["ports"]:
            assert p["targetPort"] in ports, p
            assert p["port"] == ports[p["targetPort"]]
            if p["targetPort"] == "grpc":
                assert p["appProtocol"] == "grpc"
                grpc_services.append(svc)
    assert any(s["spec"].get("clusterIP") == "None" for s in grpc_services), "a headless Service for gRPC balancing"
    # the shutdown grace fits in the pod's termination grace period
    assert pod["spec"]["terminationGracePeriodSeconds"] > settings_from({**cm, "STRM_API_KEYS": PLACEHOLDER_KEYS}).shutdown_grace_s
    assert pod["spec"]["securityContext"]["runAsNonRoot"] is True


def test_hpa_and_redis():
    hpa = of_kind("HorizontalPodAutoscaler")[0]
    dep = of_kind("Deployment")[0]
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": dep["metadata"]["name"]}
    assert hpa["spec"]["minReplicas"] >= 2 and hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
    cm = of_kind("ConfigMap")[0]["data"]
    redis_host, redis_port = re.match(r"redis://([^:/]+):(\d+)", cm["STRM_REDIS_URL"]).groups()
    svc = next(s for s in of_kind("Service") if s["metadata"]["name"] == redis_host)
    assert any(p["port"] == int(redis_port) for p in svc["spec"]["ports"])


def test_envoy_routes_to_the_replicas_on_their_ports():
    c = compose()
    services = strm_services(c)
    envoy = yaml.safe_load((DEPLOY / "envoy.yaml").read_text())
    clusters = {cl["name"]: cl for cl in envoy["static_resources"]["clusters"]}
    for svc in services.values():
        rest_port, grpc_port = _effective_ports(svc["environment"])
        assert {str(rest_port), str(grpc_port)} <= {str(p) for p in svc["expose"]}
    for cname, port_of in (("strm_grpc", lambda s: _effective_ports(s["environment"])[1]),
                           ("strm_rest", lambda s: _effective_ports(s["environment"])[0])):
        endpoints = {(e["endpoint"]["address"]["socket_address"]["address"],
                      e["endpoint"]["address"]["socket_address"]["port_value"])
                     for group in clusters[cname]["load_assignment"]["endpoints"] for e in group["lb_endpoints"]}
        assert endpoints == {(name, port_of(s)) for name, s in services.items()}, cname
    grpc = clusters["strm_grpc"]
    assert "http2_protocol_options" in json.dumps(grpc), "gRPC upstreams speak HTTP/2"
    assert "grpc_health_check" in grpc["health_checks"][0]
    assert clusters["strm_rest"]["health_checks"][0]["http_health_check"]["path"] in rest_routes()
    listeners = {ln["name"]: ln["address"]["socket_address"]["port_value"] for ln in envoy["static_resources"]["listeners"]}
    published = {int(p.split(":")[0]) for p in next(s for s in c["services"].values() if "envoy" in s.get("image", ""))["ports"]}
    assert set(listeners.values()) == published
    mount = next(s for s in c["services"].values() if "envoy" in s.get("image", ""))["volumes"][0].split(":")[0]
    assert (DEPLOY / mount).resolve() == (DEPLOY / "envoy.yaml").resolve()


# ----------------------------------------------------------------------------- the Dockerfile


def _stages(text: str) -> dict[str, str]:
    stages, name = {}, None
    for line in text.splitlines():
        if line.lstrip().startswith("#"):
            continue
        m = re.match(r"FROM\s+\S+(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            name = m.group(1) or f"stage{len(stages)}"
            stages[name] = ""
        elif name:
            stages[name] += line + "\n"
    return stages


def test_dockerfile_is_multistage_non_root_torch_free_with_a_healthcheck():
    text = (DEPLOY / "Dockerfile").read_text()
    stages = _stages(text)
    assert {"build", "serve"} <= set(stages) and len(stages) >= 2
    serve, build = stages["serve"], stages["build"]
    assert "torch" not in serve.lower() and "[train" not in build + serve
    assert 'import torch"' in build  # the build proves torch is absent from the serving virtualenv
    for extra_only in ("matplotlib", "rasterio", "h5py"):  # ... and the data extra's libraries
        assert f'! /opt/strm/bin/python -c "import {extra_only}"' in build, extra_only
    users = re.findall(r"^USER\s+(\S+)", serve, re.M)
    assert users and users[-1].split(":")[0] not in ("0", "root")
    assert re.search(r"^HEALTHCHECK .*", serve, re.M) and "/healthz" in serve and "/healthz" in rest_routes()
    exposed = {int(p) for line in re.findall(r"^EXPOSE\s+(.+)$", serve, re.M) for p in line.split()}
    env = dict(re.findall(r"(STRM_[A-Z_]+)=(\S+)", serve))
    assert set(env) <= FIELDS | OTHER_ENV
    assert exposed == {int(env.get("STRM_REST_PORT", DEFAULTS["rest_port"].default)),
                       int(env.get("STRM_GRPC_PORT", DEFAULTS["grpc_port"].default))}
    # the wire contract's code is generated once, by building ./protos (strm-protos); grpcio-tools is a
    # build requirement there and the build proves it is absent from the serving virtualenv
    assert re.search(r"pip install [^\n]*\./protos\b", build)
    assert 'import grpc_tools"' in build and "STRM_PROTOS_DIR" not in text and "service.protos" not in text


@pytest.mark.parametrize("bad", ["STRM_GRPC_PROT", "STRM_SESION_BACKEND"])
def test_a_misspelt_env_name_is_caught(bad):
    with pytest.raises(AssertionError):
        settings_from({bad: "1"})


# ----------------------------------------------------------------------------- deploy/ray: a cluster for `strm tune`


def _tune_pins() -> dict[str, str]:
    """pyproject.toml's [tune] extra, name -> requirement."""
    import tomllib

    extra = tomllib.loads((DEPLOY.parent / "pyproject.toml").read_text())["project"]["optional-dependencies"]["tune"]
    return {re.split(r"[\[<>=]", req)[0]: req for req in extra if not req.startswith("strm")}


def test_the_tune_image_installs_the_tune_extras_pins_and_runs_as_a_user():
    stage = _stages((DEPLOY / "Dockerfile").read_text())["tune"]
    for req in _tune_pins().values():
        assert f'"{req}"' in stage, req
    users = re.findall(r"^USER\s+(\S+)", stage, re.M)
    assert users and users[-1].split(":")[0] not in ("0", "root")
    assert "strm tune --help" in stage


def test_the_ray_compose_file_has_a_head_and_workers_of_the_tune_image_on_a_shared_volume():
    c = yaml.safe_load((DEPLOY / "ray" / "docker-compose.yml").read_text())
    head, worker = c["services"]["ray-head"], c["services"]["ray-worker"]
    for node in (head, worker):
        assert node["image"] == "strm-tune:latest"
        assert "tune-data:/data" in node["volumes"]
    assert "--head" in head["command"] and "--port=6379" in head["command"]
    assert "--address=ray-head:6379" in worker["command"]
    assert worker["depends_on"]["ray-head"]["condition"] == "service_healthy"
    assert worker["deploy"]["replicas"] >= 1 and "tune-data" in c["volumes"]


def test_the_kuberay_cluster_matches_the_pinned_ray_and_shares_one_volume():
    docs = [d for d in yaml.safe_load_all((DEPLOY / "ray" / "raycluster.yaml").read_text()) if d]
    cluster = next(d for d in docs if d["kind"] == "RayCluster")
    claim = next(d for d in docs if d["kind"] == "PersistentVolumeClaim")
    assert cluster["apiVersion"] == "ray.io/v1"
    assert _tune_pins()["ray"].endswith("==" + cluster["spec"]["rayVersion"])
    assert "ReadWriteMany" in claim["spec"]["accessModes"]
    pods = [cluster["spec"]["headGroupSpec"]["template"]["spec"],
            *[g["template"]["spec"] for g in cluster["spec"]["workerGroupSpecs"]]]
    for pod in pods:
        assert pod["securityContext"]["runAsUser"] != 0
        claims = {v["persistentVolumeClaim"]["claimName"] for v in pod["volumes"] if "persistentVolumeClaim" in v}
        assert claims == {claim["metadata"]["name"]}
        (container,) = pod["containers"]
        assert container["image"] == "strm-tune:latest"
        assert {"mountPath": "/data", "name": "data"} in container["volumeMounts"]
        assert container["resources"]["limits"]["cpu"] == container["resources"]["requests"]["cpu"]


def test_the_proxy_does_not_expose_metrics():
    envoy = yaml.safe_load((DEPLOY / "envoy.yaml").read_text())
    rest = next(ln for ln in envoy["static_resources"]["listeners"] if ln["name"] != "grpc" and "rest" in yaml.safe_dump(ln))
    routes = rest["filter_chains"][0]["filters"][0]["typed_config"]["route_config"]["virtual_hosts"][0]["routes"]
    first = next(r for r in routes if r["match"].get("path") == "/metrics" or r["match"].get("prefix") == "/")
    assert first["match"].get("path") == "/metrics" and first["direct_response"]["status"] == 404
