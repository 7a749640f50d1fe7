# swarmd in a container: one image for the router, the world and every node of a
# virtual swarm (`swarmd compose --nodes N > docker-compose.yml`, docs/deployment.md).
#   docker build -t swarmd:latest .
#   docker run --rm swarmd:latest --help
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The README's install step, from a copy of the project (.dockerignore keeps it small).
WORKDIR /src
COPY pyproject.toml README.md ./
COPY swarmd ./swarmd
RUN pip install . \
    && rm -rf /src

# Run as an unprivileged user; nothing in the image needs root.
RUN groupadd --system swarmd \
    && useradd --system --gid swarmd --home-dir /var/lib/swarmd --create-home \
       --shell /usr/sbin/nologin swarmd
USER swarmd
WORKDIR /var/lib/swarmd

# zenoh, for the router service (the only port a compose file publishes).
EXPOSE 7447/tcp

ENTRYPOINT ["swarmd"]
CMD ["--help"]
