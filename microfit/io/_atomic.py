"""Old home of the atomic writer; kept only until every caller imports :mod:`microfit.io.atomic`.

To be removed this round (callers: ``io/fit_json.py``, ``plot.py``, ``fitting/posterior.py``,
``benchmarks/bench_posterior.py``).
"""

from .atomic import atomic_write as atomic_write

__all__ = ["atomic_write"]
