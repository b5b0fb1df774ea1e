# The whole system as containers: one zenohd router and one container per service process.
# Services attach to the router in client mode (`--connect tls/zenohd:7447`); the matcher runs as
# several replicas that share the load (each declares its own worker key and liveliness token).
# `docker compose up` builds the shared image from ./Dockerfile. The router's port is published on
# the host's loopback only, so tools on the host can attach with `--router tls/127.0.0.1:7447`.
# TLS and access control (deploy/zenohd.json5): links are TLS only, and every process authenticates
# as its role with a `user:password` file. Both come as compose secrets; make them once with
# `aba credentials --tls --out secrets` (the folder is git-ignored). Tools on the host use
# ABA_ZENOH_TLS_CA=secrets/ca.pem ABA_ZENOH_CREDENTIALS=secrets/monitor.
# Your objects: the sim and the matchers read every catalogue file in $ABA_CATALOG (default
# ./deploy/catalog), the expert's oracle every correspondence file in $ABA_EXPERT (./deploy/expert).

x-aba-service: &aba-service
  image: aba:latest
  build:
    context: .
    dockerfile: Dockerfile
  depends_on:
    - zenohd
  restart: unless-stopped
  environment: &aba-env
    MUJOCO_GL: egl
    PYTHONUNBUFFERED: "1"
    ABA_ZENOH_CREDENTIALS: /run/secrets/brain
    ABA_ZENOH_TLS_CA: /run/secrets/ca
  secrets: [brain, ca]

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    secrets: [zenoh_users, router_cert, router_key]
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  sim:
    <<: *aba-service
    command: ["python", "-m", "services.sim", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "sim-0",
              "--catalog", "/etc/aba/catalog"]
    volumes:
      - ${ABA_CATALOG:-./deploy/catalog}:/etc/aba/catalog:ro
    environment:
      <<: *aba-env
      ABA_ZENOH_CREDENTIALS: /run/secrets/robot
    secrets: [robot, ca]

  policy:
    <<: *aba-service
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
      - ${ABA_CATALOG:-./deploy/catalog}:/etc/aba/catalog:ro
    deploy:
      replicas: 3

  expert:
    <<: *aba-service
    command: ["python", "-m", "services.expert", "--connect", "tls/zenohd:7447", "--namespace", "sim0", "--id", "expert-0",
              "--expert-file", "/etc/aba/expert"]
    volumes:
      - ${ABA_EXPERT:-./deploy/expert}:/etc/aba/expert:ro
    environment:
      <<: *aba-env
      ABA_ZENOH_CREDENTIALS: /run/secrets/expert
    secrets: [expert, ca]

secrets:
  zenoh_users:
    file: ./secrets/users
  robot:
    file: ./secrets/robot
  brain:
    file: ./secrets/brain
  expert:
    file: ./secrets/expert
  ca:
    file: ./secrets/ca.pem
  router_cert:
    file: ./secrets/router.pem
  router_key:
    file: ./secrets/router.key
