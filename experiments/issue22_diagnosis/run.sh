#!/usr/bin/env bash
# The diagnosis runs of issue 22 (paper/BASELINES_YARDSTICK.md): PPO-Lag and
# TRPO-Lag on car following with the penalty held near 100 or near 0, under
# the settings before the fix ("old": raw observations, vf_lr 1e-3, which
# reproduce the code before 72017e3 number for number), the old settings with
# one change each, and the defaults since the fix ("new"). Resumable: a run
# with a progress.csv of the full length is skipped. Each run gets a
# run.json (command, commit, CPU, threads).
# Usage: experiments/issue22_diagnosis/run.sh [NLBAC_BINARY]
# (default target/release/nlbac; the commit recorded is that of the current
# directory's checkout, so run it from the checkout the binary was built from).
set -euo pipefail
B=${1:-target/release/nlbac}
here=$(cd "$(dirname "$0")" && pwd)
old='"obs_normalize": false, "vf_lr": 1e-3'
hi='"penalty": {"init": 100.0, "lr": 0.05}'
lo='"penalty": {"init": 1e-6, "lr": 0.05}'
# name algo seed episodes config
runs=(
  "ppo_s11_hi_old      ppo-lag  11 300 {$hi, \"core\": {$old}}"
  "ppo_s11_lo_old      ppo-lag  11 300 {$lo, \"core\": {$old}}"
  "ppo_s11_hi_old_mc   ppo-lag  11 300 {$hi, \"core\": {$old, \"lam\": 1.0, \"cost_lam\": 1.0}}"
  "ppo_s11_hi_old_vf   ppo-lag  11 300 {$hi, \"core\": {\"obs_normalize\": false}}"
  "ppo_s11_hi_norm     ppo-lag  11 300 {$hi, \"core\": {\"vf_lr\": 1e-3}}"
  "ppo_s11_hi_new      ppo-lag  11 300 {$hi}"
  "ppo_s11_lo_new      ppo-lag  11 300 {$lo}"
  "trpo_s11_hi_old     trpo-lag 11 300 {$hi, \"core\": {$old}}"
  "trpo_s11_lo_old     trpo-lag 11 300 {$lo, \"core\": {$old}}"
  "trpo_s11_hi_new     trpo-lag 11 300 {$hi}"
  "trpo_s11_lo_new     trpo-lag 11 300 {$lo}"
  "ppo_s1_hi_norm      ppo-lag  1  100 {$hi, \"core\": {\"vf_lr\": 1e-3}}"
  "ppo_s1_hi_new       ppo-lag  1  100 {$hi}"
  "ppo_s4_default_old  ppo-lag  4  100 {\"core\": {$old}}"
  "ppo_s4_default_new  ppo-lag  4  100 {}"
)
commit=$(git rev-parse --short HEAD)
if [ -n "$(git status --porcelain --untracked-files=no)" ]; then commit="$commit-dirty"; fi
cpu=$(grep -m1 "model name" /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')
for line in "${runs[@]}"; do
  read -r name algo seed episodes config <<< "$line"
  out=$here/runs/$name
  if [ -f "$out/progress.csv" ] && [ "$(($(wc -l < "$out/progress.csv") - 1))" -ge "$episodes" ]; then continue; fi
  mkdir -p "$here/configs"
  echo "$config" > "$here/configs/$name.json"
  cmd="nlbac train --algo $algo --seed $seed --episodes $episodes --out experiments/issue22_diagnosis/runs/$name --config experiments/issue22_diagnosis/configs/$name.json --quiet --force"
  "$B" train --algo "$algo" --seed "$seed" --episodes "$episodes" --out "$out" --config "$here/configs/$name.json" --quiet --force
  rm -f "$out/checkpoint.safetensors"
  printf '{\n  "command": "%s",\n  "launched_by": "experiments/issue22_diagnosis/run.sh",\n  "commit": "%s",\n  "cpu": "%s",\n  "threads": 1\n}\n' "$cmd" "$commit" "$cpu" > "$out/run.json"
done
