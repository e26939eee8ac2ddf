# servoplan: the servo service in a slim image.
#
#   docker build -t servoplan .
#   mkdir -p roadmaps recordings && sudo chown 10001 recordings   # the image's user writes the recordings
#   docker run --rm -p 8000:8000 -e SERVOPLAN_TOKEN=$(openssl rand -hex 32) \
#       -v "$PWD/roadmaps:/data/roadmaps:ro" -v "$PWD/recordings:/data/recordings" servoplan
#
# Port 8000: the HTTP API (OpenAPI at /openapi.json, docs at /docs, liveness at /healthz,
# Prometheus at /metrics).
# SERVOPLAN_TOKEN (required): inside the container the service binds 0.0.0.0, and it
#   refuses to bind anything but loopback without a token; every /v1 route then needs
#   `Authorization: Bearer <token>`. Without it the container exits with status 2 and says so.
# /data/roadmaps: *.npz roadmaps (servoplan roadmap build CELL --out FILE), loaded and
#   verified at start-up; a bad file is skipped. /data/recordings: one .rrd per session.
# Other settings: SERVOPLAN_MAX_SESSIONS (16), SERVOPLAN_WATCHDOG_S (5), SERVOPLAN_BODY_LIMIT (262144).
# The RUN line also compiles the servo step's numba kernels once, into the image's cache
# (controller/warmup.py: one step of each paper cell), so the first request does not wait.
# tests/test_service_docker.py runs this file's COPY, pip install, ENTRYPOINT and
# HEALTHCHECK commands in a fresh virtual environment, so keep them on one line each.

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY planner ./planner
COPY controller ./controller
COPY service ./service
COPY clients ./clients
COPY sim ./sim
COPY bench ./bench
RUN pip install . && python -m controller.warmup

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin servoplan && mkdir -p /data/roadmaps /data/recordings && chown -R servoplan /data
USER servoplan
WORKDIR /home/servoplan

ENV SERVOPLAN_ROADMAPS=/data/roadmaps SERVOPLAN_RECORDINGS=/data/recordings
VOLUME ["/data/recordings"]
EXPOSE 8000

HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"

ENTRYPOINT ["servoplan", "serve", "--host", "0.0.0.0", "--port", "8000"]
