# Override for machines where containers share the host network (no bridge, traffic on
# loopback): `docker compose -f docker-compose.yml -f docker-compose.host.yml up`.
# Builds use the host network too: without a bridge a RUN step has no network at all.
x-host: &host
  network_mode: host
  build: {network: host}
  environment:
    AFRG_ZENOH_CONNECT: tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}

services:
  router:
    network_mode: host
    build: {network: host}
    command: ["router", "--listen", "tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}"]
  robot_sim: *host
  audio: *host
  estimator: *host
  controller:
    network_mode: host
    environment:
      AFRG_ZENOH_CONNECT: tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}
  telemetry:
    <<: *host
    ports: !reset []
    command: ["telemetry", "--serve-port", "${AFRG_RERUN_PORT:-9876}", "--set", "telemetry.serve_bind=\"127.0.0.1\""]
  job:
    network_mode: host
    environment:
      AFRG_ZENOH_CONNECT: tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}
