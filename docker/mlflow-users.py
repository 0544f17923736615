"""The MLflow user the flow runs log as, made by the admin if it does not exist yet.

Run once by the compose service mlflow-users, as the admin (MLFLOW_TRACKING_USERNAME and
MLFLOW_TRACKING_PASSWORD); the worker's name and password come from MLFLOW_WORKER_USER and
MLFLOW_WORKER_PASSWORD (with-secrets.sh exports it from its file). The user is not an admin: it
reads what the server's default permission allows and manages what it creates (experiments,
runs, registered models), so the services that run flows never hold the admin password.
"""

import os
import sys

from mlflow.exceptions import RestException
from mlflow.server import get_app_client


def main() -> int:
    uri = os.environ["MLFLOW_TRACKING_URI"]
    name, password = os.environ["MLFLOW_WORKER_USER"], os.environ["MLFLOW_WORKER_PASSWORD"]
    client = get_app_client("basic-auth", tracking_uri=uri)
    try:
        user = client.get_user(name)
    except RestException as exc:
        if exc.error_code != "RESOURCE_DOES_NOT_EXIST":
            raise
        user = client.create_user(name, password)
        print(f"mlflow-users: made user {name}")
    else:
        client.update_user_password(name, password)  # the secret file is the truth
        print(f"mlflow-users: user {name} exists; password set from its file")
    if user.is_admin:
        client.update_user_admin(name, False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
