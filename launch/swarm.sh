#!/usr/bin/env bash
# Build (release) and run the swarm: one world, one leader and N followers as separate
# processes over iceoryx2 shared memory. One follower is SIGKILLed mid-run (see
# config/default.toml, [launch]); the others re-form the pattern for N-1.
#
#   launch/swarm.sh [N] [extra `swarm run` options, e.g. --seed 3 --no-kill]
#   launch/swarm.sh 8 --hosts 3     # over three simulated hosts with zenoh tunnels (root)
#   launch/swarm.sh 8 --live        # watch it in Foxglove: Open connection, ws://localhost:8765
#
# Leaves runs/<date>-<time>-n<N>/ (UTC, as every `swarm run` names its directory): logs/<process>.log, trajectory.png, trajectory.csv,
# trajectory.bin (the world's record), run.mcap (the recorder's, written while the run
# flies: all of it for Foxglove, docs/recording.md) and summary.json. Exit 0 when every
# formation was reached and nobody died unexpectedly (the other codes: `swarm run --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-8}"
shift || true
if ! [[ "$n" =~ ^[0-9]+$ ]]; then
    echo "usage: launch/swarm.sh [N] [swarm run options]   (N: number of followers, got '$n')" >&2
    exit 2
fi
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 2; }
cargo build --release --workspace --bins --quiet
for a in "$@"; do
    if [[ $a == --hosts || $a == --hosts=* ]]; then
        # Across simulated hosts: the tunnel, a workspace of its own (tunnel/Cargo.toml).
        cargo build --release --quiet --manifest-path tunnel/Cargo.toml --target-dir "${CARGO_TARGET_DIR:-target}/tunnel"
    fi
done
exec target/release/swarm run --followers "$n" "$@"
