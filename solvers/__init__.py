"""Solver backends, one module (or package) each; each registered by name (``ocp_toolbox.contract.registry``)."""
