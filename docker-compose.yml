# The full AFRG stack: router, simulated cell, audio, estimator, controller, telemetry, and a
# one-shot job runner that grinds one straight line with acoustic feedback and exits with the
# job's result. `docker compose up --abort-on-container-exit --exit-code-from job`
#
# Endpoints come from the environment (AFRG_ZENOH_CONNECT). On hosts where containers must
# share the host network (see docker-compose.host.yml) the router listens on 127.0.0.1.
x-afrg: &afrg
  init: true                      # PID 1 forwards SIGTERM: `compose down` is quick
  restart: "no"
  environment: &afrg-env
    AFRG_CELL: ${AFRG_CELL:-cell0}
    AFRG_ZENOH_CONNECT: ${AFRG_ZENOH_CONNECT:-tcp/router:7447}
    AFRG_TIME_MODE: ${AFRG_TIME_MODE:-lockstep}
  depends_on: [router]

x-build: &build
  context: .
  args:
    BASE_IMAGE: ${AFRG_BASE_IMAGE:-python:3.11-slim}
    PIP_INSTALL_OPTS: ${AFRG_PIP_INSTALL_OPTS:-}

services:
  router:
    image: afrg-controller
    build: {<<: *build, dockerfile: services/controller/Dockerfile}
    init: true
    command: ["router", "--listen", "${AFRG_ROUTER_LISTEN:-tcp/0.0.0.0:7447}"]
    environment:
      AFRG_CELL: ${AFRG_CELL:-cell0}

  robot_sim:
    <<: *afrg
    image: afrg-robot-sim
    build: {<<: *build, dockerfile: services/robot_sim/Dockerfile}
    command: ["robot-sim"]

  audio:
    <<: *afrg
    image: afrg-audio
    build: {<<: *build, dockerfile: services/audio/Dockerfile}
    command: ["audio", "--source", "sim"]

  estimator:
    <<: *afrg
    image: afrg-estimator
    build: {<<: *build, dockerfile: services/estimator/Dockerfile}
    command: ["estimator"]

  controller:
    <<: *afrg
    image: afrg-controller              # built once, by the router service
    command: ["controller", "--set", "controller.feedback=\"${AFRG_FEEDBACK:-acoustic}\""]

  telemetry:
    <<: *afrg
    image: afrg-telemetry
    build: {<<: *build, dockerfile: services/telemetry/Dockerfile}
    command: ["telemetry", "--serve-port", "9876", "--set", "telemetry.serve_bind=\"${AFRG_RERUN_BIND:-0.0.0.0}\""]
    ports: ["${AFRG_RERUN_PUBLISH:-127.0.0.1:9876}:9876"]

  job:
    <<: *afrg
    image: afrg-controller
    depends_on: [router, robot_sim, audio, estimator, controller]
    command: ["grind", "line", "--force", "${AFRG_TARGET_FORCE_N:-3.0}", "--wait-ready", "300", "--timeout", "900"]
