#!/bin/bash
# One Postgres role per service, each the owner of its own database(s) and of nothing else:
# Prefect's role owns Prefect's database; MLflow's owns MLflow's backend store and its basic-auth
# user store (mlflow_auth, named in docker/mlflow-auth.ini). Nobody else may connect to them
# (CONNECT is revoked from PUBLIC), so neither service can read the other's data, and the
# superuser's password stays with postgres. Run once, by the postgres image's entrypoint, on an
# empty data folder. psql reads the passwords from their files itself (\set NAME `cat FILE`):
# they are never on a command line or in a shell variable.
# --dbname postgres: psql would otherwise connect to a database named after the user.
set -eu
psql -v ON_ERROR_STOP=1 -U "$POSTGRES_USER" --dbname postgres \
    -v prefect_db="${PREFECT_DB:-prefect}" -v prefect_user="${PREFECT_DB_USER:-prefect}" \
    -v mlflow_db="${MLFLOW_DB:-mlflow}" -v mlflow_user="${MLFLOW_DB_USER:-mlflow}" <<'SQL'
\set prefect_pw `cat "$PREFECT_DB_PASSWORD_FILE"`
\set mlflow_pw `cat "$MLFLOW_DB_PASSWORD_FILE"`
CREATE ROLE :"prefect_user" LOGIN PASSWORD :'prefect_pw';
CREATE ROLE :"mlflow_user" LOGIN PASSWORD :'mlflow_pw';
CREATE DATABASE :"prefect_db" OWNER :"prefect_user";
CREATE DATABASE :"mlflow_db" OWNER :"mlflow_user";
CREATE DATABASE mlflow_auth OWNER :"mlflow_user";
REVOKE ALL ON DATABASE :"prefect_db" FROM PUBLIC;
REVOKE ALL ON DATABASE :"mlflow_db" FROM PUBLIC;
REVOKE ALL ON DATABASE mlflow_auth FROM PUBLIC;
REVOKE ALL ON DATABASE postgres FROM PUBLIC;
SQL
