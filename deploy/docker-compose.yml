# Two servoplan replicas behind HAProxy (deploy/haproxy.cfg), one port for clients:
#
#   export SERVOPLAN_TOKEN=$(openssl rand -hex 32)
#   docker compose -f deploy/docker-compose.yml up --build
#   curl -H "Authorization: Bearer $SERVOPLAN_TOKEN" http://127.0.0.1:8080/v1/roadmaps
#
# Clients talk to the balancer on 127.0.0.1:8080 exactly as to one service. Each replica
# has its own name (SERVOPLAN_REPLICA): its session ids start with it, and the balancer
# routes each session's requests to its replica. Roadmaps are shared read-only
# (./roadmaps); each replica writes its sessions' recordings into ./recordings/<name>.
# More replicas: copy a replica block with a new name and add it to haproxy.cfg.
#
# Not run on the development machine (it has no Docker daemon); tests/test_deploy.py runs
# haproxy.cfg with a real haproxy in front of two `servoplan serve` processes instead.

x-replica: &replica
  build:
    context: ..
  image: servoplan:latest
  restart: unless-stopped
  # the image's HEALTHCHECK polls /healthz; the balancer checks it too
  expose: ["8000"]

services:
  r1:
    <<: *replica
    environment:
      SERVOPLAN_TOKEN: ${SERVOPLAN_TOKEN:?set SERVOPLAN_TOKEN to a long random string}
      SERVOPLAN_REPLICA: r1
    volumes:
      - ./roadmaps:/data/roadmaps:ro
      - ./recordings/r1:/data/recordings   # writable by uid 10001 (the image's user)

  r2:
    <<: *replica
    environment:
      SERVOPLAN_TOKEN: ${SERVOPLAN_TOKEN:?set SERVOPLAN_TOKEN to a long random string}
      SERVOPLAN_REPLICA: r2
    volumes:
      - ./roadmaps:/data/roadmaps:ro
      - ./recordings/r2:/data/recordings

  lb:
    image: haproxy:2.6
    depends_on: [r1, r2]
    restart: unless-stopped
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "127.0.0.1:8080:8080"
