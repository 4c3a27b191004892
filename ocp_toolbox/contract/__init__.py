"""The backend contract: what every solver backend offers, and how backends are found by name.

:mod:`.solver` (the :class:`~ocp_toolbox.contract.solver.Solver` base class and its
:class:`~ocp_toolbox.contract.solution.Solution`), :mod:`.controllers` (the feedback-policy
interface and the one receding-horizon controller), :mod:`.status` (one status table for every
backend), :mod:`.options` (typed, documented options), :mod:`.registry` and :mod:`.plugins`
(backends, problems and other plug-ins by name, through entry points).
"""
