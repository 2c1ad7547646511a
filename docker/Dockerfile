# One image for every moddec role: `moddec <role>` is the entrypoint (router, learner, actor,
# watchdog, recorder, status, train, sim, ...).
#
# BASE_IMAGE: any Debian bookworm with python3 (3.11) and python3-venv. The default is the official
# slim image; machines without a registry build one locally (tests/compose/prepare.sh: debootstrap
# + docker import). Python packages come from docker/wheels/ when it holds wheels (an offline build;
# prepare.sh fills it), otherwise from PyPI with torch's CPU build from PyTorch's CPU index (a plain
# `torch` requirement would pull the multi-GB CUDA build). A build stage keeps the wheels out of the image.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv
COPY docker/wheels/ /wheels/
WORKDIR /src
COPY pyproject.toml README.md ./
COPY common ./common
COPY actor ./actor
COPY learner ./learner
COPY moddec ./moddec
COPY proto ./proto
RUN if ls /wheels/*.whl >/dev/null 2>&1; then \
        pip install --no-cache-dir --no-index --find-links /wheels . ; \
    else \
        pip install --no-cache-dir --index-url "$TORCH_INDEX" torch==2.13.0 && pip install --no-cache-dir . ; \
    fi

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PATH=/opt/venv/bin:$PATH
# the compose volumes mount on these; a new named volume takes their owner, so moddec can write
RUN useradd --create-home --uid 1000 moddec \
 && mkdir -p /data/logs /data/datasets /data/checkpoints /data/recordings && chown -R moddec /data
COPY --from=build /opt/venv /opt/venv
RUN moddec --version
USER moddec
WORKDIR /data
ENTRYPOINT ["moddec"]
CMD ["--help"]
