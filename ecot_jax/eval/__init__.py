"""Evaluation. Offline: held-out episodes (`episodes`), metrics (`metrics`), pictures
(`visualize`) and the `eval.py` run (`run.evaluate`). Closed loop: the runner (`closed_loop`),
its numbers (`closed_loop_stats`), frames and GIFs (`closed_loop_frames`), the HTML page
(`closed_loop_report`) and `eval.py --closed_loop` (`closed_loop_cli`)."""
