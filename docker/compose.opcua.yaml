# The demo deployment through OPC UA: the CSTH emulator as an OPC UA server (Basic256Sha256
# SignAndEncrypt, trusted client certificates, user/password), the OPC UA bridge, the Zenoh
# router of the secured profile, the control service and the viewer. From the repository root,
# with a wheelhouse that holds the optional extra (the build reaches no registry: docker/Dockerfile):
#   rm -rf wheels && pip wheel '.[opcua]' -w wheels/
#   docker compose -f docker/compose.yaml build
#   docker compose -f docker/compose.opcua.yaml up --build
# See docs/opcua.md (the router needs the bridge rules given there for bridge/*/events).
name: apc-opcua

x-opcua-image: &opcua-image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    # The emulator's image with the optional extra `opcua` (asyncua), from the same wheelhouse: no
    # pip run against an index inside the build.
    target: emulator
    args:
      APC_EXTRAS: "[opcua]"
  image: apc-opcua:latest

services:
  opcua-certs:
    # One-shot: self-signed application certificates in a shared volume, the bridge's certificate
    # in the emulator's trust list. A site uses certificates from its own CA instead.
    <<: *opcua-image
    # root only to own the fresh volume; the files are then handed to the image's apc user.
    user: root
    entrypoint: ["sh", "-c"]
    command:
      - >-
        test -f /certs/emulator-cert.der ||
        (apc bridge certs --out /certs --name emulator --uri urn:apc-ftcs:plant-emulator --server
        --host plant-emulator &&
        apc bridge certs --out /certs --name bridge --uri urn:apc-ftcs:opcua-bridge &&
        mkdir -p /certs/trusted && cp /certs/bridge-cert.der /certs/trusted/ &&
        chown -R 10001:10001 /certs)
    volumes:
      - opcua-certs:/certs
    restart: "no"

  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/zenoh-router.json5"]
    volumes:
      - ./zenoh/zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
      - ./zenoh/credentials.txt:/etc/zenoh/credentials.txt:ro
    ports:
      - "7447:7447/tcp"
    restart: unless-stopped

  plant-emulator:
    <<: *opcua-image
    command:
      - emulate
      - --scenario
      - /app/scenarios/csth-sequential.toml
      - --opcua
      - opc.tcp://0.0.0.0:4840/apc/
      - --opcua-security
      - sign_encrypt
      - --opcua-cert
      - /certs/emulator-cert.der
      - --opcua-key
      - /certs/emulator-key.pem
      - --opcua-trust
      - /certs/trusted
      - --opcua-users
      - /etc/apc/opcua-users.txt
    volumes:
      - opcua-certs:/certs:ro
      - ./opcua/users.txt:/etc/apc/opcua-users.txt:ro
    depends_on:
      opcua-certs:
        condition: service_completed_successfully
    restart: "no"

  bridge:
    <<: *opcua-image
    command:
      - bridge
      - opcua
      - --config
      - /etc/apc/bridge.toml
      - --zenoh-config
      - /etc/apc/zenoh-plant.json5
    volumes:
      - ./opcua/bridge.toml:/etc/apc/bridge.toml:ro
      - ./opcua/bridge-password.txt:/etc/apc/bridge-password.txt:ro
      - opcua-certs:/etc/apc/certs:ro
      # The bridge speaks for the plant on the bus: it uses the plant identity.
      - ./zenoh/zenoh-plant.json5:/etc/apc/zenoh-plant.json5:ro
    depends_on:
      - zenoh-router
      - plant-emulator
    restart: unless-stopped

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: service
    image: apc-service:latest
    command:
      - serve
      - --config
      - /etc/apc/service.toml
      - --zenoh-config
      - /etc/apc/zenoh-service.json5
      - --state-dir
      - /var/lib/apc
    volumes:
      - ./service.toml:/etc/apc/service.toml:ro
      - ./zenoh/zenoh-service.json5:/etc/apc/zenoh-service.json5:ro
      - apc-state:/var/lib/apc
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
      - "127.0.0.1:9090:9090/tcp"
      - "127.0.0.1:9876:9876/tcp"
    restart: unless-stopped

volumes:
  apc-state:
  opcua-certs:
