#!/bin/sh
# Container entry point: `vlnav "$@"`, with argument substitutions and two hand-over markers.
#
# Substitutions in the arguments:
#   {replica}   this container's 0-based replica index within its compose service (docker/replica.py), so
#               `--worker-index {replica}` gives each `--scale`d sim worker its own share of the episodes.
#               VLNAV_REPLICA, when set, is used instead of asking Docker's DNS.
#   {hostname}  the container's host name (unique per container).
#   {boot}      a token new at every start of the container, so a restarted sim worker publishes under a
#               new worker id (its batch numbers start again at 0 and must not collide with the old ones).
# Markers (files on a shared volume; how the stages of compose.yaml follow each other):
#   VLNAV_STOP_FILE  when this file appears, the service gets SIGTERM (finishes cleanly, exit 0).
#   VLNAV_DONE_FILE  touched after the command exits with status 0.
# A SIGTERM/SIGINT from outside (docker stop) still stops the service cleanly, but the container then exits
# with 143: its work was cut short, and docker/watchdog.py restarts it.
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
boot="$(head -c 4 /proc/sys/kernel/random/uuid)"
n=$#
while [ "$n" -gt 0 ]; do
    arg="$1"; shift; n=$((n - 1))
    case "$arg" in
        *"{replica}"*) arg="$(printf '%s' "$arg" | sed "s/{replica}/${VLNAV_REPLICA}/g")" ;;
    esac
    case "$arg" in
        *"{hostname}"*) arg="$(printf '%s' "$arg" | sed "s/{hostname}/${host}/g")" ;;
    esac
    case "$arg" in
        *"{boot}"*) arg="$(printf '%s' "$arg" | sed "s/{boot}/${boot}/g")" ;;
    esac
    set -- "$@" "$arg"
done

# A scaled sim worker whose index is not below --num-workers would fail anyway; say what to fix and exit 64
# (a configuration error: docker/watchdog.py does not restart it).
index=""; workers=""; prev=""
for arg in "$@"; do
    case "$prev" in
        --worker-index) index="$arg" ;;
        --num-workers) workers="$arg" ;;
    esac
    prev="$arg"
done
if [ -n "$index" ] && [ -n "$workers" ] && [ "$index" -ge "$workers" ] 2>/dev/null; then
    echo "entrypoint: this is replica $((index + 1)) but --num-workers is $workers: set VLNAV_SIMS (or VLNAV_EVAL_SIMS) to the --scale count" >&2
    exit 64
fi

stop_file="${VLNAV_STOP_FILE:-}"
done_file="${VLNAV_DONE_FILE:-}"
if [ -z "$stop_file" ] && [ -z "$done_file" ]; then
    exec vlnav "$@"
fi

vlnav "$@" &
child=$!
signalled=0
trap 'signalled=1; kill -TERM "$child" 2>/dev/null || true' TERM INT
while kill -0 "$child" 2>/dev/null; do
    if [ "$signalled" = 1 ]; then
        break
    fi
    if [ -n "$stop_file" ] && [ -e "$stop_file" ]; then
        echo "entrypoint: $stop_file appeared: stopping vlnav $1" >&2
        kill -TERM "$child" 2>/dev/null || true
        break
    fi
    sleep 1
done
# `wait` returns early when a trapped signal arrives; loop until the child is really gone.
rc=0
while :; do
    wait "$child" && rc=0 || rc=$?
    kill -0 "$child" 2>/dev/null || break
done
if [ "$rc" -eq 0 ] && [ "$signalled" = 1 ]; then
    rc=143
fi
if [ "$rc" -eq 0 ] && [ -n "$done_file" ]; then
    touch "$done_file"
fi
exit "$rc"
