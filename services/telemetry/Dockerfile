# AFRG telemetry service. Build from the repository root:
#   docker build -f services/telemetry/Dockerfile -t afrg-telemetry .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_FIND_LINKS=/wheels
# e.g. --build-arg PIP_INSTALL_OPTS=--no-index to install only from docker/wheels (offline builds)
ARG PIP_INSTALL_OPTS=
ENV PIP_FIND_LINKS=${PIP_FIND_LINKS} PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# Dependencies first, from the pyproject files alone: editing the code keeps this layer.
COPY shared/pyproject.toml /src/shared/
COPY services/telemetry/pyproject.toml /src/services/telemetry/
# The wheel folder is bind-mounted, not copied: it would stay in a layer of every image.
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    python3 -m venv /opt/afrg && /opt/afrg/bin/pip install --no-cache-dir ${PIP_INSTALL_OPTS} /src/shared /src/services/telemetry
COPY shared/ /src/shared/
COPY services/telemetry/ /src/services/telemetry/
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    /opt/afrg/bin/pip install --no-cache-dir --no-deps --force-reinstall ${PIP_INSTALL_OPTS} /src/shared /src/services/telemetry
ENV PATH=/opt/afrg/bin:$PATH
ENTRYPOINT ["afrg"]
