# One image for every mupif-lite role (router, fem, dem, workflow). Debian 12 so that YADE's packages
# (yade, python3-yade) and libsuitesparse-dev match what the tests use.
# NOTE: no Docker engine runs on the development machines; this file has not been built there.
FROM python:3.11-slim-bookworm
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends build-essential libsuitesparse-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/mupif-lite
COPY . .
RUN pip install --no-cache-dir -e ".[test]" && (pip install --no-cache-dir "scikit-sparse==0.4.16" || true)
ENV MUPIF_LITE_CONNECT=tcp/router:7447
ENTRYPOINT ["mupif-lite"]
