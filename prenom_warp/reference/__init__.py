"""Pure-torch twins of every op in :mod:`prenom_warp.ops`: same names, same
signatures, autograd by torch. They are the test oracle and the benchmark
baseline, and they run wherever torch runs.
"""
