"""Inference: which candidate Hamiltonian, and its parameters.

The engine (:mod:`tasai.inference.engine`) refits every candidate model after each batch and
returns posterior (AIC) weights; :mod:`~tasai.inference.fitting` holds the multi-start local fits,
:mod:`~tasai.inference.laplace` the Laplace covariance, :mod:`~tasai.inference.mcmc` the emcee
escalation and :mod:`~tasai.inference.weights` the model weights.
"""
from tasai.inference.engine import CandidateModel, build_candidates, FitResult, InferenceState, InferenceEngine

__all__ = ["CandidateModel", "build_candidates", "FitResult", "InferenceState", "InferenceEngine"]
