"""Per-category architecture search (paper, "Architecture Optimization"; docs/search.md).

pymoo's mixed-variable GA with rank-and-crowding survival over the authors'
space alpha (:mod:`.space`), each candidate evaluated by meta-learning a
prior and reconstructing held-out test tasks (:mod:`.evaluation`) on a Dask
cluster through pymoo's Dask runner (:mod:`.problem`), checkpointed and
resumable (:mod:`.run`, :mod:`.cache`); the chosen architecture is the knee
of the Pareto set (:mod:`.knee`), plotted with OpenCV (:mod:`.plot`).

Importing this package compiles no kernel and imports neither Dask nor the
pymoo algorithms (they load when a search runs).
"""

from .cache import ResultsCache, candidate_key, fingerprint_of
from .evaluation import EVALUATION_PRESETS, EvaluationConfig, Evaluator, MetaLearningEvaluator, evaluate_candidate
from .knee import KNEE_METHODS, KneeResult, fit_hyperbola, knee_point, non_dominated, pareto_front
from .plot import plot_pareto
from .space import Candidate, SearchSpace, VARIABLES

__all__ = [
    "SearchSpace",
    "Candidate",
    "VARIABLES",
    "EvaluationConfig",
    "Evaluator",
    "MetaLearningEvaluator",
    "evaluate_candidate",
    "EVALUATION_PRESETS",
    "ResultsCache",
    "candidate_key",
    "fingerprint_of",
    "non_dominated",
    "pareto_front",
    "fit_hyperbola",
    "knee_point",
    "KneeResult",
    "KNEE_METHODS",
    "plot_pareto",
    "ArchitectureProblem",
    "CachedDaskRunner",
    "run_search",
    "start_local_cluster",
    "write_results",
]


def __getattr__(name):
    # problem.py and run.py import pymoo's problem and Dask runner: loaded on first use.
    if name in ("ArchitectureProblem", "CachedDaskRunner"):
        from . import problem

        return getattr(problem, name)
    if name in ("run_search", "start_local_cluster", "write_results"):
        from . import run

        return getattr(run, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
