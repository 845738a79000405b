#!/usr/bin/env bash
# The project's test command: formatting, lints, the binaries the end-to-end tests spawn,
# then every test of the workspace (unit, cross-check fixtures, real multi-process runs).
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 2; }
for c in rustfmt clippy; do
    if ! cargo "${c/rustfmt/fmt}" --version >/dev/null 2>&1; then
        rustup component add "$c"
    fi
done
# The paper's BPG source coder is built and tested (cargo feature `bpg`): x265 and libde265
# from Debian, libclang for the x265 bindings.
bpg_packages=(libx265-dev libde265-dev libclang-dev pkg-config)
missing=()
for p in "${bpg_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
        apt-get update -qq && apt-get install -y -qq "${missing[@]}"
    else
        echo "test.sh: the bpg feature needs ${missing[*]} (apt-get install ${missing[*]})" >&2
        exit 2
    fi
fi
features=(--features launch/bpg)
cargo fmt --all -- --check
cargo clippy --workspace --all-targets "${features[@]}" -- -D warnings
# The default build has no x265 (GPL): it must build and lint too (the whole workspace, so
# that every dependency keeps the features of the build above and is not checked again).
cargo clippy --workspace --all-targets -- -D warnings
# The zenoh tunnel between simulated hosts is a workspace of its own (tunnel/Cargo.toml
# says why); the cross-host tests (tests/tests/hosts.rs) run it.
cargo fmt --manifest-path tunnel/Cargo.toml -- --check
cargo clippy --release --manifest-path tunnel/Cargo.toml --target-dir "${CARGO_TARGET_DIR:-target}/tunnel" --all-targets -- -D warnings
cargo build --release --manifest-path tunnel/Cargo.toml --target-dir "${CARGO_TARGET_DIR:-target}/tunnel"
cargo test --release --manifest-path tunnel/Cargo.toml --target-dir "${CARGO_TARGET_DIR:-target}/tunnel"
# .ci/run sets this: the tunnel's intermediate files (1.2 GB) are not needed once its binary
# is built, and a CI machine's disk is small (the next build rebuilds them).
if [[ "${SBC_PRUNE_TUNNEL_BUILD:-0}" == 1 ]]; then
    rm -rf "${CARGO_TARGET_DIR:-target}/tunnel/release/deps" "${CARGO_TARGET_DIR:-target}/tunnel/release/build"
fi
cargo build --workspace --bins "${features[@]}"
# Tests that cannot run on this machine (no root, no network namespaces) say so here; under
# CI (CI=true) they fail instead (tests/src/lib.rs, skip_unless_ci). Tests run in their
# crate's directory, so the list's path is absolute.
target_dir="${CARGO_TARGET_DIR:-target}"
[[ "$target_dir" == /* ]] || target_dir="$PWD/$target_dir"
export SBC_SKIP_LOG="$target_dir/skipped-tests.txt"
rm -f "$SBC_SKIP_LOG"
report_skips() {
    if [[ -s "$SBC_SKIP_LOG" ]]; then
        echo "test.sh: $(wc -l <"$SBC_SKIP_LOG") tests skipped (they did not run):"
        sed 's/^/  /' "$SBC_SKIP_LOG"
    else
        echo "test.sh: no test skipped"
    fi
}
trap report_skips EXIT
cargo test --workspace "${features[@]}"
