#!/bin/sh
# The image's entry point. Started as root (the default), it hands the data directory to the service
# user and drops to that user for the command: a volume made by an older image, which ran as root,
# holds root's files (the API token, the database) that the service user could not read. Started as
# another user (docker run --user 10001), it runs the command as that user, as it is.
set -eu
run_as="${RDMP_RUN_AS:-rdmp}"
data="${RDMP_DATA_DIR:-/data}"
if [ "$(id -u)" = "0" ]; then
    # only what another user owns (a large data directory is not rewritten at every start), links
    # themselves and not what they point to; a read-only or squashed mount is no reason not to start
    if ! { mkdir -p "$data" && find "$data" ! -user "$run_as" -exec chown -h "$run_as:" {} +; }; then
        echo "entrypoint: could not give everything in $data to $run_as; starting anyway" >&2
    fi
    group="$(id -g "$run_as")"
    if ! setpriv --reuid="$run_as" --regid="$group" --init-groups true 2>/dev/null; then
        echo "entrypoint: cannot switch to the user $run_as (the container lacks the setuid capability," \
             "e.g. --cap-drop ALL); run it as that user instead: docker run --user $(id -u "$run_as")" >&2
        exit 1
    fi
    HOME="$(getent passwd "$run_as" | cut -d: -f6)"
    export HOME
    exec setpriv --reuid="$run_as" --regid="$group" --init-groups "$@"
fi
exec "$@"
