#!/usr/bin/env bash
# Regenerates the sample recordings in this folder on the simulated rig (seed 1 of
# sim30.toml). Run from anywhere: bash recordings/make_samples.sh
set -euo pipefail
cd "$(dirname "$0")"
rm -rf plays sweep_sim.mcap
cp ../configs/rig.toml rig_sim.toml
hsa calibrate --port sim --reference sim --config rig_sim.toml --out rig_sim.toml --force
# The sweep keeps its 2401 per-state summaries (what hsa fit reads) and the servo log, but
# no raw mocap frames (--log-frames none): with frames it would be ~8 MB even at 30 Hz.
hsa sweep --rig sim --sim-config sim30.toml --config rig_sim.toml --log-frames none \
    --out sweep_sim.mcap
hsa play composite --rig sim --sim-config sim30.toml --config rig_sim.toml \
    --speeds 5,15,30 --out plays
