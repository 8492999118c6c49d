"""The browser side of the service: the page at ``/``, its ES modules, local ``/docs``, the model.

:func:`add_web_client` adds to an app:

- ``GET /``: the demo page (``static/index.html``); ``/static/...``: its files (``facetrack.js``,
  ``fba.js``, ``player.js``, ...), shipped inside the package, no CDN and no build step;
- ``GET /docs`` and ``GET /redoc``: FastAPI's documentation pages with their JavaScript and CSS
  served from the ``fastapi-offline`` package's files (Swagger UI 5, ReDoc 2; MIT/Apache-2.0),
  so they work without network access;
- ``GET /v1/model/candide3``: the CANDIDE-3 mesh as the far-end player needs it, built at run
  time from ``FACETRACK_DATA_DIR`` (the mesh is research data: it is never in the package).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["STATIC_DIR", "add_web_client", "candide3_model"]

#: The page and its modules, inside the package (``package-data`` in ``pyproject.toml``).
STATIC_DIR = Path(__file__).resolve().parent / "static"
_DOCS_STATIC = "/static-docs"


def _docs_assets() -> Path:
    import fastapi_offline

    return Path(fastapi_offline.__file__).resolve().parent / "static"


@lru_cache(maxsize=4)
def _candide3_cached(wfm_path: str, fdp_path: str, mtime: float) -> dict[str, Any]:
    from service.core.candide import load_wfm
    from service.fap.faps import FAP_INFO
    from service.fap.fapu import load_feature_map

    wfm = load_wfm(wfm_path)
    fmap = load_feature_map(fdp_path)
    units = {}
    for number, unit in sorted(wfm.fap_units().items()):
        units[str(number)] = {
            "indices": unit.indices.tolist(),
            "displacements": unit.displacements.tolist(),
        }
    faps = {}
    for f, info in FAP_INFO.items():
        faps[str(int(f))] = {
            "name": info.name,
            "fapu": info.fapu.value if info.fapu is not None else None,
            "axis": info.axis,
            "sign": info.sign,
            "feature_point": info.feature_point,
        }
    return {
        "name": "CANDIDE-3",
        "n_vertices": wfm.n_vertices,
        "vertices": wfm.vertices.tolist(),
        "faces": wfm.faces.tolist(),
        "fap_units": units,
        "faps": faps,
        "feature_points": {k: list(v) for k, v in fmap.points.items()},
        "projection": (
            "weak perspective: x = s (R v)_x + tx, y = -s (R v)_y + ty, "
            "R = Rz(rz) Ry(ry) Rx(rx); FAPs 48/49/50 are rx/ry/rz in 1e-5 rad"
        ),
    }


def candide3_model() -> dict[str, Any]:
    """The CANDIDE-3 model as JSON for the JavaScript player (``player.js``).

    Returns
    -------
    dict
        ``vertices`` (113 x 3, the neutral ``s_bar``), ``faces`` (184 x 3 vertex indices),
        ``fap_units`` (FAP number -> ``indices`` and ``displacements`` (K x 3) per unit of the
        parameter, as in the ``.wfm`` file), ``faps`` (FAP number -> ``fapu``, ``axis``,
        ``sign``, ``feature_point``: the standard's table), ``feature_points`` (MPEG-4 feature
        point -> CANDIDE-3 vertices whose mean it is).

    Raises
    ------
    FileNotFoundError
        When ``FACETRACK_DATA_DIR`` does not hold the model.
    """
    from service.settings import candide_path, data_dir

    wfm = candide_path()
    fdp = data_dir() / "candide3" / "mpeg4_fdp_to_candide3.csv"
    for p in (wfm, fdp):
        if not p.is_file():
            raise FileNotFoundError(f"{p} not found (set FACETRACK_DATA_DIR)")
    mtime = max(wfm.stat().st_mtime, fdp.stat().st_mtime)
    return _candide3_cached(str(wfm), str(fdp), mtime)


def add_web_client(app: FastAPI) -> None:
    """Add the page, its static files, the offline ``/docs`` and ``/v1/model/candide3``.

    The app must be built with ``docs_url=None, redoc_url=None`` (these routes replace them).
    """
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.mount(_DOCS_STATIC, StaticFiles(directory=_docs_assets()), name="static-docs")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    @app.get("/v1/model/candide3", tags=["model"])
    async def get_candide3() -> JSONResponse:
        """The CANDIDE-3 mesh, FAP units and feature points the browser player animates."""
        try:
            body = candide3_model()
        except (FileNotFoundError, ValueError) as exc:
            raise HTTPException(503, f"CANDIDE-3 model unavailable: {exc}") from None
        return JSONResponse(body, headers={"Cache-Control": "public, max-age=3600"})

    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def docs(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{_DOCS_STATIC}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{_DOCS_STATIC}/swagger-ui.css",
            swagger_favicon_url=f"{root}{_DOCS_STATIC}/favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{_DOCS_STATIC}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{_DOCS_STATIC}/favicon.png",
            with_google_fonts=False,
        )
