# omnipq on Ray 2.61 (CPU). Build from the repository root:
#   docker build -f docker/Dockerfile -t omnipq:cpu .
# GPU variant: use FROM rayproject/ray:2.61.0-py311-gpu and, in both pip lines, replace
# the cpu wheel index by the CUDA one that matches the image (https://pytorch.org lists the
# CUDA builds of torch 2.13.0, e.g. .../whl/cu130); set [ray] use_gpu = true in the job
# (nccl backend, one GPU per Train worker).
FROM rayproject/ray:2.61.0-py311

USER root
# open3d's import links to libusb (measured: ImportError libusb-1.0.so.0 without it) and to
# the GL, EGL and X11 client libraries (ldd of its pybind module; scripts/setup.sh).
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libx11-6 \
    && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /home/ray/omnipq
RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users omnipq ./omnipq
COPY --chown=ray:users jobs ./jobs
# torch named again: pip's resolver otherwise swaps the installed wheel for a newer build
# from PyPI that the package's range also admits (scripts/setup.sh saw a 5 GB CUDA one).
RUN pip install --no-cache-dir ".[dev]" "torch==2.13.0" \
    --extra-index-url https://download.pytorch.org/whl/cpu

# Token auth stays on (Ray 2.61 default); mount or create ~/.ray/auth_token per cluster.
ENV OMP_NUM_THREADS=1
CMD ["python", "-m", "omnipq.job", "--help"]
