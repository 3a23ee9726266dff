# A mupif-lite deployment: a Zenoh router with authentication, a Dask scheduler, two Dask workers that
# start the FEM and DEM apps, and a workflow run that places its apps on them (README: "Deploy / across hosts").
#
#   cd docker
#   mkdir -p secrets && pw=$(openssl rand -hex 16)
#   printf 'mupif:%s\n' "$pw" > secrets/users.txt && printf '%s\n' "$pw" > secrets/password.txt
#   docker compose up --build workflow        # router, scheduler and workers come up with it
#
# Every process talks to the router as user "mupif" with the password file mounted as a secret (never on
# a command line). The Dask scheduler port is not published: Dask runs what its clients submit, so it is
# only reachable on this compose network (give it TLS before publishing it; README).
# NOTE: no container engine runs on the development machine; tests/distributed/test_docker.py checks this
# file (services, commands against the CLI, secrets) and the same entrypoints run as plain processes in
# network-namespace hosts in tests/distributed/.
name: mupif-lite

x-mupif: &mupif
  image: mupif-lite:latest
  build: {context: .., dockerfile: docker/Dockerfile}
  environment: &mupif-env
    MUPIF_LITE_USER: mupif
    MUPIF_LITE_PASSWORD_FILE: /run/secrets/mupif_password
    MUPIF_LITE_LEASE_MS: "2000"
  secrets: [mupif_password]
  volumes: ["cache:/home/mupif/.cache/mupif-lite"]

services:
  router:
    <<: *mupif
    command: ["mupif-lite", "router", "--listen", "tcp/0.0.0.0:7447", "--users", "/run/secrets/mupif_users"]
    secrets: [mupif_users, mupif_password]
    ports: ["7447:7447"]          # apps and workflows on other hosts may join (they need the password too)

  scheduler:
    <<: *mupif
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786"]

  worker1:
    <<: *mupif
    hostname: worker1
    command: ["mupif-lite", "dask-worker", "--scheduler", "tcp://scheduler:8786", "--offer", "fem,dem",
              "--resources", "dem=4", "--connect", "tcp/router:7447"]
    depends_on: [router, scheduler]

  worker2:
    <<: *mupif
    hostname: worker2
    command: ["mupif-lite", "dask-worker", "--scheduler", "tcp://scheduler:8786", "--offer", "fem,dem",
              "--resources", "dem=4", "--connect", "tcp/router:7447"]
    depends_on: [router, scheduler]

  worker-yade:                    # `docker compose --profile yade up`: a worker whose DEM apps can use YADE
    <<: *mupif
    image: mupif-lite-yade:latest
    build: {context: .., dockerfile: docker/Dockerfile.yade}
    hostname: worker-yade
    profiles: [yade]
    command: ["mupif-lite", "dask-worker", "--scheduler", "tcp://scheduler:8786", "--offer", "dem",
              "--resources", "dem=4", "--connect", "tcp/router:7447"]
    depends_on: [router, scheduler]

  workflow:
    <<: *mupif
    command: ["mupif-lite", "run", "uniaxial-strain", "--cluster", "tcp://scheduler:8786",
              "--connect", "tcp/router:7447", "--quick", "--json", "/runs/uniaxial-strain.json"]
    environment:
      <<: *mupif-env
      MUPIF_LITE_CLUSTER_WORKERS: "2"   # the farm counts dem slots once both workers have registered
    volumes: ["cache:/home/mupif/.cache/mupif-lite", "runs:/runs"]
    depends_on: [worker1, worker2]
    restart: "no"

secrets:
  mupif_users: {file: ./secrets/users.txt}        # user:password lines: who the router admits
  mupif_password: {file: ./secrets/password.txt}  # the password of user "mupif" (one line)

volumes:
  cache: {}
  runs: {}
