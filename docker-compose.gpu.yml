# The learner on a GPU: an image with a CUDA build of torch, and the learner's container given
# one NVIDIA GPU (the host needs the NVIDIA Container Toolkit). Every other service stays on CPU.
#
#   TGS_TORCH_INDEX=https://download.pytorch.org/whl/cu128 docker compose \
#     -f docker-compose.yml -f docker-compose.override.yml -f docker-compose.gpu.yml \
#     up --build --abort-on-container-exit --exit-code-from monitor
#
# The learner's --device is auto by default: CUDA when torch sees a device, else CPU. This file
# makes it cuda, so that a container without the GPU (or an image with the CPU torch) fails at
# once with a message that says so (exit 78, not restarted) instead of training slowly on CPU.
# The figures that say when a GPU pays: `python -m bench.learner_device` (docs/BENCHMARKS.md).
services:
  learner:
    command: sh -c 'exec python -m launcher.keep -- learner --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" --device cuda $$TGS_ARGS'
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
