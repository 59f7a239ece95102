"""matplotlib, optional: experiments.report's curves and the paper page's figures."""
from __future__ import annotations

import sys


def pyplot(path: str):
  """matplotlib.pyplot on the Agg backend, or None (and a note on stderr that `path` is not
  written) when matplotlib is not installed (the `plot` extra)."""
  try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
  except ImportError:
    print(f"note: {path} not written: matplotlib is not installed (pip install -e \".[plot]\")",
          file=sys.stderr)
    return None
  return plt
