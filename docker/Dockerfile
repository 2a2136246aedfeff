# Images of the control service, the plant emulator and the Rerun web viewer: one build, three
# targets sharing the installed project.
#
# The project and its dependencies come from a wheelhouse made on the host, with the host's own
# pip configuration (index, proxy, certificates), so that the build itself reaches no registry
# and none of that configuration ends up in an image. From the repository root:
#   rm -rf wheels && pip wheel . -w wheels/
#   docker build -f docker/Dockerfile --target service  -t apc-service  .
#   docker build -f docker/Dockerfile --target emulator -t apc-emulator .
#   docker build -f docker/Dockerfile --target viewer   -t apc-viewer   .
# (docker/compose.yaml does the three.) The wheelhouse holds whatever pyproject.toml lists, so a
# new package of the project needs no change here. The context is filtered by
# Dockerfile.dockerignore (BuildKit and podman/buildah read <Dockerfile>.dockerignore).
#
# BASE_IMAGE: any Debian-based image with Python 3.11 and its venv module: python:3.11-slim on a
# site, or one made from Debian packages where no registry is reachable (docs/deploy.md).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS install
# APC_EXTRAS: optional extras of the project, e.g. "[opcua]" (the wheelhouse must hold them:
# `pip wheel '.[opcua]' -w wheels/`).
ARG APC_EXTRAS=""
COPY wheels /tmp/wheels
# A venv, not the system site-packages: Debian's Python refuses a system-wide pip install (PEP 668)
# and the image's own Python packages stay apart. --no-index: only the wheelhouse is used.
RUN python3 -m venv /opt/apc \
    && PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
       /opt/apc/bin/pip install --no-index --find-links /tmp/wheels "apc-ftcs${APC_EXTRAS}"

FROM ${BASE_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/apc/bin:$PATH
# Only the venv crosses over: the wheelhouse stays in the install stage, out of every image.
COPY --from=install /opt/apc /opt/apc
WORKDIR /app
# Data files read at run time: the installed package looks for models in APC_MODELS_DIR.
COPY models ./models
COPY scenarios ./scenarios
ENV APC_MODELS_DIR=/app/models
# An unprivileged user owns nothing in the image but the state directory. Its uid and gid are
# fixed (10001), so a bind-mounted state directory on a host can be given to it by number.
RUN groupadd --gid 10001 apc \
    && useradd --uid 10001 --gid apc --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin apc \
    && install -d -o apc -g apc -m 0750 /var/lib/apc
USER apc
ENTRYPOINT ["apc"]
CMD ["--help"]

FROM base AS emulator
CMD ["emulate", "--scenario", "/app/scenarios/csth-sequential.toml"]

FROM base AS service
# A named volume mounted here starts with this directory's owner (apc) and mode.
VOLUME ["/var/lib/apc"]
CMD ["serve", "--state-dir", "/var/lib/apc"]

FROM base AS viewer
# The rerun CLI of the rerun-sdk package: a gRPC proxy on 9876 (the service streams to it) and
# the web viewer on 9090 in front of it.
EXPOSE 9090 9876
ENTRYPOINT ["rerun"]
CMD ["--serve-web", "--bind", "0.0.0.0", "--port", "9876", "--web-viewer-port", "9090"]
