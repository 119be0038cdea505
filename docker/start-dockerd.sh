#!/usr/bin/env bash
# Start a Docker engine by hand (no systemd here) and wait until it answers.
#
#   docker/start-dockerd.sh            # engine under $VLNAV_DOCKER_ROOT (default /var/lib/vlnav-docker)
#   export DOCKER_HOST=unix://$VLNAV_DOCKER_ROOT/docker.sock
#
# Idempotent: if an engine already answers on that socket it is left alone. Installs docker.io from apt when
# dockerd is missing (needs root). Prints the DOCKER_HOST to use on its last line.
set -euo pipefail

root="${VLNAV_DOCKER_ROOT:-/var/lib/vlnav-docker}"
sock="$root/docker.sock"
export DOCKER_HOST="unix://$sock"
mkdir -p "$root"

if docker info >/dev/null 2>&1; then
    echo "DOCKER_HOST=$DOCKER_HOST"
    exit 0
fi

if ! command -v dockerd >/dev/null 2>&1; then
    echo "dockerd missing: installing docker.io from apt" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io >&2 \
        || { apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io >&2; }
fi
if ! command -v docker >/dev/null 2>&1; then
    echo "no docker client found (apt docker.io ships one)" >&2
    exit 1
fi

# setsid: the engine must outlive the shell (and a test's process group) that started it.
setsid dockerd --host "$DOCKER_HOST" --data-root "$root/data" --exec-root "$root/exec" \
    --pidfile "$root/dockerd.pid" >"$root/dockerd.log" 2>&1 < /dev/null &

for _ in $(seq 1 60); do
    if docker info >/dev/null 2>&1; then
        echo "DOCKER_HOST=$DOCKER_HOST"
        exit 0
    fi
    sleep 1
done
echo "dockerd did not answer within 60 s; last log lines:" >&2
tail -20 "$root/dockerd.log" >&2
exit 1
