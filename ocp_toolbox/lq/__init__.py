"""Linear-quadratic tools on any OCP: its linear-quadratic tables, the Riccati recursion, time-varying LQR.

:mod:`.tables` extracts (and caches on the OCP) the matrices of an affine problem with
quadratic costs, or of the expansion of any problem about an operating point; :mod:`.riccati`
runs the finite-horizon Riccati recursion across phase resets on them; :mod:`.tvlqr` runs it
about a trajectory (the iLQR backward pass). They read the problem only through the modelling
kernel.
"""
