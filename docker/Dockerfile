# mupif-lite: the framework, the FEM app and the DEM app with its builtin (numba) engine, and Dask (the
# `cluster` extra): one image for every role of docker/compose.yaml (router, Dask scheduler and workers,
# workflow). Debian 12 (bookworm) under Python 3.11, as install.sh expects.
#   docker build -f docker/Dockerfile -t mupif-lite .        (from the repository root)
# NOTE: no container engine runs on the development machine (only the docker client is installed), so this
# file has not been built there; tests/distributed/test_docker.py checks it against pyproject.toml and the CLI.
FROM python:3.11-slim-bookworm
RUN apt-get update -qq \
    && apt-get install -y -qq --no-install-recommends build-essential libsuitesparse-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/mupif-lite
COPY pyproject.toml README.md install.sh ./
COPY mupif_lite ./mupif_lite
COPY apps ./apps
COPY workflows ./workflows
COPY bench ./bench
# editable, as install.sh does: apps and workflows are found by module name from this checkout
RUN pip install --no-cache-dir -e ".[cluster,plot]" \
    && (pip install --no-cache-dir "scikit-sparse==0.4.16" \
        || echo "scikit-sparse did not build: the FEM app falls back to SuperLU")
RUN useradd --create-home --uid 1000 mupif && mkdir -p /runs && chown mupif /runs
USER mupif
# the DEM kernels compile on first use (~40-150 s) into ~/.cache/mupif-lite/numba (the volume "cache")
ENV PYTHONUNBUFFERED=1
CMD ["mupif-lite", "--help"]
