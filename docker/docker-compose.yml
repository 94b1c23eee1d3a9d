# A simulated convoy in containers: Zenoh router, world simulator (robots with virtual
# Arduinos, a virtual URG-04LX on the leader), the topology authority, the offboard service
# (mapper + planner), a leader (r0) and four followers (r1..r4).
#
#   docker compose -f docker/docker-compose.yml up --build
#
# Every agent runs the robot image (no numpy, as on a Raspberry Pi) with its own config file
# from docker/config/ and reaches the router at tcp/router:7447 (explicit endpoints: Docker
# networks carry no multicast scouting) and its Arduino at socket://world:<port>.
# Fleet size: docker/README.md, "Fleet size" (a service block + a config file + a [[robots]]
# table). The leader drives the scripted lab course and streams its scans; the offboard
# service maps them and publishes the map (goals: docker/README.md, "The offboard service").

name: convoy

x-common: &common
  init: true
  restart: unless-stopped
  networks: [convoy]
  stop_grace_period: 10s

x-env: &env
  CONVOY_FLEET: demo
  CONVOY_ZENOH__CONNECT: '["tcp/router:7447"]'
  CONVOY_LOG_LEVEL: INFO

x-laptop: &laptop
  <<: *common
  image: convoy-runtime/laptop:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile.laptop
  volumes:
    - ./config:/etc/convoy:ro
    - convoy-data:/data

x-agent: &agent
  <<: *common
  image: convoy-runtime/robot:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile.robot
  depends_on:
    router:
      condition: service_healthy
    world:
      condition: service_healthy
  healthcheck: &agent-health
    test: ["CMD", "convoy", "health", "--alive", "r0"]
    interval: 10s
    timeout: 8s
    retries: 3
    start_period: 20s

services:
  router:
    <<: *laptop
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      <<: *env
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD", "convoy", "doctor", "--endpoint", "tcp/127.0.0.1:7447", "--timeout-s", "2"]
      interval: 5s
      timeout: 8s
      retries: 5
      start_period: 10s

  world:
    <<: *laptop
    command: ["world", "--config", "/etc/convoy/world.toml"]
    environment:
      <<: *env
    # The virtual Arduinos (and the leader's virtual URG), so that a robot agent outside
    # Docker, e.g. on the host, can also drive a simulated robot at socket://localhost:<port>.
    ports:
      - "7101:7101"
      - "7102:7102"
      - "7103:7103"
      - "7104:7104"
      - "7105:7105"
      - "7201:7201"
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "convoy", "health", "--alive", "world", "--listening", "7101"]
      interval: 5s
      timeout: 8s
      retries: 5
      start_period: 10s

  topology:
    <<: *laptop
    command: ["topology", "serve", "--robots", "r0,r1,r2,r3,r4"]
    environment:
      <<: *env
    depends_on:
      router:
        condition: service_healthy

  offboard:
    <<: *laptop
    command: ["offboard", "--config", "/etc/convoy/offboard.toml"]
    environment:
      <<: *env
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "convoy", "health", "--alive", "offboard"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 20s

  r0:
    <<: *agent
    command: ["agent", "--config", "/etc/convoy/robot.toml"]
    environment:
      <<: *env
    volumes:
      - ./config/r0.toml:/etc/convoy/robot.toml:ro

  r1:
    <<: *agent
    command: ["agent", "--config", "/etc/convoy/robot.toml"]
    environment:
      <<: *env
    volumes:
      - ./config/r1.toml:/etc/convoy/robot.toml:ro
    healthcheck:
      <<: *agent-health
      test: ["CMD", "convoy", "health", "--alive", "r1"]

  r2:
    <<: *agent
    command: ["agent", "--config", "/etc/convoy/robot.toml"]
    environment:
      <<: *env
    volumes:
      - ./config/r2.toml:/etc/convoy/robot.toml:ro
    healthcheck:
      <<: *agent-health
      test: ["CMD", "convoy", "health", "--alive", "r2"]

  r3:
    <<: *agent
    command: ["agent", "--config", "/etc/convoy/robot.toml"]
    environment:
      <<: *env
    volumes:
      - ./config/r3.toml:/etc/convoy/robot.toml:ro
    healthcheck:
      <<: *agent-health
      test: ["CMD", "convoy", "health", "--alive", "r3"]

  r4:
    <<: *agent
    command: ["agent", "--config", "/etc/convoy/robot.toml"]
    environment:
      <<: *env
    volumes:
      - ./config/r4.toml:/etc/convoy/robot.toml:ro
    healthcheck:
      <<: *agent-health
      test: ["CMD", "convoy", "health", "--alive", "r4"]

networks:
  convoy: {}

volumes:
  # Recordings and reports (convoy record / convoy report write into /data).
  convoy-data: {}
