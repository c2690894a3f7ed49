# The fleet of docker-compose.yml over mTLS, with Zenoh's access control at the router and the
# drone link signed (docs/security.md).  Used over the base file:
#
#   voa security init secrets/zenoh --robot-process sim=r1,r2,r3 \
#       --router-host zenoh --router-host localhost --router-dir /run/secrets
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up
#
# Every file of secrets/zenoh is a compose secret (mounted read-only under /run/secrets); each
# service gets only its own: the router its certificate and router.json5, the coordinator its
# certificate and the MAVLink passphrase, the robots their process's certificate and the
# observer's (for their health probe), each drone the passphrase.  ca.key is nobody's.  Keys
# are written 0600 and compose mounts them as they are on the host, so give them to the
# image's user `voa` (its uid: docker run --rm --entrypoint id voa-fleet; 1000 on
# python:3.11-slim): chown 1000 secrets/zenoh/*.key (the router's image runs as root).
x-secure-env: &secure-env
  VOA_CONNECT: tls/zenoh:7447
  VOA_SECURITY: /run/secrets

services:
  zenoh:
    # router.json5 listens on tls/0.0.0.0:7447, requires client certificates and holds the
    # access control; the REST plugin (no certificate needed) answers on the loopback only.
    command: ["-c", "/run/secrets/router.json5", "--rest-http-port", "127.0.0.1:8000"]
    secrets:
      - { source: voa_ca_crt, target: ca.crt }
      - { source: voa_router_crt, target: router.crt }
      - { source: voa_router_key, target: router.key }
      - { source: voa_router_json5, target: router.json5 }

  drone:
    environment:
      # drone-sim signs its link with /run/secrets/mavlink-signing.key.
      VOA_DRONE_SECURITY: /run/secrets
    secrets:
      - { source: voa_mavlink_key, target: mavlink-signing.key }

  drone2:
    environment:
      VOA_DRONE_SECURITY: /run/secrets
    secrets:
      - { source: voa_mavlink_key, target: mavlink-signing.key }

  coordinator:
    environment:
      <<: *secure-env
    secrets:
      - { source: voa_ca_crt, target: ca.crt }
      - { source: voa_coordinator_crt, target: coordinator.crt }
      - { source: voa_coordinator_key, target: coordinator.key }
      - { source: voa_mavlink_key, target: mavlink-signing.key }

  robots:
    environment:
      <<: *secure-env
      VOA_IDENTITY: sim
    secrets:
      - { source: voa_ca_crt, target: ca.crt }
      - { source: voa_robots_sim_crt, target: robots-sim.crt }
      - { source: voa_robots_sim_key, target: robots-sim.key }
      - { source: voa_observer_crt, target: observer.crt }
      - { source: voa_observer_key, target: observer.key }

secrets:
  voa_ca_crt:
    file: ./secrets/zenoh/ca.crt
  voa_router_crt:
    file: ./secrets/zenoh/router.crt
  voa_router_key:
    file: ./secrets/zenoh/router.key
  voa_router_json5:
    file: ./secrets/zenoh/router.json5
  voa_coordinator_crt:
    file: ./secrets/zenoh/coordinator.crt
  voa_coordinator_key:
    file: ./secrets/zenoh/coordinator.key
  voa_robots_sim_crt:
    file: ./secrets/zenoh/robots-sim.crt
  voa_robots_sim_key:
    file: ./secrets/zenoh/robots-sim.key
  voa_observer_crt:
    file: ./secrets/zenoh/observer.crt
  voa_observer_key:
    file: ./secrets/zenoh/observer.key
  voa_mavlink_key:
    file: ./secrets/zenoh/mavlink-signing.key
