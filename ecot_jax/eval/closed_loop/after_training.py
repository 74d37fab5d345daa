"""The short closed-loop check that ends a training run (`config.final_closed_loop`).

The README main job trains on the synthetic world; the tabletop simulator is that world, so the
final checkpoint can act in it right away. `train.py` calls `final_closed_loop` after a finished
(not pre-empted) run; it runs `final_closed_loop.episodes` episodes of each named suite from the
training view through the same code as `python eval.py --closed_loop` and prints the table, one
summary line, and what the run measured against the main job's bounds, with what to expect and
where the page and the GIFs are (`closing_lines`), e.g.::

    closed loop (step 600): in_distribution 0/10 succeeded = 0.00 [0.00, 0.28] (Wilson 95%), ...
"""

from __future__ import annotations

import os

import ml_collections


def final_closed_loop(config: ml_collections.ConfigDict, workdir: str) -> dict | None:
    """Run the configured episodes on the newest checkpoint in `workdir`; the report, or None when off."""
    settings_config = config.final_closed_loop
    episodes = int(settings_config.episodes)
    if episodes <= 0:
        return None
    import jax

    if jax.process_index() != 0:
        return None
    from ecot_jax.eval.closed_loop.evaluate import ClosedLoopSettings, run_closed_loop_eval

    out = os.path.join(workdir, "closed_loop")
    # The token budget defaults to the training row length (CheckpointMeta.default_max_new_tokens),
    # the dtype to float32 on CPU (ClosedLoopSettings).
    settings = ClosedLoopSettings(
        checkpoint=workdir, suites=str(settings_config.suites), episodes=episodes, view="train",
        batch=min(episodes, 16), out=out, gif_episodes=int(settings_config.gif_episodes),
        max_steps=int(settings_config.max_steps) or None, reasoning="every_step",
        replace_other_run=True)  # a resumed run's newer checkpoint replaces the older one's episodes
    print(f"closed loop: {episodes} episode(s) per suite ({settings.suites}) on the final checkpoint "
          f"in the tabletop simulator (python eval.py --closed_loop --checkpoint={workdir} ...)", flush=True)
    report = run_closed_loop_eval(settings)
    print(summary_line(report, os.path.join(out, "index.html")), flush=True)
    print(closing_lines(report, workdir), flush=True)
    return report


def closing_lines(report: dict, workdir: str) -> str:
    """What the final closed loop measured, against which bound, and what to expect.

    >>> print(closing_lines({"suites": {"in_distribution": {"train": {"episodes": 10, "successes": 0,
    ...     "wilson_95": [0.0, 0.278], "invalid_action_rate": 0.0, "chain_parse_failure_rate": 0.125,
    ...     "constrained_step_rate": 0.25}}}},
    ...     "runs/x"))
    what this run measured (the main job's bounds: docs/results.md, "The main job"):
      chain parse failures   0.125 of the closed-loop steps' chains (bound < 0.1): NOT met
      invalid actions        0.000 of the closed-loop steps (bound < 0.05): met (constrained decoding finished the model's action in 0.250 of the steps)
      closed-loop success    in_distribution 0/10 [0.00, 0.28]: expected at this size and step count; no policy trained on a CPU succeeds yet
    offline metrics on held-out frames (boxes, tags, action error): python eval.py --checkpoint=runs/x --out=runs/x/eval (about a minute)
    page: runs/x/closed_loop/index.html   GIFs with the chains: runs/x/closed_loop/gifs/
    """
    from ecot_jax.eval.closed_loop.runner import GIF_DIR
    from ecot_jax.eval.bounds import INVALID_ACTION_BOUND, PARSE_FAILURE_BOUND

    cells = [(suite if view == "train" else f"{suite}/{view}", s) for suite, views in report["suites"].items()
             for view, s in views.items()]
    worst_parse = _worst(s.get("chain_parse_failure_rate") for _, s in cells)
    worst = _worst(s.get("invalid_action_rate") for _, s in cells)
    successes = sum(int(s["successes"]) for _, s in cells)
    lines = ['what this run measured (the main job\'s bounds: docs/results.md, "The main job"):']
    if worst_parse is not None:
        verdict = "met" if worst_parse < PARSE_FAILURE_BOUND else "NOT met"
        lines.append(f"  chain parse failures   {worst_parse:.3f} of the closed-loop steps' chains "
                     f"(bound < {PARSE_FAILURE_BOUND}): {verdict}")
    if worst is not None:
        verdict = "met" if worst < INVALID_ACTION_BOUND else "NOT met"
        constrained = _worst(s.get("constrained_step_rate") for _, s in cells)
        completed = "" if not constrained else \
            f" (constrained decoding finished the model's action in {constrained:.3f} of the steps)"
        lines.append(f"  invalid actions        {worst:.3f} of the closed-loop steps (bound < {INVALID_ACTION_BOUND}): "
                     f"{verdict}{completed}")
    success = ", ".join(f"{name} {s['successes']}/{s['episodes']} " + "[{:.2f}, {:.2f}]".format(*s["wilson_95"])
                        for name, s in cells)
    expect = ("expected at this size and step count; no policy trained on a CPU succeeds yet" if successes == 0
              else "see docs/results.md for the measured runs")
    lines.append(f"  closed-loop success    {success}: {expect}")
    lines.append(f"offline metrics on held-out frames (boxes, tags, action error): python eval.py "
                 f"--checkpoint={workdir} --out={os.path.join(workdir, 'eval')} (about a minute)")
    out = os.path.join(workdir, "closed_loop")
    lines.append(f"page: {os.path.join(out, 'index.html')}   GIFs with the chains: {os.path.join(out, GIF_DIR)}/")
    return "\n".join(lines)


def _worst(rates) -> float | None:
    known = [float(r) for r in rates if r is not None]
    return max(known) if known else None


def summary_line(report: dict, page: str) -> str:
    """One line per suite: successes, rate, Wilson interval, invalid-action rate, and the page.

    >>> summary_line({"step": 200, "suites": {"in_distribution": {"train": {
    ...     "episodes": 10, "successes": 3, "success_rate": 0.3, "wilson_95": [0.108, 0.603],
    ...     "invalid_action_rate": 0.02}}}}, "OUT/index.html")
    'closed loop (step 200): in_distribution 3/10 succeeded = 0.30 [0.11, 0.60] (Wilson 95%), invalid actions 0.02; OUT/index.html'
    """
    parts = []
    for suite, views in report["suites"].items():
        for view, s in views.items():
            name = suite if view == "train" else f"{suite}/{view}"
            invalid = s.get("invalid_action_rate")
            parts.append(f"{name} {s['successes']}/{s['episodes']} succeeded = {s['success_rate']:.2f} "
                         "[{:.2f}, {:.2f}] (Wilson 95%)".format(*s["wilson_95"])
                         + ("" if invalid is None else f", invalid actions {invalid:.2f}"))
    return f"closed loop (step {report.get('step')}): " + "; ".join(parts) + f"; {page}"
