# One image for every process of the fleet; docker-compose.yml picks the sub-command.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY coordinator coordinator
COPY robots robots
COPY drone drone
RUN pip install --no-cache-dir . && useradd --create-home voa && mkdir /data && chown voa /data
USER voa
ENTRYPOINT ["voa"]
