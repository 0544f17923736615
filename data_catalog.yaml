# neucov data catalog: every stage reads and writes through these names; no stage hard-codes a path.
#
# Interpolation: ${data_root} is $NEUCOV_DATA_ROOT, else the folder `data/` beside this file;
# ${tables_root} is $NEUCOV_TABLES_ROOT (a folder or an object-store URL such as s3://bucket/neucov,
# credentials from the usual AWS_* variables), else ${data_root}/tables;
# ${env:NAME} and ${env:NAME,default} read the environment. Credentials never live here: name the
# environment variable that holds them. Relative paths resolve against the folder of this file.
# Parameters live apart from the datasets, under `profiles:`.

datasets:
  sim:
    type: kitti_odometry
    path: ${data_root}/sim
    description: >-
      Sequences written by the built-in LiDAR simulator (`neucov simulate`), in the KITTI odometry
      layout with SemanticKITTI labels and OXTS-format IMU records; the embedded default data.
  kitti:
    type: kitti_odometry
    path: ${env:NEUCOV_KITTI_ROOT,/data/kitti/odometry/dataset}
    oxts_root: ${env:NEUCOV_KITTI_RAW_ROOT,}
    sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10"]
    description: >-
      Real KITTI odometry (velodyne/*.bin, poses/XX.txt, calib.txt, times.txt; SemanticKITTI
      labels/ when present). oxts_root points at KITTI raw (<date>/<date>_drive_NNNN_sync/oxts)
      for the IMU; sequence 03's raw drive is not public.
  covariances:
    type: delta_table
    path: ${tables_root}/covariances
    partitioning: [sequence]
    description: One row per reference scan, the Monte Carlo covariance Y and its statistics.
  trials:
    type: delta_table
    path: ${tables_root}/trials
    partitioning: [sequence]
    description: One row per ICP trial (initial perturbation, final error, fitness, iterations).
  failures:
    type: delta_table
    path: ${tables_root}/failures
    partitioning: [sequence]
    description: One row per scan that could not be processed (stage, error type, message).
  predictions:
    type: delta_table
    path: ${tables_root}/predictions
    partitioning: [sequence]
    description: One row per (model, scan), the predicted covariance.
  kf_results:
    type: delta_table
    path: ${tables_root}/kf_results
    partitioning: [sequence]
    description: One row per (sequence, strategy) of the Kalman filter evaluation (ADE, FDE, NEES).
  configs:
    type: delta_table
    path: ${tables_root}/configs
    description: One row per config hash, the configuration that produced it and who wrote it.
  checkpoints:
    type: folder
    path: ${data_root}/checkpoints
    description: Training checkpoints, one folder per run.
  reports:
    type: folder
    path: ${data_root}/reports
    description: Plots and summaries written by the pipeline.
  tracking:
    type: mlflow_tracking
    uri: ${env:MLFLOW_TRACKING_URI,sqlite:///${data_root}/mlflow.db}
    artifact_location: ${data_root}/mlartifacts
    description: MLflow tracking server or database (SQLite by default).
  covariance_model:
    type: mlflow_model
    # One registered model per variant: each name's versions share one input contract.
    names:
      scan: neucov-covariance-scan      # input: the scan's points
      hybrid: neucov-covariance-hybrid  # input: the points and the closed form at the ICP result
      regrid: neucov-covariance-regrid  # input: the points and the shifted grids' covariance there
    alias: champion
    # Registries whose models may run their own code when they load (an MLflow tracking URI,
    # whose models:/ and runs:/ URIs it covers, or an artifact URI prefix). Empty: neucov reads
    # every model from its model.json and weights.pt alone; --trust-model-code opts in per call.
    trusted_registries: []
    description: >-
      Registered covariance models, one per variant; on each, the alias `champion` marks the best
      validation KL and `champion-<first 8 of data hash>` the best on one dataset.
  prefect:
    type: prefect_settings
    api_url: ${env:PREFECT_API_URL,}
    work_pool: neucov-pool
    description: Prefect API (empty = a temporary local server per run) and the work pool.

# `neucov sql`: a query stops after timeout_s seconds; DuckDB may use memory_limit (a share of the
# machine's memory, or a size such as 4GiB) and spills what does not fit to temp_directory
# (created when it first spills). Each is also an option of the command.
sql:
  timeout_s: 300
  memory_limit: 25%
  temp_directory: ${data_root}/sql_spill

profiles:
  # Every value the paper gives (../shared/DESIGN.md).
  paper:
    seed: 0
    local_map: {n_prev: 20, n_next: 10, map_voxel_m: 1.0, scan_voxel_m: 0.1, edge_policy: skip}
    perturbation: {n_trials: 1000, sigma_m: [1.0, 1.0, 1.0], sigma_deg: [5.0, 5.0, 5.0]}
    icp: {engine: open3d, max_correspondence_m: 1.0, max_iterations: 30,
          relative_fitness: 1.0e-6, relative_rmse: 1.0e-6}
    split: {seed: 0, n_train: 10000, n_val: 2500, n_test: 5000}
    generation: {shard_size: 16, task_runner: processes, max_workers: 2}
    model: {backbone: cylinder3d, size: paper, covariance_from: decoder, scan_voxel_m: 0.1,
            n_points: 16384}
    train: {epochs: 30, batch_size: 8, lr: 1.0e-3, alpha: 0.1, beta: 0.9, huber_delta: 1.0,
            patience: 5, augment: true, max_translation_m: 2.0, max_yaw_deg: 180.0,
            pretrain_epochs: 10}
  # Small enough that the whole pipeline runs in about ten minutes on a 2-core machine. The
  # deployment regime: trials start from the filter's one-step prediction error (measured on
  # training sequence 00 by the pipeline's regime stage and printed beside these values), scans at
  # 10 Hz, a prior map built from noisy mapping poses (1 cm / 0.05 deg per scan), the 30 trials of
  # a scan spread over five realisations of that map (6 each). Drives are held out whole: 00-03
  # train, 04 validation, and six pre-registered test drives p00-p05 (the first six of the study's
  # twenty), fixed in this file before any run of them and never chosen after seeing a result.
  # The IMU runs at 100 Hz and every drive has its own route. The filter's noise (gyro
  # 0.03 rad/s, accel 0.3 m/s^2 per record) is the best mean ADE of the fixed strategy, which uses
  # no learned model, over the non-test drives 00-04 (`neucov tune-kalman --profile demo -s 00 -s
  # 01 -s 02 -s 03 -s 04`, 4 x 5 grid). At the sensor's own noise the filter is overconfident,
  # because ICP's errors against a prior map are correlated from scan to scan (lag-1 correlation
  # 0.5-0.8 on 04).
  demo:
    seed: 0
    sim: {sequences: ["00", "01", "02", "03", "04", "p00", "p01", "p02", "p03", "p04", "p05"],
          seed: 0, n_scans: 40,
          scan_rate_hz: 10.0, speed_mps: 10.0, n_azimuth: 1024, varied_routes: true}
    # Four shifted voxel grids at each ICP result (the hybrid's input and the regrid_icp
    # strategy, neucov.generation.regrid): on training drives 00-03 the mean of 4 grids' results
    # errs 1.45 cm^2 against 2.41 for one grid, of 8 grids 1.14 (scripts/voxel_grids.py;
    # docs/science.md); the study takes 8, the demo 4 for its time budget.
    local_map: {n_prev: 10, n_next: 5, map_voxel_m: 1.0, scan_voxel_m: 0.3, edge_policy: partial,
                pose_noise_m: 0.01, pose_noise_deg: 0.05, map_draws: 5, grid_shifts: 4}
    perturbation: {regime: deployment, n_trials: 30, sigma_m: [0.018, 0.013, 0.009],
                   sigma_deg: [0.03, 0.02, 0.03]}
    icp: {engine: fast, max_correspondence_m: 1.0, max_iterations: 30}
    # Whole sequences held out; the training split is a seeded subset of the four training
    # sequences' frames, the test sequences have every frame (the oracle needs each one).
    split: {mode: sequence, seed: 0, n_train: 160, n_val: 40, n_test: 1000,
            val_sequences: ["04"],
            test_sequences: ["p00", "p01", "p02", "p03", "p04", "p05"]}
    # Two shards at once, one kernel thread each: the five map builds of a scan are
    # single-threaded (sequences 05 and 06, 120 scans: 110 / 103 s against 136 / 128 s for one
    # shard on two kernel threads, rows bit-identical).
    generation: {shard_size: 20, task_runner: threads, max_workers: 2, icp_threads: 1}
    # The filter's "predicted" is the hybrid on the shifted grids (the scan and the grids'
    # covariance at the ICP result); the paper's scan-only Cylinder3D and the Hessian hybrid are
    # trained beside it for Table 2. Every model is fitted to its scans' errors on the filter's
    # own map (train.target filter_draw), the error the grids' covariance describes; a hybrid
    # starts at c C + w mean (hybrid_base mean_sum): the log-Euclidean blend, fitted on the
    # training drives, put 0.95 of its weight on the mean (predicted 5% better than fixed on the
    # test drives against the grids' covariance's 19%).
    model: {backbone: cylinder3d, size: small, covariance_from: bottleneck, scan_voxel_m: 0.5,
            n_points: 2048, closed_form_input: regrid, hybrid_base: mean_sum}
    # Uniform sampling and lr 1e-3: with the tempered law (draws ~ max|Y|^0.5) the loss is a
    # reweighted KL whose optimum is not the uniform one that validation and the hybrid's fitted
    # starting blend measure, and at lr 3e-3 Adam's steps soon undo that blend: on 4 small
    # simulated drives (70 training / 30 validation scans, 5 map draws) validation KL(Y || Y_hat)
    # rose 3.935 -> 3.950, 4.119, 4.167 with the tempered law at 3e-3, and fell to 3.867 (3
    # epochs), 3.822 (4) uniform at 1e-3.
    train: {epochs: 3, batch_size: 8, samples_per_epoch: 64, lr: 1.0e-3, patience: 4,
            max_translation_m: 2.0, max_yaw_deg: 180.0, pretrain_epochs: 4, sampling: uniform,
            early_stopping: median_kl, kl_direction: target_to_prediction,
            compare_closed_form_inputs: [none, hessian], target: filter_draw}
    # regrid_residual 0.25: the least NLL per scan of the filter's errors on training drives
    # 00-03 among 0.25-1 (scripts/voxel_grids.py).
    kalman: {strategies: [fixed, fixed_test_mean, untrained, predicted, predicted_uncalibrated,
                          regrid_icp, oracle_own_map, oracle_other_draws, hessian, hessian_icp,
                          censi_icp],
             regrid_residual: 0.25, gyro_noise_radps: 0.03,
             accel_noise_mps2: 0.3, cov_floor_m: 0.002, cov_floor_rad: 0.0002,
             floor_sensitivity: [0.25, 4.0]}
  # The same data in the paper's regime (1 m / 5 deg starts, wrong minima included): its Table 2
  # beside the deployment regime's (`neucov demo --profile demo-paper`).
  demo-paper:
    seed: 0
    sim: {sequences: ["00", "01", "02", "03", "04", "05", "06", "07"], seed: 0, n_scans: 60,
          scan_rate_hz: 10.0, speed_mps: 10.0, n_azimuth: 1024, varied_routes: true}
    local_map: {n_prev: 10, n_next: 5, map_voxel_m: 1.0, scan_voxel_m: 0.3, edge_policy: partial,
                pose_noise_m: 0.01, pose_noise_deg: 0.05}
    perturbation: {regime: paper, n_trials: 30, sigma_m: [1.0, 1.0, 1.0],
                   sigma_deg: [5.0, 5.0, 5.0]}
    icp: {engine: fast, max_correspondence_m: 1.0, max_iterations: 30}
    split: {mode: sequence, seed: 0, n_train: 160, n_val: 40, n_test: 1000,
            val_sequences: ["04"], test_sequences: ["05", "06", "07"]}
    generation: {shard_size: 20, task_runner: threads, max_workers: 1, icp_threads: 2}
    model: {backbone: cylinder3d, size: small, covariance_from: bottleneck, scan_voxel_m: 0.5,
            n_points: 2048}
    train: {epochs: 3, batch_size: 8, samples_per_epoch: 64, lr: 3.0e-3, patience: 4,
            max_translation_m: 2.0, max_yaw_deg: 180.0, pretrain_epochs: 4}
    kalman: {strategies: [fixed, fixed_test_mean, fixed_predicted, untrained, predicted,
                          oracle_own_map, hessian, hessian_icp],
             gyro_noise_radps: 0.01,
             accel_noise_mps2: 0.1, cov_floor_m: 0.002, cov_floor_rad: 0.0002,
             floor_sensitivity: [0.25, 4.0]}
  # The demo at study size (`neucov demo --profile study`): drives of 100 scans, each its own
  # route (00-07 train, 08 validation), twenty pre-registered test drives p00-p19, fixed in this
  # file before any run of them and never chosen after seeing a result; 50 deployment-regime
  # trials per scan, the hybrid and the scan-only Cylinder3D trained on 600 training scans. The
  # regime's sigmas are the demo's (measured on its training sequence 00); the filter's noise is
  # chosen on the non-test drives (below).
  study:
    seed: 0
    sim: {sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08",
                      "p00", "p01", "p02", "p03", "p04", "p05", "p06", "p07", "p08", "p09",
                      "p10", "p11", "p12", "p13", "p14", "p15", "p16", "p17", "p18", "p19"],
          seed: 0, n_scans: 100, scan_rate_hz: 10.0, speed_mps: 10.0, n_azimuth: 1024,
          varied_routes: true}
    # The 40 trials of a scan are spread over twenty realisations of its prior map (2 each; draw
    # 0 is the filter's map): with one map, 98% of a target is one draw b b^T of the scan's error
    # against that map, which no input shows. Twenty draws is where, on training drives 00 and
    # 01, the targets' noise reference fell below the learned model's KL and the honest ceiling
    # stopped improving (docs/science.md, "Targets against the number of map draws"). Map builds
    # are single-threaded, so two shards run at once, one kernel thread each.
    local_map: {n_prev: 10, n_next: 5, map_voxel_m: 1.0, scan_voxel_m: 0.3, edge_policy: partial,
                pose_noise_m: 0.01, pose_noise_deg: 0.05, map_draws: 20, grid_shifts: 8}
    perturbation: {regime: deployment, n_trials: 40, sigma_m: [0.018, 0.013, 0.009],
                   sigma_deg: [0.03, 0.02, 0.03]}
    icp: {engine: fast, max_correspondence_m: 1.0, max_iterations: 30}
    split: {mode: sequence, seed: 0, n_train: 600, n_val: 80, n_test: 1000,
            val_sequences: ["08"],
            test_sequences: ["p00", "p01", "p02", "p03", "p04", "p05", "p06", "p07", "p08", "p09",
                             "p10", "p11", "p12", "p13", "p14", "p15", "p16", "p17", "p18", "p19"]}
    generation: {shard_size: 25, task_runner: threads, max_workers: 2, icp_threads: 1}
    model: {backbone: cylinder3d, size: small, covariance_from: bottleneck, scan_voxel_m: 0.5,
            n_points: 2048, closed_form_input: regrid, hybrid_base: mean_sum}
    # Uniform sampling and lr 1e-3, as the demo's (the demo profile says why).
    train: {epochs: 12, batch_size: 8, samples_per_epoch: 200, lr: 1.0e-3, patience: 4,
            max_translation_m: 2.0, max_yaw_deg: 180.0, pretrain_epochs: 4, sampling: uniform,
            early_stopping: median_kl, kl_direction: target_to_prediction,
            compare_closed_form_inputs: [none, hessian], target: filter_draw}
    # The filter's IMU noise, chosen as the demo's is: the best mean ADE of the fixed strategy
    # (no learned model) over the nine non-test sequences 00-08 (`neucov tune-kalman --profile
    # study -s 00 ... -s 08`, 4 x 5 grid, five map draws: 1.338 cm, ICP only 1.508). Validation
    # sequence 08 alone had picked 0.1 / 1 (1.349 cm over 00-08).
    kalman: {strategies: [fixed, fixed_test_mean, untrained, predicted, predicted_uncalibrated,
                          regrid_icp, oracle_own_map, oracle_other_draws, hessian, hessian_icp,
                          censi_icp],
             regrid_residual: 0.25, gyro_noise_radps: 0.1,
             accel_noise_mps2: 0.3, cov_floor_m: 0.002, cov_floor_rad: 0.0002,
             floor_sensitivity: [0.25, 4.0]}
  # Tiny runs for the test suite.
  test:
    seed: 0
    sim: {seed: 0, n_scans: 30, n_azimuth: 512, n_beams: 32}
    local_map: {n_prev: 4, n_next: 2, map_voxel_m: 1.0, scan_voxel_m: 0.5, edge_policy: partial}
    perturbation: {n_trials: 8}
    icp: {engine: open3d, max_correspondence_m: 1.0, max_iterations: 20}
    split: {seed: 0, n_train: 12, n_val: 4, n_test: 6}
    generation: {shard_size: 6, task_runner: sequential, max_workers: 1, retries: 0}
    model: {backbone: cylinder3d, size: tiny, covariance_from: bottleneck, scan_voxel_m: 0.5,
            n_points: 512}
    train: {epochs: 3, batch_size: 4, lr: 3.0e-3, patience: 2, num_threads: 1, n_plot_scans: 1,
            pretrain_epochs: 2}
