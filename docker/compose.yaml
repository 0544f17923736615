# neucov stack: postgres, the Prefect server and a worker, the MLflow server and a Dask cluster.
#   sh docker/make-secrets.sh && sh docker/make-certs.sh    # once: secret files, Dask TLS certs
#   cp docker/env.example docker/.env                       # settings, no secrets
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d
# Every published port binds to ${BIND_ADDRESS} (127.0.0.1 by default).
#
# Secrets are files (docker/secrets/, docker/certs/, both git-ignored) that compose mounts
# read-only at /run/secrets/<name> in the services that list them. A program gets a secret as
# NAME_FILE=/run/secrets/<name>: postgres reads POSTGRES_PASSWORD_FILE itself, Dask reads its TLS
# files itself, and for MLflow and Prefect, which read only NAME, with-secrets.sh exports NAME
# from the file and execs the program. No secret is in this file, on a command line or in
# `docker inspect`.
#
# Every service runs as a non-root user with no Linux capabilities (cap_drop: [ALL]), cannot gain
# privileges (no-new-privileges), has a read-only root filesystem (its writable paths are tmpfs
# or the data volumes) and a memory limit (the *_MEMORY settings of .env). Postgres has one role
# per service: Prefect and MLflow each log in as their own role, which owns only its database;
# the superuser's password stays with postgres. The flow runs (prefect-worker, dask-worker) log
# to MLflow as a non-admin user that mlflow-users makes; only mlflow and mlflow-users hold the
# admin password. MLflow serves the artifacts itself (--serve-artifacts, artifact root
# mlflow-artifacts:/), so a client anywhere loads a model over HTTP. The Dask dashboard is off.
#
# Images are pinned by tag. To pin the digest as well (needs a registry), look it up and write
# image: name:tag@sha256:...
#   docker buildx imagetools inspect postgres:16.10-bookworm --format '{{json .Manifest.Digest}}'
#   docker compose -f docker/compose.yaml --env-file docker/.env config --resolve-image-digests
name: neucov

# No env_file on the services: each container gets only the variables named in its own
# `environment` (the .env file feeds compose's interpolation, --env-file, not the containers).
x-neucov: &neucov
  image: neucov:cpu
  build: {context: .., dockerfile: docker/Dockerfile.cpu}
  volumes: ["${NEUCOV_DATA:-./data}:/data", "./with-secrets.sh:/opt/with-secrets.sh:ro"]
  user: "10001:10001" # the image's neucov user, owner of /data only
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  read_only: true
  tmpfs: ["/tmp"]

# The same for the services of other images.
x-hardened: &hardened
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  read_only: true

# Dask's scheduler, workers and clients accept only TLS connections from holders of a
# certificate signed by the stack's CA (docker/make-certs.sh); a plain tcp:// peer is refused.
x-dask-tls: &dask-tls
  DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION: "True"
  DASK_DISTRIBUTED__COMM__TLS__CA_FILE: /run/secrets/dask_ca

# What a client of the Prefect API and of MLflow needs: the flow runs of the worker and the tasks
# on the Dask workers report to both.
# They log to MLflow as the non-admin user mlflow-users makes, never as the admin.
x-client-env: &client-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_API_AUTH_STRING_FILE: /run/secrets/prefect_api_auth_string
  PREFECT_HOME: /tmp/prefect
  MLFLOW_TRACKING_URI: http://mlflow:5000
  MLFLOW_TRACKING_USERNAME: ${MLFLOW_WORKER_USER:-neucov-worker}
  MLFLOW_TRACKING_PASSWORD_FILE: /run/secrets/mlflow_worker_password
  NEUCOV_DATA_ROOT: /data
  HOME: /tmp

services:
  postgres:
    <<: *hardened
    image: postgres:16.10-bookworm
    user: "999:999" # the image's postgres user: the entrypoint runs without root's chown step
    environment:
      POSTGRES_USER: ${POSTGRES_USER}
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
      POSTGRES_DB: postgres
      # docker/initdb: one role per service, owner of its own database(s) only.
      PREFECT_DB: ${PREFECT_DB:-prefect}
      PREFECT_DB_USER: ${PREFECT_DB_USER:-prefect}
      PREFECT_DB_PASSWORD_FILE: /run/secrets/prefect_db_password
      MLFLOW_DB: ${MLFLOW_DB:-mlflow}
      MLFLOW_DB_USER: ${MLFLOW_DB_USER:-mlflow}
      MLFLOW_DB_PASSWORD_FILE: /run/secrets/mlflow_db_password
    secrets: [postgres_password, prefect_db_password, mlflow_db_password]
    volumes: ["pgdata:/var/lib/postgresql/data", "./initdb:/docker-entrypoint-initdb.d:ro"]
    tmpfs: ["/tmp", "/var/run/postgresql:uid=999,gid=999"]
    mem_limit: ${POSTGRES_MEMORY:-1g}
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ${POSTGRES_USER}"]
      interval: 5s
      retries: 20

  prefect-server:
    <<: *hardened
    image: prefecthq/prefect:3.9.8-python3.11
    user: "10001:10001" # the image would run as root
    entrypoint: ["sh", "/opt/with-secrets.sh"]
    command: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    # The connection URL is assembled by Prefect from these parts, so the password stays a file.
    environment:
      PREFECT_SERVER_DATABASE_DRIVER: postgresql+asyncpg
      PREFECT_SERVER_DATABASE_HOST: postgres
      PREFECT_SERVER_DATABASE_PORT: "5432"
      PREFECT_SERVER_DATABASE_USER: ${PREFECT_DB_USER:-prefect}
      PREFECT_SERVER_DATABASE_NAME: ${PREFECT_DB:-prefect}
      PREFECT_SERVER_DATABASE_PASSWORD_FILE: /run/secrets/prefect_db_password
      # Every API request but the health check needs this string (HTTP basic credentials).
      PREFECT_SERVER_API_AUTH_STRING_FILE: /run/secrets/prefect_api_auth_string
      PREFECT_UI_API_URL: http://${BIND_ADDRESS:-127.0.0.1}:4200/api
      PREFECT_HOME: /tmp/prefect
      HOME: /tmp
    secrets: [prefect_db_password, prefect_api_auth_string]
    volumes: ["./with-secrets.sh:/opt/with-secrets.sh:ro"]
    tmpfs: ["/tmp"]
    mem_limit: ${PREFECT_SERVER_MEMORY:-1g}
    ports: ["${BIND_ADDRESS:-127.0.0.1}:4200:4200"]
    depends_on: {postgres: {condition: service_healthy}}

  prefect-worker:
    <<: *neucov
    entrypoint: ["sh", "/opt/with-secrets.sh", "prefect", "worker", "start"]
    command: ["--pool", "neucov-pool", "--type", "process"]
    # Flow runs reach the Dask cluster as clients: --set generation.dask_address=tls://dask-scheduler:8786
    environment:
      <<: [*client-env, *dask-tls]
      DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT: /run/secrets/dask_client_cert
      DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY: /run/secrets/dask_client_key
    secrets:
      [prefect_api_auth_string, mlflow_worker_password, dask_ca, dask_client_cert, dask_client_key]
    mem_limit: ${WORKER_MEMORY:-8g}
    depends_on:
      prefect-server: {condition: service_started}
      mlflow-users: {condition: service_completed_successfully}

  mlflow:
    <<: *neucov
    entrypoint: ["sh", "/opt/with-secrets.sh", "mlflow", "server"]
    command:
      - --app-name=basic-auth
      - --host=0.0.0.0
      - --port=5000
      - --serve-artifacts
      - --artifacts-destination=/data/mlartifacts
      - --default-artifact-root=mlflow-artifacts:/
      - --allowed-hosts=mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    # The backend URIs (here and in mlflow-auth.ini) name no user or password: libpq reads them
    # from PGUSER and PGPASSWORD.
    environment:
      MLFLOW_BACKEND_STORE_URI: postgresql://postgres:5432/${MLFLOW_DB:-mlflow}
      PGUSER: ${MLFLOW_DB_USER:-mlflow}
      PGPASSWORD_FILE: /run/secrets/mlflow_db_password
      MLFLOW_AUTH_CONFIG_PATH: /etc/mlflow/basic_auth.ini
      MLFLOW_AUTH_ADMIN_USERNAME: ${MLFLOW_ADMIN_USER:-admin}
      MLFLOW_AUTH_ADMIN_PASSWORD_FILE: /run/secrets/mlflow_admin_password
      # Signs the UI's session and CSRF cookies; static, so every server worker accepts them.
      MLFLOW_FLASK_SERVER_SECRET_KEY_FILE: /run/secrets/mlflow_flask_secret_key
      HOME: /tmp
    secrets: [mlflow_db_password, mlflow_admin_password, mlflow_flask_secret_key]
    volumes:
      - "${NEUCOV_DATA:-./data}:/data"
      - "./with-secrets.sh:/opt/with-secrets.sh:ro"
      - "./mlflow-auth.ini:/etc/mlflow/basic_auth.ini:ro"
    ports: ["${BIND_ADDRESS:-127.0.0.1}:5000:5000"]
    mem_limit: ${MLFLOW_MEMORY:-2g}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:5000/health')"]
      interval: 5s
      retries: 30
    depends_on: {postgres: {condition: service_healthy}}

  # One-shot: the MLflow user the flow runs log as (not an admin), made by the admin if absent.
  mlflow-users:
    <<: *neucov
    entrypoint: ["sh", "/opt/with-secrets.sh", "python", "/opt/mlflow-users.py"]
    environment:
      MLFLOW_TRACKING_URI: http://mlflow:5000
      MLFLOW_TRACKING_USERNAME: ${MLFLOW_ADMIN_USER:-admin}
      MLFLOW_TRACKING_PASSWORD_FILE: /run/secrets/mlflow_admin_password
      MLFLOW_WORKER_USER: ${MLFLOW_WORKER_USER:-neucov-worker}
      MLFLOW_WORKER_PASSWORD_FILE: /run/secrets/mlflow_worker_password
      HOME: /tmp
    secrets: [mlflow_admin_password, mlflow_worker_password]
    volumes: ["./with-secrets.sh:/opt/with-secrets.sh:ro", "./mlflow-users.py:/opt/mlflow-users.py:ro"]
    mem_limit: ${MLFLOW_USERS_MEMORY:-512m}
    restart: "no"
    depends_on: {mlflow: {condition: service_healthy}}

  dask-scheduler:
    <<: *neucov
    entrypoint: ["dask", "scheduler"]
    # No dashboard: it is plain HTTP without authentication. For a look, run a scheduler with
    # --dashboard-address 127.0.0.1:8787 inside the container and reach it through
    # `docker compose exec` or an SSH tunnel; never publish it.
    command: ["--host", "0.0.0.0", "--port", "8786", "--protocol", "tls", "--no-dashboard"]
    environment:
      <<: *dask-tls
      DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__CERT: /run/secrets/dask_scheduler_cert
      DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__KEY: /run/secrets/dask_scheduler_key
    secrets: [dask_ca, dask_scheduler_cert, dask_scheduler_key]
    ports: ["${BIND_ADDRESS:-127.0.0.1}:8786:8786"]
    mem_limit: ${DASK_SCHEDULER_MEMORY:-1g}

  dask-worker:
    <<: *neucov
    entrypoint: ["sh", "/opt/with-secrets.sh", "dask", "worker", "tls://dask-scheduler:8786"]
    # Dask's own limit per worker process stays under the container's (two processes).
    command: ["--nthreads", "1", "--nworkers", "2", "--memory-limit", "3GiB"]
    environment:
      <<: [*client-env, *dask-tls]
      DASK_DISTRIBUTED__COMM__TLS__WORKER__CERT: /run/secrets/dask_worker_cert
      DASK_DISTRIBUTED__COMM__TLS__WORKER__KEY: /run/secrets/dask_worker_key
      OMP_NUM_THREADS: "1"
    secrets:
      [prefect_api_auth_string, mlflow_worker_password, dask_ca, dask_worker_cert, dask_worker_key]
    deploy: {replicas: 2}
    mem_limit: ${DASK_WORKER_MEMORY:-8g}
    depends_on:
      dask-scheduler: {condition: service_started}
      mlflow-users: {condition: service_completed_successfully}

secrets:
  postgres_password: {file: ./secrets/postgres_password}
  prefect_db_password: {file: ./secrets/prefect_db_password}
  mlflow_db_password: {file: ./secrets/mlflow_db_password}
  mlflow_admin_password: {file: ./secrets/mlflow_admin_password}
  mlflow_worker_password: {file: ./secrets/mlflow_worker_password}
  mlflow_flask_secret_key: {file: ./secrets/mlflow_flask_secret_key}
  prefect_api_auth_string: {file: ./secrets/prefect_api_auth_string}
  dask_ca: {file: ./certs/ca.pem}
  dask_scheduler_cert: {file: ./certs/scheduler.pem}
  dask_scheduler_key: {file: ./certs/scheduler-key.pem}
  dask_worker_cert: {file: ./certs/worker.pem}
  dask_worker_key: {file: ./certs/worker-key.pem}
  dask_client_cert: {file: ./certs/client.pem}
  dask_client_key: {file: ./certs/client-key.pem}

volumes:
  pgdata: {}
