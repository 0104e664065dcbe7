# dcmg on one host: a Zenoh router, the plant, four controllers, the manager and the recorder.
# Walk-through: docs/deploy.md ("One host with compose").
#
#   docker/make-certs.sh                  # test CA, one certificate per identity, config keys
#   mkdir -p out/compose                  # the recorder's output (bind mount)
#   export DCMG_UID=$(id -u) DCMG_GID=$(id -g)
#   docker compose -f docker/compose.yaml build      # the one image (service router builds it)
#   docker compose -f docker/compose.yaml up
#
# Every service is a Zenoh *client* of the router over mutual TLS (DCMG_ZENOH_CONFIG points at
# docker/zenoh/client.json5); each mounts its own certificate as client.pem, whose CN is its
# identity in the router's ACL (docker/zenoh/router.json5).  Controllers get only their own
# config key, the manager the master key (services/security.py).
#
# The blocks every service shares are YAML anchors (x-* extension fields, which compose
# ignores); a service merges them with `<<:`.  A grid with more DGs: copy a controller block
# and change its index in command, DCMG_IDENTITY, DCMG_HEALTH_LIVELINESS and the two
# certificate/key volumes (make-certs.sh: DCMG_CERT_IDENTITIES, DCMG_CONFIG_KEY_DGS).
# tests/services/test_deploy_static.py checks every command against the dcmg CLI and every
# mounted file against the repository / docker/make-certs.sh.
name: dcmg

x-client-env: &client-env          # a Zenoh client of the router over mutual TLS
  DCMG_ZENOH_CONFIG: /etc/dcmg/zenoh/client.json5
  DCMG_ZENOH_CONNECT: ${DCMG_ROUTER:-tls/router:7447}
  DCMG_MANAGER_ID: manager
  RUST_LOG: warn

x-service: &service                # what every dcmg service but the router has
  image: dcmg:latest
  user: ${DCMG_UID:-10001}:${DCMG_GID:-10001}
  depends_on:
    router:
      condition: service_healthy
  restart: "no"
  pull_policy: never

x-controller: &controller
  <<: *service
  environment: &controller-env
    <<: *client-env
    DCMG_CONFIG_KEY_FILE: /run/dcmg/keys/config.key

services:
  router:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: dcmg:latest
    user: ${DCMG_UID:-10001}:${DCMG_GID:-10001}
    command: [router, --config, /etc/dcmg/zenoh/router.json5]
    environment:
      DCMG_ZENOH_CONFIG: /etc/dcmg/zenoh/router.json5
      DCMG_ZENOH_CONNECT: tls/127.0.0.1:7447
      RUST_LOG: warn
    ports: ["7447:7447"]
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/router.pem:/run/dcmg/tls/router.pem:ro
      - ./certs/router.key:/run/dcmg/tls/router.key:ro
    restart: unless-stopped

  manager:
    <<: *service
    command: [manager, --scenario, paper, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *client-env
      DCMG_IDENTITY: manager
      DCMG_CONFIG_KEY_FILE: /run/dcmg/keys/config.key
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/manager
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/manager.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/manager.key:/run/dcmg/tls/client.key:ro
      - ./certs/config-master.key:/run/dcmg/keys/config.key:ro

  controller-0:
    <<: *controller
    command: [controller, --dg, "0", --scenario, paper, --mode, realtime, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *controller-env
      DCMG_IDENTITY: controller-0
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/controller/0
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/controller-0.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/controller-0.key:/run/dcmg/tls/client.key:ro
      - ./certs/config-controller-0.key:/run/dcmg/keys/config.key:ro

  controller-1:
    <<: *controller
    command: [controller, --dg, "1", --scenario, paper, --mode, realtime, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *controller-env
      DCMG_IDENTITY: controller-1
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/controller/1
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/controller-1.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/controller-1.key:/run/dcmg/tls/client.key:ro
      - ./certs/config-controller-1.key:/run/dcmg/keys/config.key:ro

  controller-2:
    <<: *controller
    command: [controller, --dg, "2", --scenario, paper, --mode, realtime, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *controller-env
      DCMG_IDENTITY: controller-2
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/controller/2
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/controller-2.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/controller-2.key:/run/dcmg/tls/client.key:ro
      - ./certs/config-controller-2.key:/run/dcmg/keys/config.key:ro

  controller-3:
    <<: *controller
    command: [controller, --dg, "3", --scenario, paper, --mode, realtime, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *controller-env
      DCMG_IDENTITY: controller-3
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/controller/3
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/controller-3.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/controller-3.key:/run/dcmg/tls/client.key:ro
      - ./certs/config-controller-3.key:/run/dcmg/keys/config.key:ro

  plant:
    <<: *service
    command: [plant, --scenario, paper, --mode, realtime, --no-wait-start, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *client-env
      DCMG_IDENTITY: plant
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/plant
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/plant.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/plant.key:/run/dcmg/tls/client.key:ro
    depends_on:                    # the plant starts ticking once every controller is alive
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}   # its first tick is recorded
      manager: {condition: service_started}
      controller-0: {condition: service_started}
      controller-1: {condition: service_started}
      controller-2: {condition: service_started}
      controller-3: {condition: service_started}

  recorder:
    <<: *service
    command: [recorder, --scenario, paper, --out, /data, --connect, "${DCMG_ROUTER:-tls/router:7447}"]
    environment:
      <<: *client-env
      DCMG_IDENTITY: recorder
      DCMG_HEALTH_LIVELINESS: dcmg/paper/alive/recorder
    volumes:
      - ./zenoh:/etc/dcmg/zenoh:ro
      - ./certs/ca.pem:/run/dcmg/tls/ca.pem:ro
      - ./certs/recorder.pem:/run/dcmg/tls/client.pem:ro
      - ./certs/recorder.key:/run/dcmg/tls/client.key:ro
      - ../out/compose:/data
