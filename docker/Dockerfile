# One image for every moddec role. The base is a build argument so that offline machines can use a
# locally built base image (see the compose issue); the default is the official slim image.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}
RUN useradd --create-home --uid 1000 moddec
WORKDIR /app
COPY pyproject.toml README.md ./
COPY common ./common
COPY actor ./actor
COPY learner ./learner
COPY moddec ./moddec
COPY proto ./proto
RUN python3 -m pip install --no-cache-dir . && mkdir -p /data && chown moddec /data
USER moddec
WORKDIR /data
ENTRYPOINT ["moddec"]
CMD ["sim", "--scenario", "all", "--out", "/data/sim"]
