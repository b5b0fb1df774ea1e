# The whole system as containers: one zenohd router and one container per service process.
# Services attach to the router in client mode (`--connect tcp/zenohd:7447`); the matcher runs as
# several replicas that share the load (each declares its own worker key and liveliness token).
# `docker compose up` builds the shared image from ./Dockerfile. The router's port is published on
# the host's loopback only, so tools on the host can attach with `--router tcp/127.0.0.1:7447`.
# Access control (deploy/zenohd.json5): every process authenticates as its role with a
# `user:password` file given as a compose secret; make them once with `aba credentials --out secrets`
# (the folder is git-ignored). Tools on the host use ABA_ZENOH_CREDENTIALS=secrets/monitor.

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
  secrets: [brain]

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    secrets: [zenoh_users]
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  sim:
    <<: *aba-service
    command: ["python", "-m", "services.sim", "--connect", "tcp/zenohd:7447", "--namespace", "sim0", "--id", "sim-0"]
    environment:
      <<: *aba-env
      ABA_ZENOH_CREDENTIALS: /run/secrets/robot
    secrets: [robot]

  policy:
    <<: *aba-service
    command: ["python", "-m", "services.policy", "--connect", "tcp/zenohd:7447", "--namespace", "sim0", "--id", "policy-0"]

  detector:
    <<: *aba-service
    command: ["python", "-m", "services.detector", "--connect", "tcp/zenohd:7447", "--namespace", "sim0", "--id", "detector-0"]

  matcher:
    <<: *aba-service
    # no --id: each replica derives a unique worker id from its container hostname and pid
    command: ["python", "-m", "services.matcher", "--connect", "tcp/zenohd:7447", "--namespace", "sim0"]
    deploy:
      replicas: 3

  expert:
    <<: *aba-service
    command: ["python", "-m", "services.expert", "--connect", "tcp/zenohd:7447", "--namespace", "sim0", "--id", "expert-0"]
    environment:
      <<: *aba-env
      ABA_ZENOH_CREDENTIALS: /run/secrets/expert
    secrets: [expert]

secrets:
  zenoh_users:
    file: ./secrets/users
  robot:
    file: ./secrets/robot
  brain:
    file: ./secrets/brain
  expert:
    file: ./secrets/expert
