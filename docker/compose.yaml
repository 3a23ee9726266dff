# A router and one FEM and one DEM app on a private network; run a workflow against them with
#   docker compose run --rm workflow run my_workflow.py
# (untested here: no Docker engine on the development machines)
services:
  router:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment: {MUPIF_LITE_CONNECT: ""}
  fem:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["serve", "fem", "--name", "fem1"]
    depends_on: [router]
  dem:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["serve", "dem", "--name", "dem1"]
    depends_on: [router]
  workflow:
    build: {context: .., dockerfile: docker/Dockerfile}
    profiles: ["manual"]
    depends_on: [fem, dem]
