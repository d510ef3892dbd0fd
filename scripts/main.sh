#!/usr/bin/env bash
# The main job on the embedded default: the whole benchmark chain on one task at reduced size
# (demonstrations -> policy -> rollouts -> six detectors -> calibration -> server -> evaluation
# through ScoreEpisodes -> guarded rollouts through StopCheck -> report/). Installs what it needs
# on first use; rerunning skips finished stages. Extra arguments go to `policystop benchmark`
# (e.g. --preset paper --tasks all for the paper-sized run).
source "$(dirname "$0")/bootstrap.sh"
install_python_env
build_server
cd "$ROOT"
exec policystop benchmark --preset small --tasks feeding --workdir runs/benchmark --report report "$@"
