"""The few lines `python eval.py` prints at the end of an offline eval (the full metrics stay in
OUT/report.json): what was evaluated, the chain and action checks against the main job's bounds,
action accuracy, the grounded tags, whether the policy reads its image, and the speed.

>>> print(summary_lines({"checkpoint": "runs/x", "step": 600, "dataset": "bridge_orig",
...     "per_episode": [{}, {}], "images": ["a.gif"], "metrics": {"frames": 70,
...     "chain_parse_failure_rate": 0.0, "chain_first_problems": {}, "action_invalid_rate": 0.0,
...     "action_constrained_rate": 0.05,
...     "action_token_accuracy": 0.61, "action_l1_normalized": 0.12, "action_l1_real": 0.012,
...     "tag_exact_match": {"TASK": 0.8, "PLAN": 0.3}, "box_mean_iou": 0.02, "box_recall@0.5": 0.0,
...     "gripper_px_error_current": 41.5, "tokens_per_step": 184.8, "steps_per_s": 3.2,
...     "image_reliance": {"image_reliance": {"action": 0.003}},
...     "vlm_image_reliance": {"rows": 64, "image_reliance": 0.002, "loss_increase": 0.011}}}, "OUT"))
offline eval of runs/x (step 600): 70 held-out frames of 2 bridge_orig episodes
  chain parse failures   0.000  (the main job's bound: < 0.1)
  invalid actions        0.000  (the main job's bound: < 0.05); constrained decoding finished the model's action in 0.050 of the frames
  action tokens          accuracy 0.610, L1 0.1200 normalised, 0.0120 in robot units
  tags, exact match      TASK 0.80  PLAN 0.30
  boxes, gripper         box mean IoU 0.020, recall@0.5 0.000; gripper point error 41.5 px
  image reliance         action +0.003 (teacher-forced accuracy, own image minus another episode's)
  grounding              vision-language answers +0.002, loss +0.011 nats/token with another row's image (64 rows)
  speed                  184.8 tokens/step, 3.20 steps/s
metrics: OUT/report.json; 1 images beside it
"""

from __future__ import annotations

import os

from ecot_jax.eval.bounds import INVALID_ACTION_BOUND, PARSE_FAILURE_BOUND


def _number(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def summary_lines(report: dict, out: str) -> str:
    """A short table of `report` (what `ecot_jax.eval.offline.run.evaluate` returns); `out` is its folder."""
    m = report["metrics"]
    lines = [f"offline eval of {report['checkpoint']} (step {report.get('step')}): {m['frames']} held-out frames "
             f"of {len(report.get('per_episode', []))} {report.get('dataset', '')} episodes"]
    if "chain_parse_failure_rate" in m:
        problems = m.get("chain_first_problems") or {}
        first = "; first problems: " + ", ".join(f"{k} ({v})" for k, v in list(problems.items())[:3]) if problems else ""
        lines.append(f"  chain parse failures   {_number(m['chain_parse_failure_rate'])}  "
                     f"(the main job's bound: < {PARSE_FAILURE_BOUND}){first}")
    constrained = m.get("action_constrained_rate")
    lines.append(f"  invalid actions        {_number(m.get('action_invalid_rate'))}  "
                 f"(the main job's bound: < {INVALID_ACTION_BOUND})"
                 + (f"; constrained decoding finished the model's action in {constrained:.3f} of the frames"
                    if constrained else ""))
    lines.append(f"  action tokens          accuracy {_number(m['action_token_accuracy'])}, "
                 f"L1 {_number(m['action_l1_normalized'], 4)} normalised, {_number(m['action_l1_real'], 4)} in robot units")
    if m.get("tag_exact_match"):
        lines.append("  tags, exact match      " + "  ".join(f"{tag} {_number(v, 2)}" for tag, v in m["tag_exact_match"].items()))
    if "box_mean_iou" in m:
        recall = next((v for k, v in m.items() if k.startswith("box_recall@")), None)
        lines.append(f"  boxes, gripper         box mean IoU {_number(m['box_mean_iou'])}, recall@0.5 {_number(recall)}; "
                     f"gripper point error {_number(m.get('gripper_px_error_current'), 1)} px")
    reliance = (m.get("image_reliance") or {}).get("image_reliance") or {}
    if reliance:
        lines.append("  image reliance         " + ", ".join(f"{kind} {value:+.3f}" for kind, value in reliance.items())
                     + " (teacher-forced accuracy, own image minus another episode's)")
    grounding = m.get("vlm_image_reliance") or {}
    if "image_reliance" in grounding:
        lines.append(f"  grounding              vision-language answers {grounding['image_reliance']:+.3f}, loss "
                     f"{grounding['loss_increase']:+.3f} nats/token with another row's image ({grounding['rows']} rows)")
    lines.append(f"  speed                  {_number(m.get('tokens_per_step'), 1)} tokens/step, "
                 f"{_number(m.get('steps_per_s'), 2)} steps/s")
    lines.append(f"metrics: {os.path.join(out, 'report.json')}; {len(report.get('images', []))} images beside it")
    return "\n".join(lines)
