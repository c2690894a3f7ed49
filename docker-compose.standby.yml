# Active and standby coordinators on PostgreSQL (docs/standby.md), over docker-compose.yml:
#   docker compose -f docker-compose.yml -f docker-compose.standby.yml up
# puts the store on a PostgreSQL server and adds a second coordinator on it: whichever takes
# the fleet's lock first is active, the other serves reads and answers writes 503 naming it,
# and takes over within a second when the active one dies.
# The database is on compose's private network only (no port published) and trusts it; a
# site's own server takes a password in the URL (VOA_DB=postgresql://voa:SECRET@host/voa).
services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: voa
      POSTGRES_DB: voa
      POSTGRES_HOST_AUTH_METHOD: trust
    volumes:
      - voa-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "voa", "-d", "voa"]
      interval: 5s
      timeout: 3s
      retries: 10

  coordinator:
    environment:
      VOA_DB: postgresql://voa@postgres:5432/voa
      VOA_ADVERTISE_URL: http://127.0.0.1:8080
    depends_on:
      postgres:
        condition: service_healthy

  coordinator-standby:
    image: voa-fleet
    restart: unless-stopped
    command: ["coordinator"]
    environment:
      VOA_CONNECT: tcp/zenoh:7447
      VOA_FLEET: voa/default
      VOA_API_HOST: 0.0.0.0
      VOA_API_PORT: "8080"
      VOA_DB: postgresql://voa@postgres:5432/voa
      VOA_ADVERTISE_URL: http://127.0.0.1:8081
      VOA_MAP: example:paper_map_seed0
      VOA_MAVLINK: tcp:drone:5760,tcp:drone2:5760
      VOA_KINDS: relocation
      VOA_TOKENS_FILE: /run/secrets/voa_tokens
    secrets:
      - voa_tokens
    ports:
      - "127.0.0.1:8081:8080"
    depends_on:
      postgres:
        condition: service_healthy
      zenoh:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "voa", "healthcheck", "--http", "http://127.0.0.1:8080/health"]
      interval: 10s
      timeout: 5s
      retries: 5

volumes:
  voa-pg:
