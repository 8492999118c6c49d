#!/usr/bin/env bash
# Build the facetrack image on a machine that cannot pull base images.
#
# The Dockerfile (docker/Dockerfile) is the one that builds anywhere from the public
# `python:3.11-slim` image; this script supplies, on these machines, what a registry would:
#
#   daemon   install docker.io + docker-compose if missing, start dockerd if not running
#   base     make local stand-ins for `python:3.11-slim`, `nginx:1.22` and `redis:7.0` (the
#            compose stack's room relay) (debootstrap bookworm rootfs -> `docker import`),
#            skipped when the tags already exist
#   context  fill the git-ignored build context docker/context/: app/ the project's own wheel
#            (pip wheel --no-deps), wheels/ every dependency (pip download) and
#            wheels/requirements.txt (the project's dependency list)
#   image    docker build -t facetrack:latest -f docker/Dockerfile docker/context
#   all      daemon base context image (default)
#   stop     stop the dockerd this script started (nothing else)
#
# Environment: FACETRACK_IMAGE (default facetrack:latest), FACETRACK_DOCKER_STATE (default
# /tmp/facetrack-docker: dockerd pid/log, debootstrap cache), PIP (default: python3 -m pip).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
IMAGE="${FACETRACK_IMAGE:-facetrack:latest}"
STATE="${FACETRACK_DOCKER_STATE:-/tmp/facetrack-docker}"
CONTEXT="$HERE/context"
PIP="${PIP:-python3 -m pip}"
PY_BASE_TAG="python:3.11-slim"
NGINX_BASE_TAG="nginx:1.22"
REDIS_BASE_TAG="${FACETRACK_REDIS_IMAGE:-redis:7.0}"
mkdir -p "$STATE"

log() { printf '[build_local %(%H:%M:%S)T] %s\n' -1 "$*" >&2; }

ensure_packages() {
    local missing=()
    command -v dockerd >/dev/null || missing+=(docker.io)
    command -v docker-compose >/dev/null || missing+=(docker-compose)
    command -v debootstrap >/dev/null || missing+=(debootstrap)
    if ((${#missing[@]})); then
        log "apt-get install ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    fi
}

daemon_up() { docker info >/dev/null 2>&1; }

start_daemon() {
    ensure_packages
    if daemon_up; then
        log "dockerd already running"
        return
    fi
    log "starting dockerd (log $STATE/dockerd.log)"
    # setsid: the daemon must not die with the shell that started it, nor get its signals.
    setsid dockerd --pidfile "$STATE/dockerd.pid" >"$STATE/dockerd.log" 2>&1 </dev/null &
    echo $! >"$STATE/started-by-us"
    for _ in $(seq 1 60); do
        daemon_up && { log "dockerd ready"; return; }
        sleep 0.5
    done
    log "dockerd did not come up:"; tail -20 "$STATE/dockerd.log" >&2
    exit 1
}

stop_daemon() {
    if [[ ! -f "$STATE/started-by-us" ]]; then
        log "dockerd was not started by this script; leaving it alone"
        return
    fi
    local pid
    pid="$(cat "$STATE/started-by-us")"
    # Only that pid, and only while it is still a dockerd (a stale file must not kill others).
    if [[ "$(cat "/proc/$pid/comm" 2>/dev/null)" == dockerd ]]; then
        log "stopping dockerd (pid $pid)"
        kill -TERM "$pid"
        for _ in $(seq 1 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
        kill -0 "$pid" 2>/dev/null && { log "dockerd still up, SIGKILL"; kill -KILL "$pid"; }
    fi
    rm -f "$STATE/started-by-us"
    # dockerd normally stops its containerd itself; make sure of it for the one it started.
    if [[ -f /var/run/docker/containerd/containerd.pid ]]; then
        pid="$(cat /var/run/docker/containerd/containerd.pid)"
        if [[ "$(cat "/proc/$pid/comm" 2>/dev/null)" == containerd ]]; then
            kill -TERM "$pid" || true
        fi
    fi
}

# debootstrap a minimal bookworm rootfs with PACKAGES and docker-import it as TAG.
import_rootfs() {
    local tag="$1" packages="$2"; shift 2
    local mirror rootfs
    mirror="$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
    mirror="${mirror:-http://deb.debian.org/debian}"
    rootfs="$(mktemp -d "$STATE/rootfs.XXXXXX")"
    local cache="$STATE/debs/${tag//[:\/]/_}"
    mkdir -p "$cache"
    log "debootstrap bookworm +$packages -> $tag"
    debootstrap --variant=minbase --cache-dir="$cache" --include="$packages" \
        bookworm "$rootfs" "$mirror" >"$STATE/debootstrap-${tag//[:\/]/_}.log" 2>&1
    # What the official images leave out too: apt lists, docs, man pages, locales.
    rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin \
        "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
        "$rootfs"/usr/share/locale/* "$rootfs"/var/log/*.log
    local rc=0
    tar -C "$rootfs" --numeric-owner -c . | docker import "$@" - "$tag" >/dev/null || rc=$?
    rm -rf "$rootfs"
    return "$rc"
}

build_bases() {
    # The debootstraps are mostly downloads: run them side by side.
    local pids=()
    if ! docker image inspect "$PY_BASE_TAG" >/dev/null 2>&1; then
        # Stand-in for the official image: same tag, `python3`/`python` on PATH, venv works.
        import_rootfs "$PY_BASE_TAG" python3,python3-venv,python-is-python3 \
            --change 'ENV LANG=C.UTF-8' \
            --change 'ENV PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin' \
            --change 'CMD ["python3"]' &
        pids+=($!)
    else
        log "$PY_BASE_TAG present"
    fi
    if ! docker image inspect "$NGINX_BASE_TAG" >/dev/null 2>&1; then
        # Stand-in for the official nginx image; compose mounts a complete nginx.conf and sets
        # stop_signal (docker import cannot set STOPSIGNAL).
        import_rootfs "$NGINX_BASE_TAG" nginx-light \
            --change 'EXPOSE 80' \
            --change 'CMD ["nginx", "-g", "daemon off;"]' &
        pids+=($!)
    else
        log "$NGINX_BASE_TAG present"
    fi
    if ! docker image inspect "$REDIS_BASE_TAG" >/dev/null 2>&1; then
        # Stand-in for the official redis image (Debian's redis-server 7.0, user `redis`).
        import_rootfs "$REDIS_BASE_TAG" redis-server \
            --change 'EXPOSE 6379' \
            --change 'CMD ["redis-server"]' &
        pids+=($!)
    else
        log "$REDIS_BASE_TAG present"
    fi
    local pid rc=0
    for pid in "${pids[@]}"; do wait "$pid" || rc=1; done
    ((rc == 0)) || { log "base image build failed: see $STATE/debootstrap-*.log"; exit 1; }
}

build_context() {
    log "build context $CONTEXT"
    mkdir -p "$CONTEXT/wheels" "$CONTEXT/app"
    # Source as git sees it (tracked + untracked-not-ignored), never models/, out/ or data.
    local src
    src="$(mktemp -d "$STATE/src.XXXXXX")"
    (cd "$ROOT" && git ls-files -co --exclude-standard -- pyproject.toml README.md service client \
        | while read -r f; do if [[ -f "$f" ]]; then printf '%s\0' "$f"; fi; done \
        | xargs -0 cp --parents -t "$src")
    [[ -f "$src/README.md" ]] || echo "# facetrack" >"$src/README.md"
    # app/: the project's own wheel (changes often: its own small image layer).
    rm -f "$CONTEXT"/app/*.whl
    # (grep: this machine's pip config names local index folders that may be absent)
    $PIP wheel --quiet --no-deps --wheel-dir "$CONTEXT/app" "$src" 2>&1 \
        | { grep -v "is ignored: it is neither" || true; } >&2
    rm -rf "$src"
    local whl
    whl="$(find "$CONTEXT/app" -name 'facetrack-*.whl' | head -1)"
    # wheels/: every runtime dependency as a binary wheel for this platform (Python 3.11), and
    # requirements.txt, the project's own dependency list, read back from the wheel.
    python3 - "$whl" >"$CONTEXT/requirements.new" <<'PY'
import sys, zipfile
from email.parser import Parser
with zipfile.ZipFile(sys.argv[1]) as z:
    meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
    msg = Parser().parsestr(z.read(meta).decode())
for req in msg.get_all("Requires-Dist") or []:
    # the base (client) dependencies and the service's `server` extra, without the marker
    # (other markers are left to the image's pip; an extra's own markers are dropped)
    name, _, marker = req.partition(";")
    flat = marker.replace(" ", "").replace("'", '"')
    if "extra==" not in flat:
        print(req.strip())
    elif 'extra=="server"' in flat:
        print(name.strip())
PY
    # Download only when the dependency list changed since the last complete download.
    if cmp -s "$CONTEXT/requirements.new" "$CONTEXT/wheels/requirements.txt" \
        && [[ -f "$CONTEXT/.wheels-complete" ]]; then
        log "dependencies unchanged: reusing the downloaded wheels"
        rm -f "$CONTEXT/requirements.new"
    else
        rm -f "$CONTEXT/.wheels-complete"
        mv "$CONTEXT/requirements.new" "$CONTEXT/wheels/requirements.txt"
        $PIP download --quiet --only-binary=:all: --dest "$CONTEXT/wheels" \
            -r "$CONTEXT/wheels/requirements.txt" 2>&1 \
            | { grep -v "is ignored: it is neither" || true; } >&2
        touch "$CONTEXT/.wheels-complete"
    fi
    log "wheels: $(find "$CONTEXT/wheels" -name '*.whl' | wc -l) files," \
        "$(du -sh "$CONTEXT/wheels" | cut -f1); app: $(basename "$whl")"
}

build_image() {
    log "docker build -t $IMAGE"
    local t0=$SECONDS
    # The build stage is tagged too, so that pruning the untagged leftovers of earlier builds
    # (below) keeps the layer cache of the dependency install.
    local target
    for target in build runtime; do
        local args=(-t "$IMAGE")
        [[ "$target" == build ]] && args=(--target build -t "${IMAGE%%:*}:build-cache")
        # (the legacy builder's deprecation notice is noise here: BuildKit is not installable)
        docker build --quiet "${args[@]}" -f "$HERE/Dockerfile" "$CONTEXT" 2>&1 >/dev/null \
            | { grep -v -e "DEPRECATED: The legacy builder" -e "buildx component" \
                -e "docs.docker.com/go/buildx" -e '^ *$' || true; } >&2
    done
    docker image prune --force --filter label=org.facetrack.stage >/dev/null
    log "built $IMAGE in $((SECONDS - t0)) s, $(docker image inspect -f '{{.Size}}' "$IMAGE" \
        | awk '{printf "%.0f MB", $1/1e6}')"
}

cmd="${1:-all}"
case "$cmd" in
    daemon) start_daemon ;;
    base) start_daemon; build_bases ;;
    context) build_context ;;
    image) start_daemon; build_image ;;
    all) start_daemon; build_bases; build_context; build_image ;;
    stop) stop_daemon ;;
    *) echo "usage: $0 [all|daemon|base|context|image|stop]" >&2; exit 2 ;;
esac
