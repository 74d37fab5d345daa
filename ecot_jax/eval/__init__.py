"""Offline evaluation: held-out episodes (`episodes`), metrics (`metrics`), pictures (`visualize`)
and the `eval.py` run (`run.evaluate`)."""
