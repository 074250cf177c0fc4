"""gpenv: exact Gaussian-process regression for localisation envelopes (thesis chapter 3).

Block-wise Matérn / squared-exponential kernels, the log marginal likelihood by Cholesky, a fast
L-BFGS hyperparameter fit with vmapped restarts, and batched prediction. Every public function
computes in float64 under a scoped ``jax.enable_x64`` and returns float64 NumPy values; the global
JAX default dtype (float32, relied on by ``dtrack``) is left untouched. See docs/gpenv.md.
"""

from gpenv.fit import ConvergenceWarning, fit
from gpenv.gp import (
    FitInfo,
    FittedGP,
    NotPositiveDefiniteError,
    Prediction,
    condition,
    log_marginal_likelihood,
    predict,
)
from gpenv.kernels import KERNELS, Blocks, GPParams, gram, kernel_pair

__all__ = [
    "Blocks",
    "ConvergenceWarning",
    "FitInfo",
    "FittedGP",
    "GPParams",
    "KERNELS",
    "NotPositiveDefiniteError",
    "Prediction",
    "condition",
    "fit",
    "gram",
    "kernel_pair",
    "log_marginal_likelihood",
    "predict",
]
