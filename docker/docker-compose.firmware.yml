# The compose fleet on real firmware: every robot's Uno is the firmware ELF of robots/firmware
# running in simavr (the board bridge), instead of the Python model of it. Only the world
# service changes; the agents connect to socket://world:<port> as before.
#
#   docker compose -f docker/docker-compose.yml -f docker/docker-compose.firmware.yml up --build
#
# Each board is a bridge process paced to real time (a few percent of a core at rest); give
# the world's container the CPU for five of them. See docs/world.md, "Firmware boards".

services:
  world:
    image: convoy-runtime/world-firmware:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile.firmware
    environment:
      CONVOY_BOARD: firmware
      CONVOY_FIRMWARE__ELF: /opt/convoy/firmware/convoy_firmware.elf
      CONVOY_FIRMWARE__BRIDGE: /opt/convoy/firmware/board_bridge
