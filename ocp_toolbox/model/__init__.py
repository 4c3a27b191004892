"""The modelling kernel: one optimal-control problem, written once in CasADi symbols.

:mod:`.problem` holds the :class:`~ocp_toolbox.model.problem.OCP` (definition, validation,
assembly), composed of parts that compile their functions and answer the structural questions
about what they hold: :mod:`.timing` (the time layout, the parameter table and the index maps),
:mod:`.dynamics` (the model, its reset and noise), :mod:`.costs` and :mod:`.constraints`;
:mod:`.structure` holds the forms of the answers and all of them at once (the features);
:mod:`.layout` states the horizon rule; :mod:`.discretization` turns the continuous model into
its discrete step; :mod:`.identity` gives a problem's CPU-independent fingerprint;
:mod:`.torch_bridge` evaluates its CasADi functions in torch. The kernel imports nothing from
the rest of the toolbox but its errors.
"""
