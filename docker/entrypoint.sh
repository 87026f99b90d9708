#!/bin/sh
# The image's entry point. Started as root (the default), it hands the data directory to the service
# user and drops to that user for the command: a volume made by an older image, which ran as root,
# holds root's files (the API token, the database) that the service user could not read. Started as
# another user (docker run --user ...), it runs the command as that user, as it is.
set -eu
run_as="${RDMP_RUN_AS:-rdmp}"
data="${RDMP_DATA_DIR:-/data}"
if [ "$(id -u)" = "0" ]; then
    mkdir -p "$data"
    # only what another user owns: a large data directory is not rewritten at every start
    find "$data" ! -user "$run_as" -exec chown "$run_as:" {} +  # "user:": and the user's own group
    exec setpriv --reuid="$run_as" --regid="$(id -g "$run_as")" --init-groups "$@"
fi
exec "$@"
