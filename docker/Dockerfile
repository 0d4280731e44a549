# omnipq on Ray 2.61 (CPU). Build from the repository root:
#   docker build -f docker/Dockerfile -t omnipq:cpu .
# GPU variant: use FROM rayproject/ray:2.61.0-py311-gpu (CUDA 12) and replace the torch
# line with the matching CUDA wheel index (https://download.pytorch.org/whl/cu124);
# set [ray] use_gpu = true in the job (nccl backend, one GPU per Train worker).
FROM rayproject/ray:2.61.0-py311

USER root
# open3d imports only with libusb (measured: ImportError libusb-1.0.so.0 without it).
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 \
    && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /home/ray/omnipq
RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users omnipq ./omnipq
COPY --chown=ray:users jobs ./jobs
RUN pip install --no-cache-dir ".[dev]"

# Token auth stays on (Ray 2.61 default); mount or create ~/.ray/auth_token per cluster.
ENV OMP_NUM_THREADS=1
CMD ["python", "-m", "omnipq.job", "--help"]
