"""The powerbeam application: the only layer that imports across the libraries.

``protocol`` is the bottom layer; ``plant``, ``controller`` and ``recorder`` are libraries that import only
``protocol``; this package holds what joins them: the ``powerbeam`` command line (:mod:`powerbeam.cli`), the
process launcher, the in-process loop, the benchmarks, the soak, re-evaluation of recordings and the paper's
experiments. The layering is checked by import-linter (``lint-imports``, contracts in pyproject.toml).
"""
