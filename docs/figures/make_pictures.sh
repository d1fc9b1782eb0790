#!/bin/bash
# The pictures docs/results-scripted.md shows beside its findings ("Watching the policies"): one
# evaluation episode per method on roundabout (the same episode, 0, for each), and the value
# map and the CVAE-against-VAE sub-goals of one HiGoC run on roundabout and on pointmaze-large.
#
#     bash docs/figures/make_pictures.sh [WORKDIR]      (default var/pictures; about 1.5 h on 2 cores)
#
# Every run is the standard preset at seed 0 on its task's default (scripted) data, fp32, with
# the learning curve off (policy.eval_every=0; it changes no weight). The VAE twins train their
# goal model only (policy.steps=1): the sub-goal picture reads nothing else of them.
set -euo pipefail
cd "$(dirname "$0")/../.."
W=${1:-var/pictures}
OUT=docs/figures
H=.venv/bin/higoc
export OMP_NUM_THREADS=1 SDL_VIDEODRIVER=dummy MUJOCO_GL=egl
mkdir -p "$W"

run() {  # name workdir config-json (the whole config: its evaluation key names the result's file)
  echo "$3" > "$W/$1.json"
  $H run "$W/$1.json" --workdir "$W/$2" --no-progress | tail -1
}
evaluation() {  # the evaluation file of a run (its config's evaluation key)
  .venv/bin/python -c "import json, sys; from higoc.config import ExperimentConfig as E; \
c = E.model_validate(json.load(open(sys.argv[1]))); print(f'{sys.argv[2]}/evaluation-{c.evaluation_key()}.json')" "$1" "$2"
}

for algo in bc cql iql; do
  run "rb-$algo" rb "{\"task\":\"roundabout\",\"preset\":\"standard\",\"algo\":\"$algo\",\"quality\":\"expert\",\"seed\":0,\"policy\":{\"eval_every\":0}}"
done
for algo in iris higoc; do
  run "rb-$algo" rb "{\"task\":\"roundabout\",\"preset\":\"standard\",\"algo\":\"$algo\",\"quality\":\"expert\",\"seed\":0,\"horizon\":3,\"goal_period\":4,\"policy\":{\"eval_every\":0}}"
done
run rb-higoc-vae rb '{"task":"roundabout","preset":"standard","algo":"higoc","quality":"expert","seed":0,"horizon":3,"goal_period":4,"goal_model":"vae","policy":{"eval_every":0,"steps":1},"evaluation":{"episodes":1}}'
run pl-higoc pl '{"task":"pointmaze-large","preset":"standard","algo":"higoc","quality":"expert","seed":0,"horizon":3,"goal_period":10,"policy":{"eval_every":0}}'
run pl-higoc-vae pl '{"task":"pointmaze-large","preset":"standard","algo":"higoc","quality":"expert","seed":0,"horizon":3,"goal_period":10,"goal_model":"vae","policy":{"eval_every":0,"steps":1},"evaluation":{"episodes":1}}'

for algo in bc cql iql iris higoc; do
  $H render "$(evaluation "$W/rb-$algo.json" "$W/rb")" --episode 0 --out "$OUT/roundabout-expert-$algo-episode0.gif"
done
$H plot value-map "$(evaluation "$W/rb-higoc.json" "$W/rb")" --out "$OUT/roundabout-expert-higoc-value-map.png"
$H plot subgoals "$(evaluation "$W/rb-higoc.json" "$W/rb")" --against "$(evaluation "$W/rb-higoc-vae.json" "$W/rb")" \
  --out "$OUT/roundabout-expert-subgoals-cvae-vae.png"
$H plot value-map "$(evaluation "$W/pl-higoc.json" "$W/pl")" --out "$OUT/pointmaze-large-expert-higoc-value-map.png"
$H plot subgoals "$(evaluation "$W/pl-higoc.json" "$W/pl")" --against "$(evaluation "$W/pl-higoc-vae.json" "$W/pl")" \
  --out "$OUT/pointmaze-large-expert-subgoals-cvae-vae.png"
