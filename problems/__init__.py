"""Problem factories, registered by name as ``ocp_toolbox.problems`` entry points (``ot.make_problem(name)``).

``lipm`` (the paper's walking problem; a package with its benchmark config, training scenarios and the
paper's reproduction), ``pendulum`` (a nonlinear swing-up), ``cartpole`` (stabilisation and swing-up)
and ``point_mass`` (a point mass against a wall).
"""

from . import lipm, pendulum

__all__ = ["lipm", "pendulum"]
