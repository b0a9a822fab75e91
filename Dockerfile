# One image for every service; docker-compose.yml picks the entry point.
# BASE: an image with Python 3.11 and its venv module. The official one by default; where no
# registry can be reached, a Debian bookworm made with debootstrap (tools/compose_test.py).
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
# Services run as this user, never as root; runs/ is theirs.
RUN python3 -m venv /opt/venv && useradd --create-home --uid 1000 --user-group tgs && mkdir -p /app/runs \
    && chown tgs:tgs /app/runs
WORKDIR /app
COPY requirements.txt requirements.lock ./
# wheels/ may hold a wheelhouse made on the host (`make wheelhouse`): then nothing is
# downloaded. Else pip takes the registry, and the CPU build of torch (the pinned 2.13.0)
# from PyTorch's index: PyPI's default torch is a CUDA build.
COPY wheels/ /tmp/wheels/
RUN if ls /tmp/wheels/*.whl >/dev/null 2>&1; then \
      pip install --no-cache-dir --no-index --find-links /tmp/wheels -r requirements.txt -c requirements.lock; \
    else \
      pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.txt -c requirements.lock; \
    fi && rm -rf /tmp/wheels
COPY common common
COPY envs envs
COPY actors actors
COPY replay replay
COPY learner learner
COPY evaluator evaluator
COPY recorder recorder
COPY launcher launcher
COPY tools tools
USER tgs
ENV TGS_CONNECT=tcp/zenoh:7447 HOME=/home/tgs
CMD ["python", "-m", "launcher", "--help"]
