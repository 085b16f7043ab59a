"""Scripted policies. ``CollisionConeExpert`` is the paper's controller (spec.md section 5)."""

from .expert import CollisionConeExpert, ExpertConfig

__all__ = ["CollisionConeExpert", "ExpertConfig"]
