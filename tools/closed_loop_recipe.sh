#!/usr/bin/env bash
# Trains rows of configs/closed_loop_recipe.py side by side on one world, then evaluates each in the
# closed loop (docs/results.md, "ECoT against no reasoning in the closed loop").
#
#   bash tools/closed_loop_recipe.sh "ecot_recovery baseline_recovery" in_distribution both 50
#
# Arguments: the rows (ROW or ROW_recovery, all on the same world), the suites, the view(s) and the
# episodes per cell. Each row trains into runs/recipe_ROW (a rerun resumes it) and is evaluated into
# runs/recipe_ROW/closed_loop_SUITES_VIEW, then offline on 4 held-out episodes into runs/recipe_ROW/eval
# (chain parse failures, per-tag accuracy, image reliance); logs go to runs/recipe_ROW/*.log.
set -euo pipefail
cd "$(dirname "$0")/.."
rows=(${1:?rows, e.g. "ecot_recovery baseline_recovery"})
suites=${2:-in_distribution}
view=${3:-both}
episodes=${4:-50}

# The world and the generated init first, once, so the rows do not race to make them.
python - "${rows[0]}" <<'PY'
import importlib.util, sys
from ecot_jax import synthetic
from ecot_jax.training.generated_init import resolve_init_checkpoint
spec = importlib.util.spec_from_file_location("recipe", "configs/closed_loop_recipe.py")
recipe = importlib.util.module_from_spec(spec); spec.loader.exec_module(recipe)
config = recipe.get_config(sys.argv[1])
synthetic.ensure_for_config(config.data)
resolve_init_checkpoint(config)
PY

pids=()
for row in "${rows[@]}"; do
  mkdir -p "runs/recipe_$row"
  python train.py --config="configs/closed_loop_recipe.py:$row" --workdir="runs/recipe_$row" \
    > "runs/recipe_$row/train.log" 2>&1 &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done

for row in "${rows[@]}"; do
  out="runs/recipe_$row/closed_loop_${suites//,/_}_$view"
  python eval.py --closed_loop --checkpoint="runs/recipe_$row" --suites="$suites" --view="$view" \
    --episodes="$episodes" --batch="$episodes" --gif_episodes=2 --out="$out" > "$out.log" 2>&1
  echo "$row: $out/"
done
world=$(python -c "import importlib.util as u, sys; s = u.spec_from_file_location('r', 'configs/closed_loop_recipe.py'); \
m = u.module_from_spec(s); s.loader.exec_module(m); print(m.get_config(sys.argv[1]).data.root)" "${rows[0]}")
for row in "${rows[@]}"; do
  python eval.py --checkpoint="runs/recipe_$row" --data_root="$world" --episodes=4 --gif_episodes=2 \
    --out="runs/recipe_$row/eval" > "runs/recipe_$row/eval.log" 2>&1
  echo "$row: runs/recipe_$row/eval/"
done
