# The demo deployment: a Zenoh router with the secured profile, the CSTH plant emulator, the
# control service and a Rerun web viewer. From the repository root, with the wheelhouse the
# images install from (docker/Dockerfile):
#   rm -rf wheels && pip wheel . -w wheels/
#   docker compose -f docker/compose.yaml up --build
# then open http://localhost:9090 for the operator traces. See docs/deploy.md (podman-compose:
# `-p apc`, as it ignores `name:`).
name: apc

services:
  zenoh-router:
    # Keep the router's version equal to the eclipse-zenoh Python package installed in the images.
    # Where this image cannot be pulled, compose.python-router.yaml stands in for it.
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/zenoh-router.json5"]
    volumes:
      - ./zenoh/zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
      - ./zenoh/credentials.txt:/etc/zenoh/credentials.txt:ro
    ports:
      # Operators' tools on the host connect here (tcp/localhost:7447, zenoh-operator.json5).
      - "7447:7447/tcp"
    restart: unless-stopped

  emulator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: emulator
    image: apc-emulator:latest
    command:
      - emulate
      - --scenario
      - /app/scenarios/csth-sequential.toml
      - --zenoh-config
      - /etc/apc/zenoh-plant.json5
    volumes:
      - ./zenoh/zenoh-plant.json5:/etc/apc/zenoh-plant.json5:ro
    # Nothing in the image is written at run time: a compromised or buggy process cannot alter it.
    read_only: true
    depends_on:
      - zenoh-router
    # The scenario has an end (1500 s): the emulator exits 0 then and stays down.
    restart: "no"

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: service
    image: apc-service:latest
    # One string, not a list: an override file (compose.pair.yaml) then replaces it in podman-compose
    # 1.0.3 as in docker compose; podman-compose 1.0.3 appends an override's list to the base's.
    command: "serve --config /etc/apc/service.toml --zenoh-config /etc/apc/zenoh-service.json5 --state-dir /var/lib/apc"
    volumes:
      - ./service.toml:/etc/apc/service.toml:ro
      - ./zenoh/zenoh-service.json5:/etc/apc/zenoh-service.json5:ro
      - apc-state:/var/lib/apc
    # The state volume is the only place it writes (retained state, event log).
    read_only: true
    depends_on:
      - zenoh-router
      - viewer
    restart: unless-stopped

  viewer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: viewer
    image: apc-viewer:latest
    ports:
      # Loopback only: the viewer has no authentication (docs/deploy.md).
      - "127.0.0.1:9090:9090/tcp"
      - "127.0.0.1:9876:9876/tcp"
    read_only: true
    # rerun ignores SIGTERM as PID 1 (it sets no handler, and the kernel drops a default-action
    # signal to a namespace's init): a stop waited for the SIGKILL. An init forwards it.
    init: true
    restart: unless-stopped

volumes:
  apc-state:
