"""The harness every backend shares: one closed-loop simulator, one evaluator, the plots.

:func:`~ocp_toolbox.harness.simulation.simulate` drives any controller on the OCP's own model,
:func:`~ocp_toolbox.harness.evaluation.evaluate` computes the same metrics for every backend,
:func:`~ocp_toolbox.harness.viability.viability` says which starts any controller can keep within the constraints,
:mod:`.plotting` draws solutions and trajectories of any problem.
"""
