"""The lab: the applications built on the toolbox (benchmark, sweeps on Dask, paper reproduction, command line).

Everything here runs backends and problems found by name through the registry; nothing in the
layers below imports it.
"""
