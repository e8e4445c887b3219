"""After the fit: the run folder and everything made from it.

`run` (the run folder's layout and atomic writes) and `loadrun` (reloading a run's model) live here
beside the report (`fitrun`, `markdown`, `figures`, `evaluation`, `apply`) because a run folder *is*
the report of a fit: `evaluate`, `predict` and `export` read the same folder `fit` wrote, and nothing
upstream (datasets, models, training) depends on this package.
"""
