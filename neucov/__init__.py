"""neucov: neural error covariance estimation for precise LiDAR localization.

The library never imports Prefect, MLflow, typer or rich; flows/ (installed as neucov.flows) is
the edge that wires it into flows, tracking and the command line.
"""

__version__ = "0.1.0"
