# Deployments of neucov's flows for a Prefect work pool (process type).
#   prefect server start                                   # or the compose stack in docker/
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create neucov-pool --type process
#   prefect deploy --all && prefect worker start --pool neucov-pool
name: neucov
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $NEUCOV_HOME }}"

deployments:
  - name: generate-covariances
    entrypoint: flows/generate.py:generate_covariances
    description: Monte Carlo ICP covariance dataset of the catalog's sequences.
    parameters: {dataset: sim, profile: demo}
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: false
    work_pool: {name: neucov-pool}
