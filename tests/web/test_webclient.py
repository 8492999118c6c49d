"""The web client's HTTP side: the page at /, its modules, offline /docs, /v1/model/candide3."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[2]
CDN = re.compile(r"https?://(?!127\.0\.0\.1|localhost)[^\s\"']+")


@pytest.fixture()
def client(app_factory):
    with TestClient(app_factory()) as c:
        yield c


def test_page_and_modules_are_served_without_cdn(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert '<script type="module" src="/static/demo.js">' in r.text
    for name in ("demo.js", "facetrack.js", "fba.js", "player.js", "demo.css"):
        s = client.get(f"/static/{name}")
        assert s.status_code == 200, name
        assert not CDN.search(s.text), f"{name} loads from the network: {CDN.search(s.text)}"
    assert "javascript" in client.get("/static/facetrack.js").headers["content-type"]
    assert not CDN.search(r.text)


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_load_their_assets_locally(client, path):
    r = client.get(path)
    assert r.status_code == 200
    assets = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert assets and not [a for a in assets if a.startswith("http")], assets
    for a in assets:
        if a.startswith("/static-docs/"):
            got = client.get(a)
            assert got.status_code == 200 and len(got.content) > 1000, a
    assert client.get("/openapi.json").json()["paths"]["/v1/model/candide3"]


def test_model_endpoint_builds_the_mesh_from_the_data_dir(client, wireframe):
    r = client.get("/v1/model/candide3")
    assert r.status_code == 200
    m = r.json()
    assert m["n_vertices"] == 113 and len(m["vertices"]) == 113 and len(m["faces"]) == 184
    assert m["vertices"] == wireframe.vertices.tolist()
    assert set(m["fap_units"]) == {str(k) for k in wireframe.fap_units()}
    assert m["faps"]["3"]["fapu"] == "MNS" and m["faps"]["48"]["fapu"] == "AU"
    assert m["feature_points"]["2.1"]


def test_model_endpoint_without_data_is_503(client, monkeypatch, tmp_path):
    monkeypatch.setenv("FACETRACK_DATA_DIR", str(tmp_path))
    r = client.get("/v1/model/candide3")
    assert r.status_code == 503 and "FACETRACK_DATA_DIR" in r.json()["detail"]


def test_static_files_hold_no_research_data():
    static = ROOT / "service" / "web" / "static"
    for p in static.iterdir():
        text = p.read_text()
        assert "CANDIDE-3 wireframe" not in text and "# VERTEX LIST" not in text, p
        # no vertex table: the player gets the mesh from /v1/model/candide3
        assert len(re.findall(r"-?\d+\.\d{3}", text)) < 50, p


@pytest.mark.slow
def test_wheel_ships_the_static_files(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "-w", str(tmp_path), str(ROOT)],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("facetrack-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for f in ("index.html", "demo.js", "facetrack.js", "fba.js", "player.js", "demo.css"):
        assert f"service/web/static/{f}" in names, f
    assert not [n for n in names if n.endswith((".wfm", ".mp4", ".npz"))]
