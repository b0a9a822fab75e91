# One image for every service; docker-compose.yml picks the entry point.
# BASE: an image with Python 3.11 and its venv module. The official one by default; where no
# registry can be reached, a Debian bookworm made with debootstrap (tests/compose/run.py).
ARG BASE=python:3.11-slim

FROM ${BASE} AS install
# TORCH_INDEX: where the pinned torch comes from when wheels/ is empty. PyTorch's CPU index by
# default; a CUDA build for a GPU learner by argument (compose: TGS_TORCH_INDEX, see
# docker-compose.gpu.yml), e.g. --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
# (the same torch 2.13.0, as 2.13.0+cu128; the image grows by the CUDA libraries, a few GB).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
COPY requirements.txt requirements.lock /tmp/
# wheels/ may hold a wheelhouse made on the host (`make wheelhouse`): then nothing is
# downloaded. Else pip takes the registry, and torch (the pinned 2.13.0) from
# TORCH_INDEX: PyPI's default torch is a CUDA build, so the CPU one comes from PyTorch's
# index unless asked. (This stage is thrown away: the wheels never reach the final image.)
COPY wheels/ /tmp/wheels/
RUN if ls /tmp/wheels/*.whl >/dev/null 2>&1; then \
      /opt/venv/bin/pip install --no-cache-dir --no-index --find-links /tmp/wheels -r /tmp/requirements.txt -c /tmp/requirements.lock; \
    else \
      /opt/venv/bin/pip install --no-cache-dir --extra-index-url "${TORCH_INDEX}" \
        -r /tmp/requirements.txt -c /tmp/requirements.lock; \
    fi

FROM ${BASE}
ENV PYTHONUNBUFFERED=1 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH HOME=/home/tgs
COPY --from=install /opt/venv /opt/venv
# Services run as this user, never as root; runs/ is theirs (a bind mount keeps the host's owner).
RUN useradd --create-home --uid 1000 --user-group tgs && mkdir -p /app/runs && chown tgs:tgs /app/runs
WORKDIR /app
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
ENV TGS_CONNECT=tcp/zenoh:7447
CMD ["python", "-m", "launcher", "--help"]
