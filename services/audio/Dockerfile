# AFRG audio service. Build from the repository root:
#   docker build -f services/audio/Dockerfile -t afrg-audio .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG PIP_FIND_LINKS=/wheels
# e.g. --build-arg PIP_INSTALL_OPTS=--no-index to install only from docker/wheels (offline builds)
ARG PIP_INSTALL_OPTS=
# AUDIO_DEVICE=1: live input devices (sounddevice + PortAudio), for the real cell's microphone
ARG AUDIO_DEVICE=0
ENV PIP_FIND_LINKS=${PIP_FIND_LINKS} PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN [ "$AUDIO_DEVICE" = 0 ] || ldconfig -p | grep -q libportaudio.so.2 || { apt-get update \
    && apt-get install -y --no-install-recommends libportaudio2 && rm -rf /var/lib/apt/lists/*; }
# Dependencies first, from the pyproject files alone: editing the code keeps this layer.
COPY shared/pyproject.toml /src/shared/
COPY services/audio/pyproject.toml /src/services/audio/
# The wheel folder is bind-mounted, not copied: it would stay in a layer of every image.
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    python3 -m venv /opt/afrg && /opt/afrg/bin/pip install --no-cache-dir ${PIP_INSTALL_OPTS} /src/shared \
    "/src/services/audio$([ "$AUDIO_DEVICE" = 0 ] || echo '[device]')"
COPY shared/ /src/shared/
COPY services/audio/ /src/services/audio/
RUN --mount=type=bind,source=docker/wheels,target=/wheels \
    /opt/afrg/bin/pip install --no-cache-dir --no-deps --force-reinstall ${PIP_INSTALL_OPTS} /src/shared /src/services/audio
ENV PATH=/opt/afrg/bin:$PATH
ENTRYPOINT ["afrg"]
