"""Static checks of docker/: the Dockerfile, compose file, nginx config and k8s manifests.

The structural checks need only PyYAML; the linters (hadolint, kubernetes-validate, nginx,
docker-compose) are used when installed and skipped otherwise. ``run_stack_test.sh`` installs
them, so CI's stack run always lints.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
K8S = DOCKER / "k8s"
K8S_FILES = sorted(p for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")


def _tool(name: str) -> str | None:
    """A linter on PATH, or installed beside this Python (the dev extras put hadolint and
    kubernetes-validate into the venv, which `.venv/bin/python -m pytest` has no PATH to)."""
    beside = Path(sys.executable).parent / name
    return shutil.which(name) or (str(beside) if beside.exists() else None)


HADOLINT = _tool("hadolint")
KUBERNETES_VALIDATE = _tool("kubernetes-validate")


def _dockerfile() -> str:
    return (DOCKER / "Dockerfile").read_text()


def _compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _k8s_docs() -> list[dict]:
    docs = []
    for path in K8S_FILES:
        docs.extend(d for d in yaml.safe_load_all(path.read_text()) if d)
    return docs


def _kind(kind: str, name: str = "facetrack") -> dict:
    (doc,) = [d for d in _k8s_docs() if d["kind"] == kind and d["metadata"]["name"] == name]
    return doc


# -- Dockerfile ----------------------------------------------------------------------------


def test_dockerfile_is_multi_stage_from_the_public_python_image():
    froms = re.findall(r"^FROM\s+(\S+)", _dockerfile(), flags=re.M)
    assert len(froms) >= 2
    assert all(f == "python:3.11-slim" for f in froms)


def test_dockerfile_runs_as_non_root_with_healthcheck_and_serve_cmd():
    text = _dockerfile()
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK\s.*readyz", text, flags=re.M | re.S)
    assert re.search(r"^STOPSIGNAL SIGTERM", text, flags=re.M)
    cmd = re.findall(r"^CMD\s+(.+)$", text, flags=re.M)[-1]
    assert cmd == '["facetrack", "serve", "--host", "0.0.0.0", "--port", "8000"]'


def test_dockerfile_copies_no_data_or_models():
    for line in re.findall(r"^(?:COPY|ADD)\s+(.+)$", _dockerfile(), flags=re.M):
        assert "data" not in line and "model" not in line, line


@pytest.mark.skipif(HADOLINT is None, reason="hadolint not installed")
def test_hadolint_clean():
    r = subprocess.run(
        [HADOLINT, str(DOCKER / "Dockerfile")], capture_output=True, text=True, check=False
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip() == ""


# -- compose --------------------------------------------------------------------------------


def test_compose_app_is_scalable_and_guarded():
    app = _compose()["services"]["app"]
    # --scale needs no fixed name and no fixed host port.
    assert "container_name" not in app
    assert "ports" not in app
    assert app["restart"] in ("unless-stopped", "always", "on-failure")
    assert "healthcheck" in app and "readyz" in " ".join(app["healthcheck"]["test"])
    assert app.get("mem_limit") and app.get("cpus")
    assert app.get("init") is True
    # The service's message limit, which `facetrack serve` also hands to uvicorn.
    assert "FACETRACK_MAX_MESSAGE_BYTES" in app["environment"]
    # Research data is mounted read-only, never copied.
    (data,) = [v for v in app["volumes"] if isinstance(v, dict) and v["target"] == "/data"]
    assert data["read_only"] is True


def test_compose_nginx_fronts_app_and_demo_client_is_optional():
    services = _compose()["services"]
    nginx = services["nginx"]
    assert nginx["depends_on"]["app"]["condition"] == "service_healthy"
    assert "healthcheck" in nginx and nginx["restart"] == "unless-stopped"
    assert all(p.startswith("${FACETRACK_BIND:-127.0.0.1}:") for p in nginx["ports"])
    assert services["client"]["profiles"] == ["demo"]


def test_nginx_conf_is_websocket_aware():
    conf = (DOCKER / "nginx" / "nginx.conf").read_text()
    conf += (DOCKER / "nginx" / "locations.conf").read_text()
    assert "proxy_http_version 1.1;" in conf
    assert "proxy_set_header Upgrade $http_upgrade;" in conf
    assert "proxy_set_header Connection $connection_upgrade;" in conf
    assert re.search(r"upstream facetrack \{[^}]*server app:8000", conf)
    assert re.search(r"proxy_read_timeout\s+\d{3,}s;", conf)


def test_rooms_relay_in_compose_and_nginx_keeps_the_host_port():
    services = _compose()["services"]
    app, redis = services["app"], services["redis"]
    assert app["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "redis://redis:6379" in app["environment"]["FACETRACK_ROOMS_REDIS_URL"]
    assert "ports" not in redis and redis["read_only"] is True
    assert "--save" in redis["command"] and "healthcheck" in redis
    # the same-origin rule compares Origin with Host: nginx must pass the port along
    assert "proxy_set_header Host $http_host;" in (DOCKER / "nginx" / "locations.conf").read_text()


def test_tls_overlay_terminates_in_nginx():
    tls = yaml.safe_load((DOCKER / "compose.tls.yaml").read_text())["services"]["nginx"]
    assert any(str(p).endswith(":443") for p in tls["ports"])
    conf = (DOCKER / "nginx" / "tls.conf").read_text()
    assert re.search(r"listen 443 ssl;", conf)
    assert "include /etc/nginx/facetrack/locations.conf;" in conf
    assert "include /etc/nginx/facetrack.d/*.conf;" in (DOCKER / "nginx" / "nginx.conf").read_text()


def test_k8s_rooms_relay():
    sts = _kind("StatefulSet", "facetrack-redis")
    svc = _kind("Service", "facetrack-redis")
    labels = sts["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"]["selector"].items() <= labels.items()
    url = _kind("ConfigMap", "facetrack-config")["data"]["FACETRACK_ROOMS_REDIS_URL"]
    assert url == f"redis://{svc['metadata']['name']}:{svc['spec']['ports'][0]['port']}/0"
    # the tracking Service must not select the relay's pods
    assert not _kind("Service")["spec"]["selector"].items() <= labels.items()


@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx not installed")
def test_nginx_conf_syntax(tmp_path):
    """`nginx -t` on the stack's config, with and without the TLS server (paths made local)."""
    import shutil as sh

    etc = tmp_path / "facetrack"
    sh.copytree(DOCKER / "nginx", etc)
    (tmp_path / "tls").mkdir()
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj",
         "/CN=localhost", "-keyout", str(tmp_path / "tls" / "key.pem"), "-out",
         str(tmp_path / "tls" / "cert.pem")], check=True, capture_output=True)  # fmt: skip
    for f in etc.glob("*.conf"):
        text = f.read_text().replace("/etc/nginx/facetrack/", f"{etc}/")
        text = text.replace("/etc/nginx/facetrack.d/", f"{tmp_path}/d/")
        text = text.replace("/etc/nginx/tls/", f"{tmp_path}/tls/")
        text = text.replace("server app:8000", "server 127.0.0.1:9")
        f.write_text(text.replace("pid /tmp/nginx.pid;", f"pid {tmp_path}/nginx.pid;"))
    for with_tls in (False, True):
        if with_tls:
            (tmp_path / "d").mkdir()
            sh.copy(etc / "tls.conf", tmp_path / "d" / "tls.conf")
        r = subprocess.run(["nginx", "-t", "-p", str(tmp_path), "-c", str(etc / "nginx.conf")],
                           capture_output=True, text=True, check=False)  # fmt: skip
        assert r.returncode == 0, r.stderr


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_compose_config_valid():
    # the build context folder is made by build_local.sh (git-ignored); compose checks it exists
    (DOCKER / "context").mkdir(exist_ok=True)
    r = subprocess.run(
        ["docker-compose", "-f", str(DOCKER / "compose.yaml"), "config", "--quiet"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr


# -- Kubernetes ---------------------------------------------------------------------------


def test_k8s_deployment_probes_hit_the_health_endpoints():
    dep = _kind("Deployment")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert c["resources"]["limits"] and c["resources"]["requests"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert pod["terminationGracePeriodSeconds"] >= 10
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert _kind("Service")["spec"]["selector"].items() <= labels.items()
    # The model is built from the read-only data volume, not baked into the image.
    (init,) = pod["initContainers"]
    assert init["command"][:3] == ["facetrack", "model", "build"]


def test_k8s_hpa_targets_the_deployment():
    hpa = _kind("HorizontalPodAutoscaler")
    assert hpa["apiVersion"] == "autoscaling/v2"
    assert hpa["spec"]["scaleTargetRef"]["name"] == _kind("Deployment")["metadata"]["name"]
    assert 2 <= hpa["spec"]["minReplicas"] < hpa["spec"]["maxReplicas"]


def test_k8s_configmap_names_only_facetrack_settings():
    from service.web.settings import WebSettings

    known = {f"FACETRACK_{n.upper()}" for n in WebSettings.__dataclass_fields__}
    known |= {"FACETRACK_DATA_DIR", "FACETRACK_MODEL_DIR"}
    known |= {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"}
    assert set(_kind("ConfigMap", "facetrack-config")["data"]) <= known


@pytest.mark.skipif(KUBERNETES_VALIDATE is None, reason="kubernetes-validate not installed")
def test_k8s_manifests_validate_against_the_api_schemas():
    r = subprocess.run(
        [KUBERNETES_VALIDATE, "--strict", *map(str, K8S_FILES)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("passed") == len(_k8s_docs())


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl not installed")
def test_k8s_kustomization_renders():
    r = subprocess.run(
        ["kubectl", "kustomize", str(K8S)], capture_output=True, text=True, check=False
    )
    assert r.returncode == 0, r.stderr
    kinds = {d["kind"] for d in yaml.safe_load_all(r.stdout) if d}
    assert {"Deployment", "Service", "HorizontalPodAutoscaler"} <= kinds
