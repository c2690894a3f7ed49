# The coordinator of docker-compose.yml computing VOA on the Dask cluster of its `dask`
# profile instead of in a worker process of its own (README, "VOA on a Dask cluster"):
#
#   docker compose -f docker-compose.yml -f docker-compose.dask.yml --profile dask up
#
# Compose cannot change a service's environment by profile, hence this file: without it the
# profile's cluster runs idle beside a coordinator that computes VOA itself.
services:
  coordinator:
    environment:
      VOA_DASK_SCHEDULER: tcp://dask-scheduler:8786
    depends_on:
      dask-scheduler:
        condition: service_healthy
      dask-worker:
        condition: service_started
