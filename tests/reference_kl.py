"""KL(N(0, P) || N(0, Q)) by torch.distributions: the reference the tests compare with (it shares
no code with neucov.learning.loss)."""

import numpy as np
import torch


def kl_reference(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(...) KL in nats of (..., d, d) positive definite covariances; leading dims broadcast."""
    P, Q = np.broadcast_arrays(np.asarray(P, dtype=np.float64), np.asarray(Q, dtype=np.float64))
    mvn = torch.distributions.MultivariateNormal
    zero = torch.zeros(P.shape[-1], dtype=torch.float64)
    return torch.distributions.kl_divergence(
        mvn(zero, torch.from_numpy(np.ascontiguousarray(P))),
        mvn(zero, torch.from_numpy(np.ascontiguousarray(Q))),
    ).numpy()
