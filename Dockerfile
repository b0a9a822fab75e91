# One image for every service; docker-compose.yml picks the entry point.
FROM python:3.11-slim
WORKDIR /app
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
COPY requirements.txt requirements.lock ./
# The CPU build of torch (the pinned 2.13.0) from PyTorch's index: PyPI's default is a CUDA build.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu \
      -r requirements.txt -c requirements.lock
COPY common common
COPY envs envs
COPY actors actors
COPY replay replay
COPY learner learner
COPY evaluator evaluator
COPY recorder recorder
COPY launcher launcher
COPY tools tools
ENV TGS_CONNECT=tcp/zenoh:7447
CMD ["python", "-m", "launcher", "--help"]
