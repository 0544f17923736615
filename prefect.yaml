# Deployments of neucov's flows for a Prefect work pool (process type).
#   prefect server start                                   # or the compose stack in docker/
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create neucov-pool --type process
#   prefect --no-prompt deploy --all && prefect worker start --pool neucov-pool
#
# The entrypoints are module paths (neucov.flows.*), imported from the installed package: a run
# needs no checkout and no working directory, so the same file works for `prefect deploy` from a
# checkout (neucov installed with `make setup`, editable) and for the compose worker (whose image
# installs neucov). Data and catalog come from the worker's environment: NEUCOV_DATA_ROOT (the
# compose stack sets /data), NEUCOV_CATALOG (default: the catalog shipped with the package).
# Every deployment runs one at a time: a run that comes while the previous one still holds the
# slot is cancelled (CANCEL_NEW), so a nightly cron on a job of many hours never stacks runs.
# Generation runs nightly at 02:00 UTC once deployed (its schedule is active). To pause it:
#   prefect deployment schedule ls generate_covariances/generate-covariances     # its ID
#   prefect deployment schedule pause generate_covariances/generate-covariances ID
# (`resume` with the same arguments turns it back on). Training
# runs when a run of that deployment wrote new covariance rows (the event
# neucov.generation.rows-written; a run that found everything done triggers nothing), and the
# Kalman evaluation when a run of the training deployment completes. See docs/scheduling.md.
name: neucov
prefect-version: 3.9.4

pull: []

deployments:
  - name: generate-covariances
    entrypoint: neucov.flows.generate:generate_covariances
    description: Monte Carlo ICP covariance dataset of the catalog's sequences.
    parameters: {spec: {dataset: sim, profile: demo}}
    tags: [neucov, generation]
    concurrency_limit: {limit: 1, collision_strategy: CANCEL_NEW}
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    work_pool: {name: neucov-pool}

  - name: train-covariance-model
    entrypoint: neucov.flows.train:train_covariance_model
    description: Train, log and register the covariance model when generation wrote new rows.
    parameters: {spec: {dataset: sim, profile: demo}}
    tags: [neucov, training]
    concurrency_limit: {limit: 1, collision_strategy: CANCEL_NEW}
    triggers:
      - type: event
        enabled: true
        expect: [neucov.generation.rows-written]
        match_related:
          - {prefect.resource.role: flow, prefect.resource.name: generate_covariances}
          - {prefect.resource.role: deployment, prefect.resource.name: generate-covariances}
    work_pool: {name: neucov-pool}

  - name: evaluate-kalman
    entrypoint: neucov.flows.evaluate:evaluate_kalman
    description: Kalman filter evaluation (Table 3) when a training run completes.
    parameters: {spec: {dataset: sim, profile: demo}}
    tags: [neucov, evaluation]
    concurrency_limit: {limit: 1, collision_strategy: CANCEL_NEW}
    triggers:
      - type: event
        enabled: true
        expect: [prefect.flow-run.Completed]
        match_related:
          - {prefect.resource.role: flow, prefect.resource.name: train_covariance_model}
          - {prefect.resource.role: deployment, prefect.resource.name: train-covariance-model}
    work_pool: {name: neucov-pool}
