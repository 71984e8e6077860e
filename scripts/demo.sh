#!/usr/bin/env bash
# Set up, then run the demo: two sails and a ball on the bench, every process real. One sail
# holds θ = −35.3° and falls behind the ball, the other holds +35.3° and pulls ahead, each
# measuring θ with its own sun sensor on its own clock (a few seconds here), then its report.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/hil run scenarios/demo.toml "$@"
