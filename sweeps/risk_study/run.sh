#!/bin/sh
# The risk study, in order (from the repository root; ~45 min on a shared 2-core CPU):
# two tuning runs, then the paper / mean-tuned / CVaR-tuned gains certified under two shifts,
# then the report and figures (sweeps/risk_study/report.md, *.png).
set -e
S=sweeps/risk_study
O=out/risk_study
vacjax tune $S/tune_mean.toml --out $O/mean --no-progress
vacjax tune $S/tune_cvar_constrained.toml --out $O/cvar_constrained --no-progress
vacjax tune $S/tune_cvar.toml --out $O/cvar --no-progress
for d in heavier_payload larger_model_error; do
  vacjax --cpu-devices 0 certify $S/certify_$d.toml --out $O/cert_${d}_paper --no-progress
  vacjax --cpu-devices 0 certify $S/certify_$d.toml --gains $O/mean/gains.toml \
      --out $O/cert_${d}_mean --no-progress
  for g in cvar_constrained cvar; do
    vacjax --cpu-devices 0 certify $S/certify_$d.toml --gains $O/$g/gains.toml \
        --out $O/cert_${d}_$g --no-progress
  done
done
python $S/make_report.py $O $S
