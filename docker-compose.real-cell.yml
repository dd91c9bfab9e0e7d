# The real cell (docs/real-cell.md): robot_ur — the UR arm over RTDE and the ATI F/T sensor — in
# robot_sim's place, the contact microphone on the host's sound card, real time everywhere,
# every container on the host network (the arm and the sensor are on the cell's LAN):
#
#   docker compose -f docker-compose.yml -f docker-compose.real-cell.yml up
#   docker compose -f docker-compose.yml -f docker-compose.real-cell.yml run --rm job \
#       grind fixed-point --force 3 --duration 10
#
# robot_ur reads the cell's TOML (docs/real-cell.md §3) from ${AFRG_CELL_CONFIG:-./cell.toml}; the
# microphone is the input device named ${AFRG_AUDIO_DEVICE} (empty: the default input). The
# controller runs on F/T feedback until a model is trained for this cell (then AFRG_FEEDBACK=acoustic
# and AFRG_MODEL_PATH=/models/NAME.pt, with the file in ${AFRG_MODEL_DIR:-./models}). No job runs by itself: submit them with the `job` service (as above)
# or `afrg grind` from the host.
x-real: &real
  network_mode: host
  environment: &real-env
    AFRG_CELL: ${AFRG_CELL:-cell0}
    AFRG_ZENOH_CONNECT: tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}
    AFRG_TIME_MODE: realtime
# The control loop's services (robot_ur, audio, estimator, controller) run under SCHED_FIFO so other
# work on the cell's PC cannot delay them past the controller's watchdog (docs/architecture.md,
# "Real time on a shared machine"); without CAP_SYS_NICE they warn and run on the normal scheduler.
x-loop: &loop
  <<: *real
  cap_add: [SYS_NICE]
  environment: &loop-env
    <<: *real-env
    AFRG_TIME_REALTIME_PRIORITY: ${AFRG_REALTIME_PRIORITY:-10}

services:
  router:
    network_mode: host
    build: {network: host}
    command: ["router", "--listen", "tcp/127.0.0.1:${AFRG_ROUTER_PORT:-7447}"]

  robot_sim:
    profiles: ["sim"]                   # the simulator stays off: robot_ur takes its keys

  robot_ur:
    <<: *loop
    image: afrg-robot-ur
    init: true
    restart: "no"
    build:
      context: .
      dockerfile: services/robot_ur/Dockerfile
      network: host
      args:
        BASE_IMAGE: ${AFRG_BASE_IMAGE:-python:3.11-slim}
        PIP_INSTALL_OPTS: ${AFRG_PIP_INSTALL_OPTS:-}
        ROBOT_UR_EXTRAS: ${AFRG_ROBOT_UR_EXTRAS:-rtde}
    depends_on: [router]
    command: ["robot-ur", "--config", "/etc/afrg/cell.toml"]
    volumes: ["${AFRG_CELL_CONFIG:-./cell.toml}:/etc/afrg/cell.toml:ro"]

  audio:
    <<: *loop
    build:
      context: .
      dockerfile: services/audio/Dockerfile
      network: host
      args:
        BASE_IMAGE: ${AFRG_BASE_IMAGE:-python:3.11-slim}
        PIP_INSTALL_OPTS: ${AFRG_PIP_INSTALL_OPTS:-}
        AUDIO_DEVICE: "1"
    image: afrg-audio-device
    # --publish-raw: `afrg dataset record` records the microphone next to the F/T force
    command: ["audio", "--source", "device:${AFRG_AUDIO_DEVICE:-}", "--publish-raw"]
    devices: ["/dev/snd:/dev/snd"]
    group_add: ["audio"]

  estimator:
    <<: *loop
    build: {network: host}
    environment:
      <<: *loop-env
      AFRG_ESTIMATOR_MODEL_PATH: ${AFRG_MODEL_PATH:-}   # a path under /models; empty: the shipped model
    volumes: ["${AFRG_MODEL_DIR:-./models}:/models:ro"]

  controller:
    <<: *loop
    command: ["controller", "--set", "controller.feedback=\"${AFRG_FEEDBACK:-ft}\""]

  telemetry:
    <<: *real
    build: {network: host}
    ports: !reset []
    command: ["telemetry", "--serve-port", "${AFRG_RERUN_PORT:-9876}", "--set",
              "telemetry.serve_bind=\"${AFRG_RERUN_BIND:-127.0.0.1}\""]

  job:
    <<: *real
    profiles: ["job"]                   # `docker compose run job grind ...` starts it on demand
    depends_on: !override [router, robot_ur, audio, estimator, controller]
    command: ["grind", "--status", "--wait-ready", "60"]
