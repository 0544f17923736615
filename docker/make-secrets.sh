#!/bin/sh
# make-secrets.sh [FOLDER]: a random value for each secret of the compose stack, one file per
# secret in FOLDER (default docker/secrets/, git-ignored). Existing files are kept: Postgres and
# MLflow keep the password they were first started with, so rotate it in the service first and
# then replace the file.
set -eu
dir="${1:-$(dirname "$0")/secrets}"
umask 077
mkdir -p "$dir"
chmod 700 "$dir"  # the folder keeps other users of this machine out
random() { "${PYTHON:-python3}" -c 'import secrets; print(secrets.token_urlsafe(32))'; }
for name in postgres_password prefect_db_password mlflow_db_password mlflow_admin_password \
        mlflow_worker_password mlflow_flask_secret_key prefect_api_auth_string; do
    [ -e "$dir/$name" ] && continue
    value=$(random)
    # Prefect's auth string is sent as HTTP basic credentials, user:password.
    [ "$name" = prefect_api_auth_string ] && value="prefect:$value"
    printf '%s\n' "$value" >"$dir/$name"
    # Readable by the containers' own users (postgres, uid 10001): compose bind-mounts the file
    # with the host's owner and mode.
    chmod 644 "$dir/$name"
done
echo "secrets in $dir"
