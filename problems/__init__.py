"""Problem factories: the paper's LIPM walking problem and a nonlinear pendulum swing-up."""

from . import lipm, pendulum

__all__ = ["lipm", "pendulum"]
