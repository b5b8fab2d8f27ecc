#!/usr/bin/env bash
# Runs the library tests once per seed, for finding failures that only some random
# inputs show: seeds 1..N with N from OTDRIVE_SEEDS (default 20), the real-size frame
# and the 200-frame soak skipped (they take minutes, and their inputs are not drawn from
# the seed). Arguments are
# passed to the test binary (a name filter, `--skip NAME`). Lists the seeds that failed
# and keeps their logs; exits non-zero if any did.
#
#   OTDRIVE_SEEDS=50 tools/seeds.sh
#   OTDRIVE_SEEDS=200 tools/seeds.sh sinkhorn
set -euo pipefail
cd "$(dirname "$0")/.."
n="${OTDRIVE_SEEDS:-20}"
bin=$(cargo test --release --lib --no-run 2>&1 | sed -n 's/.*Executable unittests src\/lib.rs (\(.*\))/\1/p')
[[ -x "$bin" ]] || { echo "seeds.sh: could not build the library tests" >&2; exit 2; }
logs=$(mktemp -d "${TMPDIR:-/tmp}/otdrive-seeds.XXXXXX")
failed=()
for ((s = 1; s <= n; s++)); do
    if OTDRIVE_SEED=$s "$bin" --skip real_size --skip two_hundred_frames "$@" \
        > "$logs/seed-$s.log" 2>&1; then
        rm "$logs/seed-$s.log"
    else
        failed+=("$s")
        grep -E '^test .* FAILED$' "$logs/seed-$s.log" | sed "s/^/seed $s: /" || true
    fi
done
if ((${#failed[@]} == 0)); then
    echo "seeds 1..$n: all passed"
    rmdir "$logs"
else
    echo "seeds 1..$n: ${#failed[@]} failed (${failed[*]}); logs in $logs"
    exit 1
fi
