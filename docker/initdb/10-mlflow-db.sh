#!/bin/bash
# Second database for MLflow's backend store, beside Prefect's.
set -e
psql -v ON_ERROR_STOP=1 -U "$POSTGRES_USER" -c "CREATE DATABASE ${MLFLOW_DB:-mlflow};"
