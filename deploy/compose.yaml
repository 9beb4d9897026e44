# The single description of a running triax system.
#
#   docker compose -f deploy/compose.yaml up        # in containers (needs a Docker engine)
#   triax up                                         # the same services as local processes
#
# Settings are environment variables, written ${NAME:-default}; `triax up` substitutes them
# the same way, with local defaults (127.0.0.1 for every host) and its own flags.
#
# Data flow: sim → ingest → estimate-<variant> (one per filter) → evaluator → recorder,
# dashboard, foxglove — all through the Zenoh router. The dependencies order start-up (every
# consumer is subscribed before ingest starts the data) and, reversed, shut-down (the recorder
# closes last).
#
# Kept within what Debian's docker-compose 1.29 accepts (tested: `docker-compose -f
# deploy/compose.yaml config -q`): no top-level `name:` — give the project name with `-p triax`.

x-service: &service
  image: triax:latest
  build: { context: .., dockerfile: deploy/Dockerfile }
  restart: unless-stopped
  environment: &bus-env
    TRIAX_ZENOH_CONNECT: tcp/${TRIAX_ROUTER_HOST:-router}:${TRIAX_ROUTER_PORT:-7447}
    TRIAX_ZENOH_MODE: client
    # the run the services belong to: they stamp their messages with it and take only its own
    # (triax up sets it; empty: each consumer takes the first source per key)
    TRIAX_RUN_ID: ${TRIAX_RUN_ID:-}

x-estimator: &estimator
  <<: *service
  depends_on:
    router: { condition: service_healthy }

services:
  router:
    <<: *service
    environment:
      TRIAX_RIG: ${TRIAX_RIG:-rig1}
      TRIAX_RUN_ID: ${TRIAX_RUN_ID:-}
    command: ["triax", "router", "--rig", "${TRIAX_RIG:-rig1}",
              "--listen", "tcp/${TRIAX_ROUTER_BIND:-0.0.0.0}:${TRIAX_ROUTER_PORT:-7447}"]
    ports: ["127.0.0.1:${TRIAX_ROUTER_PORT:-7447}:${TRIAX_ROUTER_PORT:-7447}"]
    healthcheck:
      test: ["CMD", "triax", "status", "--check", "router", "--rig", "${TRIAX_RIG:-rig1}",
             "--connect", "tcp/127.0.0.1:${TRIAX_ROUTER_PORT:-7447}"]
      interval: 5s
      timeout: 10s
      retries: 10

  estimate-gauss_newton:
    <<: *estimator
    command: ["triax", "estimate", "--variant", "gauss_newton", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}"]
    healthcheck: &estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-gauss_newton --rig ${TRIAX_RIG:-rig1}"]
      interval: 5s
      timeout: 10s
      retries: 20

  estimate-madgwick:
    <<: *estimator
    command: ["triax", "estimate", "--variant", "madgwick", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}"]
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-madgwick --rig ${TRIAX_RIG:-rig1}"]

  estimate-ekf_quaternion:
    <<: *estimator
    command: ["triax", "estimate", "--variant", "ekf_quaternion", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}"]
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-ekf_quaternion --rig ${TRIAX_RIG:-rig1}"]

  estimate-ekf_dcm:
    <<: *estimator
    # --filter-state: its bias, innovations and the σ its covariance claims, 10 Hz
    command: ["triax", "estimate", "--variant", "ekf_dcm", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}", "--filter-state"]
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-ekf_dcm --rig ${TRIAX_RIG:-rig1}"]

  estimate-ekf_dcm_ext:
    <<: *estimator
    # --filter-state: its bias, innovations and the σ its covariance claims, 10 Hz
    command: ["triax", "estimate", "--variant", "ekf_dcm_ext", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}", "--filter-state"]
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-ekf_dcm_ext --rig ${TRIAX_RIG:-rig1}"]

  estimate-eskf:
    <<: *estimator
    # --filter-state: its bias, innovations and the σ its covariance claims, 10 Hz
    command: ["triax", "estimate", "--variant", "eskf", "--rig", "${TRIAX_RIG:-rig1}",
              "--rate", "${TRIAX_RATE_HZ:-100}", "--filter-state"]
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check estimate-eskf --rig ${TRIAX_RIG:-rig1}"]

  evaluator:
    <<: *service
    # --declination: the site's (the simulated rig's is 3°; triax up passes it)
    command: ["triax", "evaluator", "--rig", "${TRIAX_RIG:-rig1}",
              "--declination", "${TRIAX_DECLINATION_DEG:-0}"]
    depends_on:
      router: { condition: service_healthy }
      estimate-gauss_newton: { condition: service_started }
      estimate-madgwick: { condition: service_started }
      estimate-ekf_quaternion: { condition: service_started }
      estimate-ekf_dcm: { condition: service_started }
      estimate-ekf_dcm_ext: { condition: service_started }
      estimate-eskf: { condition: service_started }
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check evaluator --rig ${TRIAX_RIG:-rig1}"]

  recorder:
    <<: *service
    command: ["triax", "record", "--rig", "${TRIAX_RIG:-rig1}", "--out", "${TRIAX_OUT:-/data}"]
    volumes: ["recordings:/data"]
    depends_on:
      router: { condition: service_healthy }
      evaluator: { condition: service_started }
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check recorder --rig ${TRIAX_RIG:-rig1}"]

  dashboard:
    <<: *service
    command: ["triax", "dashboard", "--rig", "${TRIAX_RIG:-rig1}",
              "--host", "${TRIAX_DASHBOARD_BIND:-0.0.0.0}",
              "--port", "${TRIAX_DASHBOARD_PORT:-8080}"]
    ports: ["127.0.0.1:${TRIAX_DASHBOARD_PORT:-8080}:${TRIAX_DASHBOARD_PORT:-8080}"]
    depends_on:
      router: { condition: service_healthy }

  # The live bus for Foxglove or Lichtblick: ws://127.0.0.1:8765 (docs/foxglove-layout.json)
  foxglove:
    <<: *service
    command: ["triax", "foxglove", "--rig", "${TRIAX_RIG:-rig1}",
              "--host", "${TRIAX_FOXGLOVE_BIND:-0.0.0.0}",
              "--port", "${TRIAX_FOXGLOVE_PORT:-8765}"]
    ports: ["127.0.0.1:${TRIAX_FOXGLOVE_PORT:-8765}:${TRIAX_FOXGLOVE_PORT:-8765}"]
    depends_on:
      router: { condition: service_healthy }
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check foxglove --rig ${TRIAX_RIG:-rig1}"]

  # The simulated rig: a TCP byte stream, as a board on a serial-to-network bridge would send.
  # It streams once ingest connects, for TRIAX_SIM_DURATION seconds, then exits (no restart).
  sim:
    <<: *service
    restart: on-failure
    environment: {}
    command: ["triax", "sim", "--scenario", "${TRIAX_SIM_SCENARIO:-TN2-XYZ}",
              "--rate", "${TRIAX_RATE_HZ:-100}", "--duration", "${TRIAX_SIM_DURATION:-3600}",
              "--tcp", "${TRIAX_SIM_PORT:-5760}", "--host", "${TRIAX_SIM_BIND:-0.0.0.0}"]

  # The source. A real IMU: TRIAX_INGEST_PORT=/dev/ttyUSB0 (and map the device into the
  # container with `devices:`) and TRIAX_INGEST_FORMAT (binary, csv, mavlink, vectornav:
  # docs/inputs.md; a format's own options go on this command line), or
  # `triax up --port /dev/ttyUSB0 --format csv --columns …`, which appends them here.
  ingest:
    <<: *service
    # --mag-cal auto: the magnetometer calibrates itself while the sensor turns;
    # --batch-ms: what was read goes out at most this often, one batch message per stream
    command: ["triax", "ingest", "--rig", "${TRIAX_RIG:-rig1}",
              "--port", "${TRIAX_INGEST_PORT:-socket://sim:5760}",
              "--format", "${TRIAX_INGEST_FORMAT:-binary}",
              "--mag-cal", "${TRIAX_MAG_CAL:-auto}",
              "--batch-ms", "${TRIAX_INGEST_BATCH_MS:-5}"]
    depends_on:
      router: { condition: service_healthy }
      sim: { condition: service_started }
      estimate-gauss_newton: { condition: service_healthy }
      estimate-madgwick: { condition: service_healthy }
      estimate-ekf_quaternion: { condition: service_healthy }
      estimate-ekf_dcm: { condition: service_healthy }
      estimate-ekf_dcm_ext: { condition: service_healthy }
      estimate-eskf: { condition: service_healthy }
      evaluator: { condition: service_healthy }
      recorder: { condition: service_healthy }
    healthcheck:
      <<: *estimator-health
      test: ["CMD-SHELL", "triax status --check ingest --rig ${TRIAX_RIG:-rig1}"]

volumes:
  recordings:
