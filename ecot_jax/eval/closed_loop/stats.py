"""Numbers of a closed-loop evaluation: Wilson score intervals, per-suite summaries, the table.

>>> [round(x, 4) for x in wilson_interval(5, 10)]
[0.2366, 0.7634]
>>> wilson_interval(0, 0)
(0.0, 1.0)
"""

from __future__ import annotations

import collections
import math
from typing import Iterable, Mapping, Sequence

import numpy as np

Z_95 = 1.959963984540054  # the standard normal's 97.5% quantile


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default); (0, 1) without trials."""
    if trials < 0 or not 0 <= successes <= max(trials, 0):
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials, got {successes} of {trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(records: Sequence[Mapping]) -> dict:
    """Summary of episode records (`success`, `reason`, `steps`, `tokens`, `invalid_actions`,
    `policy_s` each; `chain_steps`, `chain_parse_failures` where known) of one suite and view.

    >>> row = dict(success=False, reason="timeout", steps=10, tokens=400, invalid_actions=1, policy_s=2.0)
    >>> s = summarize([dict(row, chain_steps=10, chain_parse_failures=2), dict(row, success=True)])
    >>> s["successes"], s["invalid_action_rate"], s["chain_parse_failure_rate"], s["policy_steps_per_s"]
    (1, 0.1, 0.2, 5.0)
    >>> summarize([row])["chain_parse_failure_rate"] is None  # the policy did not say
    True
    """
    n = len(records)
    successes = sum(bool(r["success"]) for r in records)
    steps = sum(int(r["steps"]) for r in records)
    policy_s = sum(float(r["policy_s"]) for r in records)
    reasons = collections.Counter(str(r["reason"]) for r in records if not r["success"])
    low, high = wilson_interval(successes, n)
    return {
        "episodes": n, "successes": successes, "success_rate": successes / n if n else 0.0,
        "wilson_95": [low, high], "mean_steps": steps / n if n else 0.0,
        "failure_reasons": dict(sorted(reasons.items())),
        "invalid_action_rate": sum(int(r["invalid_actions"]) for r in records) / steps if steps else 0.0,
        # Steps whose action constrained decoding completed (the model's own answer went elsewhere).
        "constrained_step_rate": sum(int(r.get("constrained_steps", 0)) for r in records) / steps if steps else 0.0,
        "tokens_per_step": sum(int(r["tokens"]) for r in records) / steps if steps else 0.0,
        # Over the steps whose policy said (None: no reasoning, or a policy that does not say).
        "chain_parse_failure_rate": _ratio(sum(int(r.get("chain_parse_failures", 0)) for r in records),
                                           sum(int(r.get("chain_steps", 0)) for r in records)),
        "policy_steps_per_s": steps / policy_s if policy_s > 0 else None,
        # Progress in episodes that fail (None where the env reports no distances).
        "grasp_rate": sum(bool(r.get("grasped_target", False)) for r in records) / n if n else 0.0,
        "median_min_target_distance_m": _median(r.get("min_target_distance") for r in records),
    }


def _ratio(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def _median(values) -> float | None:
    known = [float(v) for v in values if v is not None]
    return None if not known else float(np.median(known))


def summaries(records: Iterable[Mapping]) -> dict[str, dict[str, dict]]:
    """`{suite: {view: summary}}` in the order the suites and views first appear."""
    groups: dict[str, dict[str, list]] = {}
    for record in records:
        groups.setdefault(record["suite"], {}).setdefault(record["view"], []).append(record)
    return {suite: {view: summarize(rows) for view, rows in views.items()} for suite, views in groups.items()}


def _failures(reasons: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in reasons.items()) or "-"


def format_table(results: Mapping[str, Mapping[str, Mapping]], compare: Mapping | None = None,
                 names: tuple[str, str] = ("policy", "compare")) -> str:
    """A plain-text table, one row per suite and view (with `compare`: both policies' success)."""
    header = ["suite", "view", "success", "95% CI", "episodes", "steps", "tok/step", "pol steps/s", "failures"]
    if compare is not None:
        header[2:4] = [f"{names[0]}", "95% CI", f"{names[1]}", "95% CI"]
    rows = [header]
    for suite, views in results.items():
        for view, s in views.items():
            cells = [suite, view, f"{s['success_rate']:.2f}", "[{:.2f}, {:.2f}]".format(*s["wilson_95"])]
            if compare is not None:
                other = compare.get(suite, {}).get(view)
                cells += ([f"{other['success_rate']:.2f}", "[{:.2f}, {:.2f}]".format(*other["wilson_95"])]
                          if other else ["-", "-"])
            speed = s["policy_steps_per_s"]
            cells += [str(s["episodes"]), f"{s['mean_steps']:.1f}", f"{s['tokens_per_step']:.1f}",
                      "-" if speed is None else f"{speed:.2f}", _failures(s["failure_reasons"])]
            rows.append(cells)
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
