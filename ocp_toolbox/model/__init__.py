"""The modelling kernel: one optimal-control problem, written once in CasADi symbols.

:mod:`.problem` holds the :class:`~ocp_toolbox.model.problem.OCP` (definition, validation,
compiled functions); :mod:`.structure` answers the structural questions backends ask of it;
:mod:`.layout` states the horizon rule; :mod:`.discretization` turns the continuous model into
its discrete step; :mod:`.identity` gives a problem's CPU-independent fingerprint;
:mod:`.torch_bridge` evaluates its CasADi functions in torch. The kernel imports nothing from
the rest of the toolbox but its errors.
"""
