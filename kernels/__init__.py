"""Warp kernels and ``@wp.func`` helpers of prenom_warp (no torch import here).

Installed as the subpackage ``prenom_warp.kernels``. Importing a module here
defines kernels but compiles nothing: Warp compiles a module on its first launch
and caches it (``WARP_CACHE_PATH``).
"""
