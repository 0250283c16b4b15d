"""Torch-facing ops backed by Warp kernels (validation, launch, autograd).

Each op has a pure-torch twin of the same name and signature in
:mod:`prenom_warp.reference`.
"""
