# The whole system as containers: one zenohd router and one container per service process.
# Services attach to the router in client mode (`--connect tls/zenohd:7447`); the matcher runs as
# several replicas that share the load (each declares its own worker key and liveliness token).
#
# Images (none has torch; deploy/images.sh builds all of them, also on a machine with no registry):
#   localhost/aba:sim     the simulator (EXTRAS=sim, Mesa's EGL)
#   localhost/aba:slim    the detector, the matchers and the expert (EXTRAS="vision console")
#   localhost/aba:policy  the policy (EXTRAS=serve: OpenVINO, ONNX Runtime)
# `docker compose up` (or `docker-compose up` / `podman-compose up` where compose v2 is missing)
# builds from ./Dockerfile any image that is not there; the router's image is eclipse/zenoh:1.10.2
# from Docker Hub, or ABA_ZENOHD_IMAGE=localhost/aba-zenohd:1.10.2 (deploy/images.sh).
#
# The checkpoints are mounted, not built in: ABA_CHECKPOINTS (default ./checkpoints), with each
# task's exported networks in <task>/onnx/ (deploy/images.sh, or `python -m services.policy.export
# checkpoints/* --into-checkpoint`). The router's port is published on the host's loopback only
# (ABA_ZENOH_PORT, default 7447), so tools on the host attach with `--router tls/127.0.0.1:7447`.
#
# TLS and access control (deploy/zenohd.json5): links are TLS only, and every process authenticates
# as its role with a `user:password` file. Both come as compose secrets from ABA_SECRETS (default
# ./secrets, git-ignored); make them once with `aba credentials --tls --out secrets`. From the host,
# rollouts run as brain (ABA_ZENOH_CREDENTIALS=secrets/brain) and read-only tools as monitor
# (secrets/monitor), both with ABA_ZENOH_TLS_CA=secrets/ca.pem.
# Your objects: the sim and the matchers read every catalogue file in $ABA_CATALOG (default
# ./deploy/catalog), the expert's oracle every correspondence file in $ABA_EXPERT (./deploy/expert).
#
# Restarts: `restart: unless-stopped` brings a container back when its process exits or is killed
# (`kill -9` of its pid) and after the engine restarts; not one stopped by `docker kill`,
# `podman kill` or `stop`, which count as a manual stop. `aba up --restart` restarts a process
# that exits; here the engine does.

x-aba-service: &aba-service
  image: localhost/aba:slim
  build: &aba-build
    context: .
    dockerfile: Dockerfile
    args: { EXTRAS: "vision console" }
  depends_on:
    - zenohd
  restart: unless-stopped
  environment: &aba-env
    PYTHONUNBUFFERED: "1"
    ABA_ZENOH_CREDENTIALS: /run/secrets/brain
    ABA_ZENOH_TLS_CA: /run/secrets/ca
  volumes:
    - ${ABA_CHECKPOINTS:-./checkpoints}:/app/checkpoints:ro
  secrets: [brain, ca]

services:
  zenohd:
    image: ${ABA_ZENOHD_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    secrets: [zenoh_users, router_cert, router_key]
    ports:
      - "127.0.0.1:${ABA_ZENOH_PORT:-7447}:7447"
    restart: unless-stopped

  sim:
    <<: *aba-service
    image: localhost/aba:sim
    build:
      <<: *aba-build
      args: { EXTRAS: "sim", APT: "libegl1 libegl-mesa0 libgl1-mesa-dri libgles2" }
    command: ["python", "-m", "services.sim", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "sim-0",
              "--catalog", "/etc/aba/catalog"]
    volumes:
      - ${ABA_CATALOG:-./deploy/catalog}:/etc/aba/catalog:ro
    environment:
      <<: *aba-env
      MUJOCO_GL: egl
      ABA_ZENOH_CREDENTIALS: /run/secrets/robot
    secrets: [robot, ca]

  policy:
    <<: *aba-service
    image: localhost/aba:policy
    build:
      <<: *aba-build
      args: { EXTRAS: "serve" }
    command: ["python", "-m", "services.policy", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "policy-0"]

  detector:
    <<: *aba-service
    command: ["python", "-m", "services.detector", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "detector-0"]

  matcher:
    <<: *aba-service
    # no --id: each replica derives a unique worker id from its container hostname and pid
    command: ["python", "-m", "services.matcher", "--connect", "tls/zenohd:7447", "--namespace", "sim0",
              "--catalog", "/etc/aba/catalog"]
    volumes:
      - ${ABA_CHECKPOINTS:-./checkpoints}:/app/checkpoints:ro
      - ${ABA_CATALOG:-./deploy/catalog}:/etc/aba/catalog:ro
    deploy:
      replicas: 3

  expert:
    <<: *aba-service
    command: ["python", "-m", "services.expert", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "expert-0",
              "--expert-file", "/etc/aba/expert"]
    volumes:
      - ${ABA_CHECKPOINTS:-./checkpoints}:/app/checkpoints:ro
      - ${ABA_EXPERT:-./deploy/expert}:/etc/aba/expert:ro
    environment:
      <<: *aba-env
      ABA_ZENOH_CREDENTIALS: /run/secrets/expert
    secrets: [expert, ca]

secrets:
  zenoh_users:
    file: ${ABA_SECRETS:-./secrets}/users
  robot:
    file: ${ABA_SECRETS:-./secrets}/robot
  brain:
    file: ${ABA_SECRETS:-./secrets}/brain
  expert:
    file: ${ABA_SECRETS:-./secrets}/expert
  ca:
    file: ${ABA_SECRETS:-./secrets}/ca.pem
  router_cert:
    file: ${ABA_SECRETS:-./secrets}/router.pem
  router_key:
    file: ${ABA_SECRETS:-./secrets}/router.key
