# TLS termination in nginx, added to the stack:
#
#   FACETRACK_TLS_DIR=/path/to/tls \
#     docker-compose -f docker/compose.yaml -f docker/compose.tls.yaml up -d --scale app=2
#
# FACETRACK_TLS_DIR holds cert.pem (the certificate chain) and key.pem; nginx serves https://
# and wss:// on 127.0.0.1:${FACETRACK_HTTPS_PORT:-8443} (FACETRACK_BIND) and proxies plain
# HTTP to the replicas. A self-signed pair for a test:
#   openssl req -x509 -newkey rsa:2048 -nodes -days 30 -subj /CN=localhost \
#     -addext subjectAltName=DNS:localhost,IP:127.0.0.1 -keyout key.pem -out cert.pem

services:
  nginx:
    volumes:
      - ./nginx/tls.conf:/etc/nginx/facetrack.d/tls.conf:ro
      - type: bind
        source: ${FACETRACK_TLS_DIR:?set FACETRACK_TLS_DIR to a folder with cert.pem and key.pem}
        target: /etc/nginx/tls
        read_only: true
    ports:
      - "${FACETRACK_BIND:-127.0.0.1}:${FACETRACK_HTTPS_PORT:-8443}:443"
