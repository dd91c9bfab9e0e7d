# AFRG controller service; also the image of the Zenoh router and the job runner (`afrg router`,
# `afrg grind`), which need nothing more. Build from the repository root:
#   docker build -f services/controller/Dockerfile -t afrg-controller .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_FIND_LINKS=/wheels
# e.g. --build-arg PIP_INSTALL_OPTS=--no-index to install only from docker/wheels (offline builds)
ARG PIP_INSTALL_OPTS=
ENV PIP_FIND_LINKS=${PIP_FIND_LINKS} PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# Pinocchio links the system's OpenMP runtime (python:3.11-slim and a minbase rootfs lack it).
RUN ldconfig -p | grep -q libgomp.so.1 || { apt-get update && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*; }
# Dependencies first, from the pyproject files alone: editing the code keeps this layer.
COPY shared/pyproject.toml /src/shared/
COPY services/controller/pyproject.toml /src/services/controller/
# The wheel folder is bind-mounted, not copied: it would stay in a layer of every image.
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    python3 -m venv /opt/afrg && /opt/afrg/bin/pip install --no-cache-dir ${PIP_INSTALL_OPTS} /src/shared /src/services/controller
COPY shared/ /src/shared/
COPY services/controller/ /src/services/controller/
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    /opt/afrg/bin/pip install --no-cache-dir --no-deps --force-reinstall ${PIP_INSTALL_OPTS} /src/shared /src/services/controller
ENV PATH=/opt/afrg/bin:$PATH
ENTRYPOINT ["afrg"]
