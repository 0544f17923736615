# neucov stack: postgres, the Prefect server and a worker, the MLflow server and a Dask cluster.
#   cp docker/env.example docker/.env    # set the passwords
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d
# Every published port binds to ${BIND_ADDRESS} (127.0.0.1 by default).
name: neucov

# No env_file on the neucov services: each container gets only the variables named in its own
# `environment` (the .env file feeds compose's interpolation, --env-file, not the containers).
x-neucov: &neucov
  image: neucov:cpu
  build: {context: .., dockerfile: docker/Dockerfile.cpu}
  environment:
    PREFECT_API_URL: http://prefect-server:4200/api
    MLFLOW_TRACKING_URI: http://mlflow:5000
    NEUCOV_DATA_ROOT: /data
  volumes: ["${NEUCOV_DATA:-./data}:/data"]

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: ${POSTGRES_USER}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD}
      POSTGRES_DB: ${POSTGRES_DB:-prefect}
      MLFLOW_DB: ${MLFLOW_DB:-mlflow}
    volumes: ["pgdata:/var/lib/postgresql/data", "./initdb:/docker-entrypoint-initdb.d:ro"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ${POSTGRES_USER}"]
      interval: 5s
      retries: 20

  prefect-server:
    image: prefecthq/prefect:3-python3.11
    command: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: >-
        postgresql+asyncpg://${POSTGRES_USER}:${POSTGRES_PASSWORD}@postgres:5432/${POSTGRES_DB:-prefect}
      PREFECT_UI_API_URL: http://${BIND_ADDRESS:-127.0.0.1}:4200/api
    ports: ["${BIND_ADDRESS:-127.0.0.1}:4200:4200"]
    depends_on: {postgres: {condition: service_healthy}}

  prefect-worker:
    <<: *neucov
    entrypoint: ["prefect", "worker", "start", "--pool", "neucov-pool", "--type", "process"]
    command: []
    depends_on: [prefect-server]

  mlflow:
    <<: *neucov
    entrypoint: ["mlflow", "server"]
    # The backend URI (it holds the Postgres password) comes from the environment, never the
    # command line (`ps` and `docker inspect ... Args` would show it).
    environment:
      MLFLOW_BACKEND_STORE_URI: >-
        postgresql://${POSTGRES_USER}:${POSTGRES_PASSWORD}@postgres:5432/${MLFLOW_DB:-mlflow}
      PREFECT_API_URL: http://prefect-server:4200/api
      MLFLOW_TRACKING_URI: http://mlflow:5000
      NEUCOV_DATA_ROOT: /data
    command:
      - --host=0.0.0.0
      - --port=5000
      - --artifacts-destination=/data/mlartifacts
      - --serve-artifacts
      - --allowed-hosts=mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    ports: ["${BIND_ADDRESS:-127.0.0.1}:5000:5000"]
    depends_on: {postgres: {condition: service_healthy}}

  dask-scheduler:
    <<: *neucov
    entrypoint: ["dask", "scheduler"]
    command: ["--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports: ["${BIND_ADDRESS:-127.0.0.1}:8786:8786", "${BIND_ADDRESS:-127.0.0.1}:8787:8787"]

  dask-worker:
    <<: *neucov
    entrypoint: ["dask", "worker", "tcp://dask-scheduler:8786"]
    command: ["--nthreads", "1", "--nworkers", "2"]
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      MLFLOW_TRACKING_URI: http://mlflow:5000
      NEUCOV_DATA_ROOT: /data
      OMP_NUM_THREADS: "1"
    deploy: {replicas: 2}
    depends_on: [dask-scheduler]

volumes:
  pgdata: {}
