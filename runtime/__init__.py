"""rMuscle deploy-time core: model, caches, pack reader, retrieval, server.

Kept import-light (no torch at import): every CLI start imports `runtime.errors` and
`runtime.family`, which runs this file.
"""

__version__ = "0.1.0"
