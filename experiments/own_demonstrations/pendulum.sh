#!/usr/bin/env bash
# Pendulum-v1 (Gymnasium's, not one of the paper's tasks): the two-way swing-up expert's
# demonstrations as a Minari dataset, cloned with the cgp-flows commands and evaluated against
# the expert. Usage: experiments/own_demonstrations/pendulum.sh OUT [short|long|state]
#   short: CGP-Flow 4 EM rounds x 50 M-steps, exact GP 200 steps
#   long:  CGP-Flow 8 x 100, SparseOMGP (M = 2) 6 x 200
#   state: CGP-Flow 4 x 50 with a state gate (mixing state, gate_fit_iterations 50)
set -euo pipefail
OUT=${1:-results/own_demonstrations/pendulum}
SCHEDULE=${2:-short}
EPISODES=${EPISODES:-30}
mkdir -p "$OUT"
DATA="$OUT/minari/cgp/pendulum-two-way-v0"
[ -d "$DATA" ] || python -m cgp_gpytorch_tasks.cli demonstrations pendulum --out "$OUT/minari" --episodes 10 --seed 0
FLOW=(--model CGPFlow --num-modes 2 --num-inducing 30 --hidden-dims 16 16 --option rtol=1e-3
      --option atol=1e-3 --lr 1e-2 --validation 0.2 --quiet)
if [ "$SCHEDULE" = short ]; then
  python -m cgp_gpytorch_tasks.cli train --dataset "$DATA" "${FLOW[@]}" --rounds 4 --m-steps 50 --out "$OUT/cgpflow"
  python -m cgp_gpytorch_tasks.cli train --dataset "$DATA" --model ExactGPPolicy --steps 200 --validation 0.2 \
      --out "$OUT/gp" --quiet
  RUNS=(cgpflow gp)
elif [ "$SCHEDULE" = state ]; then
  python -m cgp_gpytorch_tasks.cli train --dataset "$DATA" "${FLOW[@]}" --rounds 4 --m-steps 50 --mixing state \
      --option gate_fit_iterations=50 --out "$OUT/cgpflow_state"
  RUNS=(cgpflow_state)
else
  python -m cgp_gpytorch_tasks.cli train --dataset "$DATA" "${FLOW[@]}" --rounds 8 --m-steps 100 --out "$OUT/cgpflow_long"
  python -m cgp_gpytorch_tasks.cli train --dataset "$DATA" --model SparseOMGP --num-modes 2 --num-inducing 30 \
      --rounds 6 --m-steps 200 --lr 1e-2 --validation 0.2 --out "$OUT/omgp_long" --quiet
  RUNS=(cgpflow_long omgp_long)
fi
for run in "${RUNS[@]}"; do
  python -m cgp_gpytorch_tasks.cli evaluate --policy "$OUT/$run" --episodes "$EPISODES" --seed 100 \
      --success-return -400 --no-sticky --out "$OUT/$run/evaluation_sample.json"
  python -m cgp_gpytorch_tasks.cli evaluate --policy "$OUT/$run" --episodes "$EPISODES" --seed 100 \
      --success-return -400 --sticky --out "$OUT/$run/evaluation_sticky.json"
  python -m cgp_gpytorch_tasks.cli evaluate --policy "$OUT/$run" --episodes "$EPISODES" --seed 100 \
      --success-return -400 --selection mode --no-sticky --out "$OUT/$run/evaluation_mode.json"
done
[ -f "$OUT/expert.json" ] || python - "$OUT" "$EPISODES" <<'PY'
import json, sys
from cgp_gpytorch_tasks.cloning import summarise
from cgp_gpytorch_tasks.pendulum import expert_returns
out, n = sys.argv[1], int(sys.argv[2])
r = expert_returns(n, seed=100)
report = summarise(r, [None] * n, success_return=-400)
report["returns"] = r.tolist()
json.dump(report, open(f"{out}/expert.json", "w"), indent=2)
print("expert:", report["mean_return"], report["return_interval"], report["success_rate"],
      report["success_interval"])
PY
