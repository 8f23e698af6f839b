#!/bin/sh
# The BlueOS extension's entry point (docs/blueos.md): on the first start, put the default
# config into the config volume, then run the service on it. Arguments go to companion run
# (e.g. -v). COMPANION_CONFIG names another config file.
set -eu
CONFIG=${COMPANION_CONFIG:-/app/config/bridge.toml}
if [ ! -e "$CONFIG" ]; then
  mkdir -p "$(dirname "$CONFIG")"
  cp /opt/companion-nav/bridge.default.toml "$CONFIG"
  echo "companion: no config at $CONFIG: wrote the default one; edit it for your sensors" >&2
fi
exec companion run --config "$CONFIG" "$@"
