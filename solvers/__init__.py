"""Solver backends, one module (or package) each; every one registers under its name in ``ocp_toolbox.registry``."""
