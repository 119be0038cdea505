#!/bin/sh
# Container entry point: `vlnav "$@"`, after two substitutions in the arguments.
#
#   {replica}   this container's 0-based replica index within its compose service (docker/replica.py),
#               so `--worker-index {replica}` gives each `--scale`d sim worker its own share of episodes.
#   {hostname}  the container's host name (unique per container), for ids on the bus.
#
# VLNAV_REPLICA, when set, is taken as the index instead of asking Docker's DNS.
set -eu

case "$*" in
    *"{replica}"*)
        if [ -z "${VLNAV_REPLICA:-}" ]; then
            VLNAV_REPLICA="$(python3 /usr/local/bin/replica.py)" || {
                echo "entrypoint: set VLNAV_REPLICA or run under compose (see docs/deployment.md)" >&2
                exit 64
            }
        fi
        export VLNAV_REPLICA ;;
esac

host="$(hostname)"
n=$#
while [ "$n" -gt 0 ]; do
    arg="$1"; shift; n=$((n - 1))
    case "$arg" in
        *"{replica}"*) arg="$(printf '%s' "$arg" | sed "s/{replica}/${VLNAV_REPLICA}/g")" ;;
    esac
    case "$arg" in
        *"{hostname}"*) arg="$(printf '%s' "$arg" | sed "s/{hostname}/${host}/g")" ;;
    esac
    set -- "$@" "$arg"
done
exec vlnav "$@"
