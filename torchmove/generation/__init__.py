"""Batched natural-movement generation (Kwon & Park 2008, Sec. III-B): :func:`generate`.

Layout (each module one job; imports only go down this list):

* :mod:`.api` — :func:`generate` and :func:`solve` (a pluggable objective, for the baselines).
* :mod:`.requests` — validation of the inputs and grouping of the requests by robot (once per call).
* :mod:`.problem` — the constraints of one group as data (:class:`Problem`, :func:`build_problem`).
* :mod:`.projection` — exact Euclidean projections onto the weight box ∩ equality rows ∩ offset slab.
* :mod:`.objective` — the one naturalness objective: value, fused value and gradient, Gauss-Newton matrix.
* :mod:`.optim` — the optimisers: :mod:`~.optim.quasi_newton` (default) and :mod:`~.optim.adam`, their
  shared joint-limit penalty (:mod:`~.optim.penalty`), best-iterate state (:mod:`~.optim.best`) and the
  active-set / KKT linear algebra (:mod:`~.optim.kkt`).
* :mod:`.result` — :class:`GenerationResult` and the per-request checks that fill it.
"""
from __future__ import annotations

from .api import DEFAULT_METHOD, METHODS, generate, solve
from .objective import log_likelihood, log_likelihood_objective
from .optim.adam import optimise
from .optim.best import BestIterate, OptimiseOutput
from .optim.quasi_newton import optimise_qn
from .problem import Problem, boundary_tol, build_problem, feasibility_tol
from .result import GenerationResult

__all__ = ["generate", "GenerationResult", "solve", "Problem", "build_problem", "optimise", "optimise_qn",
           "log_likelihood_objective", "log_likelihood", "BestIterate", "OptimiseOutput", "METHODS",
           "DEFAULT_METHOD", "feasibility_tol", "boundary_tol"]
