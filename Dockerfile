# The relay image (shared/ and relay/ only: the Betaflight backend, fc-setup and doctor
# included). Core install only (pydantic, aiohttp, pyserial-asyncio): no pygame, no
# matplotlib. Built and tried in CI for amd64 (deploy/image-test.sh, with a Betaflight SITL
# session). On a Pi (arm64, armv7) it builds natively with podman; the Pi's arm64 image is
# also made on an amd64 machine without an engine or binfmt_misc by deploy/image-foreign.sh
# (CI builds and tries arm64; armhf/armv7 works by the same script, tried by hand only).
# The serial device and the key are passed in at run time; see docs/DEPLOY.md:
#   podman run -d --name quadlink-relay --device /dev/quadlink-fc \
#     -v /etc/quadlink/relay.key:/run/secrets/quadlink-relay.key:ro \
#     -v quadlink-state:/var/lib/quadlink-relay -p 14650:14650/udp quadlink-relay
# BASE may be any Debian-like image with python3 (>= 3.11) and its venv module;
# CI builds on a local debootstrap base (deploy/image-test.sh).
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

COPY pyproject.toml README.md /src/
COPY shared/ /src/shared/
COPY relay/ /src/relay/

RUN python3 -m venv /opt/quadlink \
    && /opt/quadlink/bin/pip install --no-cache-dir /src \
    && rm -rf /src /opt/quadlink/bin/groundstation /opt/quadlink/bin/quad-sim \
        /opt/quadlink/bin/quadlink-reflector \
    && useradd --system --uid 10001 --gid dialout --no-create-home \
        --home-dir /var/lib/quadlink-relay --shell /usr/sbin/nologin quadlink \
    && mkdir -p /var/lib/quadlink-relay /etc/quadlink \
    && chown quadlink:dialout /var/lib/quadlink-relay \
    && chmod 0700 /var/lib/quadlink-relay

ENV PATH=/opt/quadlink/bin:$PATH \
    QUADLINK_RELAY_SERIAL=/dev/quadlink-fc \
    QUADLINK_RELAY_LISTEN=0.0.0.0:14650 \
    QUADLINK_RELAY_KEY=/run/secrets/quadlink-relay.key \
    QUADLINK_RELAY_HTTP=127.0.0.1:8650

# uid 10001 = quadlink, gid 20 = dialout (Debian), numeric so the host can resolve it
USER 10001:20
WORKDIR /var/lib/quadlink-relay
VOLUME ["/var/lib/quadlink-relay"]
EXPOSE 14650/udp

HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["python3", "-m", "relay.healthcheck"]

STOPSIGNAL SIGTERM
ENTRYPOINT ["relay"]
