#!/usr/bin/env bash
# Regenerate docs/RESULTS.md and docs/results/*.png from the shared recordings (two evaluations: the
# default speed model and the velocity model; about 30 min on 2 cores (29 min this release, both evaluations) with the fold models cached in
# eval-out/folds/, about 40 min without).
#
#   scripts/make_results.sh [DATA]      (DATA defaults to ../shared/data)
#
# The report (eval-out/report.json) and the fold models stay in the gitignored eval-out/: they are
# derived from CC BY-NC data. Only the figures and the Markdown page are meant to be committed.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-../shared/data}"
PY="${PYTHON:-.venv/bin/python}"
"$PY" -m deep_speed_ins.cli evaluate "$DATA" --cross-validate --json eval-out/report.json \
  --plots docs/results --plot-sequences advio-11,advio-20
# The same leave-sequences-out evaluation of the shipped velocity model (its own fold models): the
# section on the learned direction of motion.
"$PY" -m deep_speed_ins.cli evaluate "$DATA" --cross-validate \
  --model models/velocity_cnn_default.safetensors --json eval-out/report_velocity.json
"$PY" scripts/render_results.py eval-out/report.json --out docs/RESULTS.md --plots results \
  --velocity-report eval-out/report_velocity.json
echo "wrote docs/RESULTS.md"
