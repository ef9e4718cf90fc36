"""Safety control: nominal controller, CLFs, the CLF-CBF QP (eq. 38) and the safety controller."""

from .backends import QPBackend, make_backend
from .clf import CLF, CLFS, CLFTerms, QuadraticCLF, closed_loop_matrix, lyapunov_clf, paper_clf
from .config import ControllerConfig
from .controller import ControllerCounters, SafetyController
from .fallback import FALLBACKS, FallbackPolicy
from .nominal import NOMINALS, NominalController, PDNominal
from .policy import PolicyOutcome, solve_with_policy
from .problem import QPProblem, assemble, with_slack
from .qp import DEFAULT_SOLVER_OPTIONS, CbfClfQP, QPResult, QPStatus, box_bounds, check_solver

__all__ = [
    "CLF",
    "CLFS",
    "CLFTerms",
    "CbfClfQP",
    "ControllerConfig",
    "ControllerCounters",
    "DEFAULT_SOLVER_OPTIONS",
    "FALLBACKS",
    "FallbackPolicy",
    "NOMINALS",
    "NominalController",
    "PDNominal",
    "PolicyOutcome",
    "QPBackend",
    "QPProblem",
    "QPResult",
    "QPStatus",
    "QuadraticCLF",
    "SafetyController",
    "assemble",
    "box_bounds",
    "check_solver",
    "closed_loop_matrix",
    "lyapunov_clf",
    "make_backend",
    "paper_clf",
    "solve_with_policy",
    "with_slack",
]
