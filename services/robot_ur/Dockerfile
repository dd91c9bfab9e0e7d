# AFRG robot_ur service: the real cell's UR arm (ur_rtde) and ATI NetFT F/T sensor, in place of
# robot_sim (docker-compose.real-cell.yml). Build from the repository root:
#   docker build -f services/robot_ur/Dockerfile -t afrg-robot-ur .
# ur_rtde is optional (robot_ur.backend = "fake" runs without it); ROBOT_UR_EXTRAS=rtde installs it.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_FIND_LINKS=/wheels
# e.g. --build-arg PIP_INSTALL_OPTS=--no-index to install only from docker/wheels (offline builds)
ARG PIP_INSTALL_OPTS=
ARG ROBOT_UR_EXTRAS=
ENV PIP_FIND_LINKS=${PIP_FIND_LINKS} PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# Pinocchio (the TCP pose) links the system's OpenMP runtime (absent from slim and minbase images).
RUN ldconfig -p | grep -q libgomp.so.1 || { apt-get update && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*; }
# Dependencies first, from the pyproject files alone: editing the code keeps this layer.
COPY shared/pyproject.toml /src/shared/
COPY services/controller/pyproject.toml /src/services/controller/
COPY services/robot_ur/pyproject.toml /src/services/robot_ur/
# The wheel folder is bind-mounted, not copied: it would stay in a layer of every image.
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    python3 -m venv /opt/afrg && /opt/afrg/bin/pip install --no-cache-dir ${PIP_INSTALL_OPTS} /src/shared \
    /src/services/controller "/src/services/robot_ur${ROBOT_UR_EXTRAS:+[$ROBOT_UR_EXTRAS]}"
COPY shared/ /src/shared/
COPY services/controller/ /src/services/controller/
COPY services/robot_ur/ /src/services/robot_ur/
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    /opt/afrg/bin/pip install --no-cache-dir --no-deps --force-reinstall ${PIP_INSTALL_OPTS} /src/shared \
    /src/services/controller /src/services/robot_ur
ENV PATH=/opt/afrg/bin:$PATH
ENTRYPOINT ["afrg"]
