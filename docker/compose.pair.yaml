# A hot-standby pair of the control service (docs/availability.md), as an override of compose.yaml:
#   docker compose -f docker/compose.yaml -f docker/compose.pair.yaml up --build
# `service` becomes instance a of the pair and `service-b` instance b; each has its own state
# volume (retained state, event log, epoch). In a plant the two run on different hosts (the
# systemd drop-in apc-service.pair.conf); here they share the router, which is what a test can reach.
services:
  service:
    # A string, as compose.yaml's: podman-compose 1.0.3 would append a list to the base's command.
    command: "serve --config /etc/apc/service.toml --zenoh-config /etc/apc/zenoh-service.json5 --state-dir /var/lib/apc --redundancy auto --instance a"

  service-b:
    image: apc-service:latest
    # Built by `service`; never looked for in a registry.
    pull_policy: never
    command: "serve --config /etc/apc/service.toml --zenoh-config /etc/apc/zenoh-service.json5 --state-dir /var/lib/apc --redundancy auto --instance b"
    volumes:
      - ./service.toml:/etc/apc/service.toml:ro
      - ./zenoh/zenoh-service.json5:/etc/apc/zenoh-service.json5:ro
      - apc-state-b:/var/lib/apc
    read_only: true
    depends_on:
      - zenoh-router
      - service
    restart: unless-stopped

volumes:
  apc-state-b:
