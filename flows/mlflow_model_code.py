"""The model code MLflow logs and runs to rebuild the covariance model (models-from-code).

`log_covariance_model` logs this file as the model's `python_model` and the neucov package as
its code: loading the model imports neucov from the model's own folder and runs this file, so
nothing is unpickled. Loading a model still runs the code it ships, so load models only from
registries you trust (README, "Trust").
"""

from mlflow.models import set_model

from neucov.flows.mlflow_model import CovariancePyfunc

set_model(CovariancePyfunc())
