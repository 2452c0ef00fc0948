"""Named, weighted cost terms, one file each, found by name in ``COST_TERMS``."""
from .base import COST_TERMS, CostTerm, Evaluation, register_cost_term
from .chance import ChanceTerm
from .footprint import FootprintTerm
from .information import InformationTerm
from .safety import SafetyTerm
from .utility import UtilityTerm

__all__ = ["COST_TERMS", "CostTerm", "Evaluation", "register_cost_term",
           "ChanceTerm", "FootprintTerm", "InformationTerm", "SafetyTerm", "UtilityTerm"]
