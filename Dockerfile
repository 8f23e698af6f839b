# The bridge as a BlueOS extension (docs/blueos.md): `companion run` only, installed without the
# research (torch) and smoother (gtsam) extras. Build from the repository root:
#   docker build -t companion-nav .
#   docker buildx build --platform linux/arm64,linux/arm/v7 -t USER/companion-nav:0.1.0 --push .
# (arm/v7: add --build-arg PIP_EXTRA_INDEX_URL=https://www.piwheels.org/simple for numpy/scipy.)
FROM python:3.11-slim-bookworm

ARG VERSION=0.1.0
ARG REPOSITORY=companion-nav/companion-nav
ARG PIP_EXTRA_INDEX_URL=

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/companion-nav
COPY pyproject.toml README.md ./
COPY companion ./companion
COPY drivers ./drivers
COPY models ./models
COPY calib ./calib
# The service only: no extras. The check fails the build if torch or gtsam came in anyway.
RUN pip install . \
    && python -c "from importlib.util import find_spec as f; assert not (f('torch') or f('gtsam'))" \
    && rm -rf build companion drivers models calib
COPY blueos/bridge.toml /opt/companion-nav/bridge.default.toml
COPY blueos/entrypoint.sh /usr/local/bin/companion-entrypoint
RUN mkdir -p /app/config /app/logs /run/companion

# config: bridge.toml (written from bridge.default.toml on the first start); logs: the field log.
VOLUME ["/app/config", "/app/logs"]
# The status page ([status_page] port); with host networking this is documentation only.
EXPOSE 8090
STOPSIGNAL SIGTERM
ENTRYPOINT ["companion-entrypoint"]

# BlueOS extension metadata (the labels the BlueOS Extensions Repository reads).
LABEL version="${VERSION}"
LABEL permissions='\
{\
  "NetworkMode": "host",\
  "HostConfig": {\
    "NetworkMode": "host",\
    "Binds": [\
      "/usr/blueos/extensions/companion-nav/config:/app/config:rw",\
      "/usr/blueos/extensions/companion-nav/logs:/app/logs:rw",\
      "/dev:/dev:rw"\
    ],\
    "DeviceCgroupRules": [\
      "c 188:* rmw",\
      "c 166:* rmw",\
      "c 204:* rmw"\
    ]\
  }\
}'
LABEL authors='[\
  {\
    "name": "companion-nav contributors",\
    "email": "companion-nav@users.noreply.github.com"\
  }\
]'
LABEL company='{\
  "about": "Underwater navigation bridge: sensors on one clock, fusion, position into ArduSub",\
  "name": "companion-nav",\
  "email": "companion-nav@users.noreply.github.com"\
}'
LABEL type="device-integration"
LABEL tags='[\
  "positioning",\
  "navigation",\
  "doppler-velocity-log",\
  "usbl",\
  "mavlink"\
]'
# REPOSITORY (owner/name on GitHub) in double quotes: Docker expands ARGs there, not in '...'.
LABEL readme="https://raw.githubusercontent.com/${REPOSITORY}/{tag}/docs/blueos.md"
LABEL links="{\
  \"website\": \"https://github.com/${REPOSITORY}\",\
  \"support\": \"https://github.com/${REPOSITORY}/issues\",\
  \"documentation\": \"https://github.com/${REPOSITORY}/blob/main/docs/blueos.md\"\
}"
LABEL requirements="core >= 1.1"
