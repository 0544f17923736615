"""neucov: neural error covariance estimation for precise LiDAR localization.

The library never imports Prefect; flows/ wires these functions into Prefect flows.
"""

__version__ = "0.1.0"
