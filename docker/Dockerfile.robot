# syntax=docker/dockerfile:1
# The robot agent image: the robot-side dependency set only (no numpy, no kiss-icp), as on a
# Raspberry Pi. Build context: the repository root (docker compose does this):
#   docker build -f docker/Dockerfile.robot -t convoy-runtime/robot .
#   docker run --rm convoy-runtime/robot doctor

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocols ./protocols
COPY convoy_runtime ./convoy_runtime
COPY robots ./robots
COPY offboard ./offboard
RUN pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
COPY --from=build /wheels /wheels
# The base dependencies only: the image must be what a robot runs, so numpy must be absent.
RUN pip install /wheels/*.whl \
    && rm -rf /wheels \
    && convoy doctor --json > /dev/null \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('numpy') is not None)" \
    && groupadd --system --gid 10001 convoy \
    && useradd --system --uid 10001 --gid 10001 --groups dialout --create-home \
       --home-dir /home/convoy convoy \
    && mkdir -p /etc/convoy /data \
    && chown 10001:10001 /data
# The numeric uid alone (no group) keeps the supplementary group dialout (serial devices).
USER 10001
WORKDIR /home/convoy
ENTRYPOINT ["convoy"]
CMD ["agent", "--config", "/etc/convoy/robot.toml"]
