# facetrack service image.
#
# Build context (docker/build_local.sh fills docker/context/ this way):
#   wheels/   every dependency as a wheel, and requirements.txt, the project's dependency list
#   app/      the facetrack wheel itself
# Elsewhere `docker/build_local.sh context` makes the same folder (it only needs pip and git):
# it runs `pip wheel --no-deps -w docker/context/app .`, writes the [project] dependencies to
# wheels/requirements.txt and `pip download --only-binary=:all:`s them into wheels/;
# then: docker build -t facetrack:latest -f docker/Dockerfile docker/context
#
# Nothing from the research data or a trained model is in the image: mount the data directory
# at /data (read-only) and a model directory at /models; `facetrack serve` builds the default
# model into /models at start when it is absent (or run `facetrack model build` once).

FROM python:3.11-slim AS build
LABEL org.facetrack.stage="build"
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_INDEX=1 \
    PIP_FIND_LINKS=/wheels
# matplotlib (with pillow, fonttools, ...: ~95 MB) only draws `facetrack track --plot`
# pictures, never used by the server: left out unless --build-arg WITH_PLOTS=1.
ARG WITH_PLOTS=0
# Dependencies first, in their own layer: a change to the service's code reuses it.
COPY wheels/ /wheels/
# Install from the copied wheels only, then drop what a server never runs: the test suites
# vendored in numpy/scipy; byte-code is compiled once, so start-up never writes it.
RUN if [ "$WITH_PLOTS" = 1 ]; then cp /wheels/requirements.txt /tmp/req.txt; \
    else grep -v -i '^matplotlib' /wheels/requirements.txt > /tmp/req.txt; fi \
    && python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-compile -r /tmp/req.txt \
    && find /opt/venv -depth -type d \( -name tests -o -name __pycache__ \) \
        -path '*/site-packages/*' -exec rm -rf {} + \
    && /opt/venv/bin/python3 -m compileall -q -j 0 /opt/venv/lib
COPY app/ /app/
RUN /opt/venv/bin/pip install --no-deps /app/facetrack-*.whl \
    && /opt/venv/bin/pip uninstall --yes pip setuptools
# Compile the numba feature kernels once, here; each container copies them into its writable
# cache (NUMBA_CACHE_DIR, a tmpfs) at start instead of compiling them (~3 s).
RUN NUMBA_CACHE_DIR=/opt/numba-seed /opt/venv/bin/python3 -c \
        "from service.core.features import warm_up; warm_up()"

FROM python:3.11-slim
LABEL org.facetrack.stage="runtime" \
      org.opencontainers.image.title="facetrack" \
      org.opencontainers.image.description="CANDIDE-3 face tracking service with MPEG-4 FBA output"
# An unprivileged user with a fixed uid, so mounted volumes can be chowned to it.
RUN groupadd --system --gid 10001 facetrack \
    && useradd --system --uid 10001 --gid facetrack --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin facetrack \
    && mkdir -p /models /data /out \
    && chown facetrack:facetrack /models /out
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/numba-seed /opt/numba-seed
# Configuration is environment only (FACETRACK_* is read by the service's settings).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    FACETRACK_NUMBA_CACHE_SEED=/opt/numba-seed \
    FACETRACK_DATA_DIR=/data \
    FACETRACK_MODEL_DIR=/models
VOLUME ["/models"]
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000
# /readyz answers 200 once the model is loaded; the check uses the Python already here.
HEALTHCHECK --interval=10s --timeout=3s --start-period=180s --retries=3 \
    CMD ["python3", "-c", "import sys, urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
# uvicorn traps SIGTERM: it stops accepting, closes live WebSockets (the service ends their
# FBA streams) and runs the lifespan shutdown within --timeout-graceful-shutdown.
STOPSIGNAL SIGTERM
CMD ["facetrack", "serve", "--host", "0.0.0.0", "--port", "8000"]
