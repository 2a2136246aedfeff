# Override for where the eclipse/zenoh image cannot be pulled (no registry, as on the project's
# test machines): the router becomes a Zenoh session in router mode of the Zenoh Python library
# in the service image (zenoh_router.py), with the same config, credentials and port.
#   docker compose -f docker/compose.yaml -f docker/compose.python-router.yaml up --build
# A site runs zenohd (compose.yaml's image, or a host install): docs/deploy.md.
services:
  zenoh-router:
    image: apc-service:latest
    # The image is built by the `service` entry; never look for it in a registry.
    pull_policy: never
    # compose.yaml's command (--config FILE) becomes this script's arguments, as zenohd's.
    entrypoint: ["python", "/etc/zenoh/zenoh_router.py"]
    volumes:
      - ./zenoh_router.py:/etc/zenoh/zenoh_router.py:ro
    read_only: true
