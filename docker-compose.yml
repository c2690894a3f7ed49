# The fleet as services: a zenohd router and one service per process, each running the same
# `voa` sub-command as on a laptop, configured by environment variables.
# Ports are published on the host's loopback only.  The coordinator's API tokens come from the
# secret file ./secrets/tokens.txt (one role:token a line; see secrets/tokens.example and the
# README's "Authentication"): compose refuses to start without it.
x-voa: &voa
  build: .
  image: voa-fleet
  restart: unless-stopped
  environment: &voa-env
    VOA_CONNECT: tcp/zenoh:7447
    VOA_FLEET: voa/default

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "-l", "tcp/0.0.0.0:7447", "--rest-http-port", "8000"]
    restart: unless-stopped
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O- http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 10s
      timeout: 3s
      retries: 5

  # A second router peered with the first (`docker compose --profile mesh up`): a site runs
  # one per building or network segment, each process connecting to its nearest; the routers
  # route between them (README: "A mesh of routers").  A process joins through it by
  # connecting to tcp/zenoh2:7447; more routers are added the same way, each connecting (-e)
  # to one already there.
  zenoh2:
    image: eclipse/zenoh:1.10.2
    profiles: ["mesh"]
    command: ["--no-multicast-scouting", "-l", "tcp/0.0.0.0:7447", "-e", "tcp/zenoh:7447",
              "--rest-http-port", "8000"]
    restart: unless-stopped
    depends_on:
      zenoh:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O- http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 10s
      timeout: 3s
      retries: 5

  drone:
    <<: *voa
    command: ["drone-sim"]
    environment:
      <<: *voa-env
      VOA_DRONE_MAVLINK: tcpin:0.0.0.0:5760,udpout:127.0.0.1:14555
      VOA_DRONE_TIME_SCALE: "10"
    healthcheck:
      # The vehicle's second link heartbeats to this port: a live autopilot answers in 1 s.
      test: ["CMD", "voa", "healthcheck", "--mavlink", "udpin:127.0.0.1:14555"]
      interval: 15s
      timeout: 10s
      retries: 3

  # A second drone, waiting at another point of the map: its own system id and home (map
  # point (95, 95) of example:paper_map_seed0 around the coordinator's default map origin,
  # where `voa demo` puts its second drone) and its own heartbeat port for its health probe.
  drone2:
    <<: *voa
    command: ["drone-sim"]
    environment:
      <<: *voa-env
      VOA_DRONE_MAVLINK: tcpin:0.0.0.0:5760,udpout:127.0.0.1:14556
      VOA_DRONE_TIME_SCALE: "10"
      VOA_DRONE_SYSID: "2"
      VOA_DRONE_HOME: "-35.3624076,149.1662765,584.0"
    healthcheck:
      test: ["CMD", "voa", "healthcheck", "--mavlink", "udpin:127.0.0.1:14556"]
      interval: 15s
      timeout: 10s
      retries: 3

  coordinator:
    <<: *voa
    command: ["coordinator"]
    environment:
      <<: *voa-env
      VOA_API_HOST: 0.0.0.0
      VOA_API_PORT: "8080"
      VOA_DB: /data/voa.db
      VOA_MAP: example:paper_map_seed0
      # One URL per drone: d1, d2 in this order.
      VOA_MAVLINK: tcp:drone:5760,tcp:drone2:5760
      VOA_KINDS: relocation
      VOA_TOKENS_FILE: /run/secrets/voa_tokens
      # Landmark fixes (docs/model.md §11): the coordinator and the robots are given the same
      # file (./landmarks.yaml, mounted below and in the robots' service).  For the third kind,
      # approx_localization (§12), add it to VOA_KINDS above and give the drone's fix
      # covariance R_h (m², map file's frame; default 0, an exact fix):
      # VOA_LANDMARKS: /etc/voa/landmarks.yaml
      # VOA_FIX_COV: "0.01,0.0,0.01"
    secrets:
      - voa_tokens
    volumes:
      - voa-data:/data
      # - ./landmarks.yaml:/etc/voa/landmarks.yaml:ro
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      zenoh:
        condition: service_healthy
      drone:
        condition: service_started
      drone2:
        condition: service_started
    healthcheck:
      # /health is open: the probe needs no token.
      test: ["CMD", "voa", "healthcheck", "--http", "http://127.0.0.1:8080/health"]
      interval: 10s
      timeout: 5s
      retries: 5

  robots:
    <<: *voa
    command: ["robot", "--robots", "3", "--time-scale", "10", "--map", "example:paper_map_seed0"]
    # With landmarks, the coordinator's file (see its environment) here too:
    # environment:
    #   <<: *voa-env
    #   VOA_LANDMARKS: /etc/voa/landmarks.yaml
    # volumes:
    #   - ./landmarks.yaml:/etc/voa/landmarks.yaml:ro
    depends_on:
      zenoh:
        condition: service_healthy
      coordinator:
        condition: service_healthy
    healthcheck:
      # Healthy while the router sees this process's robots alive.
      test: ["CMD", "voa", "healthcheck", "--alive", "robots/*"]
      interval: 15s
      timeout: 10s
      retries: 3

  # VOA on a Dask cluster (README, "VOA on a Dask cluster"): a scheduler and two workers run
  # from the coordinator's image (the workers import the engine), only with the profile `dask`;
  # docker-compose.dask.yml points the coordinator at the scheduler:
  #   docker compose -f docker-compose.yml -f docker-compose.dask.yml --profile dask up
  # Each probe asks the process's own HTTP server for /health (no dashboard is installed).
  dask-scheduler:
    build: .
    image: voa-fleet
    restart: unless-stopped
    profiles: ["dask"]
    entrypoint: ["dask"]
    command: ["scheduler", "--port", "8786", "--dashboard-address", "127.0.0.1:8787"]
    # Workers on other hosts dial this port: publish it on the site's network to add them
    # (the scheduler runs whatever its clients send: a trusted network only, or Dask's TLS).
    ports:
      - "127.0.0.1:8786:8786"
    healthcheck:
      test: ["CMD", "voa", "healthcheck", "--http", "http://127.0.0.1:8787/health"]
      interval: 10s
      timeout: 5s
      retries: 5

  # One thread each: the engine is single-threaded numpy, and a second thread would only
  # share the core.  More workers: --scale dask-worker=N, or `dask worker` on other hosts.
  dask-worker:
    build: .
    image: voa-fleet
    restart: unless-stopped
    profiles: ["dask"]
    deploy:
      replicas: 2
    entrypoint: ["dask"]
    command:
      - "worker"
      - "tcp://dask-scheduler:8786"
      - "--nthreads"
      - "1"
      - "--dashboard-address"
      - "127.0.0.1:8789"
    depends_on:
      dask-scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "voa", "healthcheck", "--http", "http://127.0.0.1:8789/health"]
      interval: 10s
      timeout: 5s
      retries: 5

volumes:
  voa-data:

secrets:
  voa_tokens:
    file: ./secrets/tokens.txt
