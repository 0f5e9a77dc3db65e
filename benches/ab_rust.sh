#!/usr/bin/env bash
# The Rust benches of two versions side by side: builds the criterion binaries of BASE (a commit) in
# a temporary worktree and those of the working tree, then runs them alternately, ROUNDS times, so
# that both see the same machine. Prints criterion's estimates per case and version.
#
#   benches/ab_rust.sh BASE [ROLLOUT_FILTER] [SIMULATE_FILTER] [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
base=$1
rollout_filter=${2:-'^(paper_size|wide_64)_1000_steps/(rollout_corrected|closed_loop_plant)/(1|10000)$'}
simulate_filter=${3:-pendulum}
rounds=${4:-2}
tree=$(mktemp -d)
trap 'git worktree remove --force "$tree" >/dev/null 2>&1 || true' EXIT
git worktree add -q --detach "$tree" "$base"
binaries() {  # the rollout and simulate bench executables of the crate in $1
    (cd "$1" && CARGO_TARGET_DIR="$1/target" cargo bench --bench rollout --bench simulate --no-run 2>&1) |
        sed -n 's/.*Executable benches\/\(rollout\|simulate\)\.rs (\(.*\))/\2/p' | sed "s|^|$1/|"
}
mapfile -t old < <(binaries "$tree")
mapfile -t new < <(binaries "$PWD")
for round in $(seq "$rounds"); do
    for side in old new; do
        [ "$side" = old ] && bins=("${old[@]}") || bins=("${new[@]}")
        echo "=== round $round $side"
        "${bins[0]}" --bench "$rollout_filter" --warm-up-time 1 --measurement-time 3 --noplot 2>&1 | { grep -E '^[a-z_0-9]+/|time:   \[[0-9]' || true; }
        "${bins[1]}" --bench "$simulate_filter" --warm-up-time 1 --measurement-time 3 --noplot 2>&1 | { grep -E '^[a-z_0-9/]+$|time:   \[[0-9]' || true; }
    done
done
