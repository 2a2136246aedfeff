# One host of a site (docs/deploy.md, "A site"): its Zenoh router, meshed with the other hosts', and
# its fleet. On each host, from the repository root (the images of docker/compose.yaml built there):
#   APC_HOST=apc-a APC_MESH='["tcp/apc-b:7447"]' docker compose -f docker/site/compose.host.yaml up -d
# APC_HOST is this host's name in site.toml; APC_MESH the other hosts' routers. Host networking: the
# router listens on the host's port 7447 for the other routers and the plants (OPC UA bridges), which
# connect to every host's router, and the fleet reaches its own router on 127.0.0.1.
name: apc-site

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/zenoh-router.json5", "--cfg", "connect/endpoints:${APC_MESH:?set APC_MESH}"]
    volumes:
      - ../zenoh/zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro
      - ../zenoh/credentials.txt:/etc/zenoh/credentials.txt:ro
    network_mode: host
    restart: unless-stopped

  fleet:
    image: apc-service:latest
    pull_policy: never
    # A string, as compose.yaml's commands are (podman-compose 1.0.3 appends an override's list).
    command: "serve --site /etc/apc/site.toml --host ${APC_HOST:?set APC_HOST}"
    volumes:
      - ./site.toml:/etc/apc/site.toml:ro
      - ../zenoh/zenoh-service.json5:/etc/apc/zenoh-service.json5:ro
      - apc-site-state:/var/lib/apc
    # The state volume is the only place it writes; a local file system, not a network share.
    read_only: true
    network_mode: host
    depends_on:
      - zenoh-router
    restart: unless-stopped

volumes:
  apc-site-state:
