#!/usr/bin/env bash
# The prepared check for a machine with an NVIDIA GPU and its Vulkan driver (issue 11):
# built here on a CPU machine, run there in one go in under 8 minutes, one table out.
#
#   tools/device-check.sh --prepare   # here: build, stage binaries in .device/, loader in .gl/
#   tools/device-check.sh             # there: unpack the loader, run every step, print the table
#   tools/device-check.sh --dry-run   # anywhere: print the plan and touch nothing
#
# On the device machine, carry `.gl` and `.device` with the tree (both are listed in
# .git/info/exclude by --prepare). Steps, each under its own time limit:
#   1. the adapter and its cooperative-matrix configurations (otdrive info);
#   2. the cooperative kernels' own tests against the CPU reference on that card
#      (the library's test binary built here, filtered to the GEMM and attention ops,
#      with OTDRIVE_COOP=on so that the plain path cannot pass in its place);
#   3. GEMM GFLOPS plain vs tiled vs cooperative at the network's largest shapes, and
#      attention at the backbone's shape (the kernel micro-benchmark);
#   4. otdrive-bench at real size (1280x720 frame with depth) on both paths;
#   5. where torch is importable: tools/reference in eager FP16 and torch.compile FP16.
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
stage=.device/bin
icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json

plan() {
    cat <<PLAN
device-check plan (repo $repo):
  0. unpack .gl/*.deb into / and ldconfig; VK_DRIVER_FILES=$icd where it exists
  1. $stage/otdrive info                                     (30 s)
  2. OTDRIVE_COOP=on $stage/otdrive-tests ops::matmul ops::conv2d ops::conv_transpose ops::attention gpu::coop   (120 s)
  3. $stage/kernels --iters 5 (GEMM cores side by side; attention)   (120 s)
  4. OTDRIVE_COOP=off and =auto: $stage/otdrive-bench --frames 20 --json   (2 x 60 s)
  5. python3 tools/reference/bench_torch.py --iters 20 where torch imports   (120 s)
PLAN
}

prepare() {
    cargo build --release --bins --benches
    local lib bench
    lib=$(cargo test --release --lib --no-run 2>&1 | grep -o 'target/release/deps/otdrive-[0-9a-f]*' | head -n1)
    bench=$(cargo bench --bench kernels --no-run 2>&1 | grep -o 'target/release/deps/kernels-[0-9a-f]*' | head -n1)
    mkdir -p "$stage"
    cp target/release/otdrive target/release/otdrive-bench target/release/otdrive-convert "$stage/"
    cp "$lib" "$stage/otdrive-tests"
    cp "$bench" "$stage/kernels"
    # The Vulkan loader and glvnd, which the device machine lacks (../.library/device).
    mkdir -p .gl /tmp/amd64/partial
    local o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
    apt-get "${o[@]}" update -qq
    (cd .gl && apt-get "${o[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
    for p in /.gl/ /.device/; do
        grep -qxF "$p" .git/info/exclude 2>/dev/null || echo "$p" >>.git/info/exclude
    done
    du -sh .gl .device
    echo "prepared: run 'bash tools/device-check.sh' there, carrying .gl and .device"
}

# Runs one step under a time limit; its output goes to the log, its status to the table.
rows=()
step() {
    local name="$1" limit="$2"
    shift 2
    local t0=$SECONDS status=ok
    echo "== $name: $*" >>"$log"
    if ! timeout "$limit" "$@" >>"$log" 2>&1; then
        status="FAILED (see $log)"
    fi
    rows+=("$(printf '%-34s %-6s %s' "$name" "$((SECONDS - t0))s" "$status")")
}

check() {
    log="${OUT:-/tmp}/device-check.log"
    : >"$log"
    for f in .gl/*.deb; do
        [[ -e "$f" ]] && dpkg -x "$f" /
    done
    ldconfig
    if [[ -f "$icd" ]]; then
        export VK_DRIVER_FILES="$icd"
    fi
    export WGPU_BACKEND=vulkan XDG_RUNTIME_DIR=/tmp/otdrive-xdg
    mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
    [[ -x "$stage/otdrive" ]] || { echo "no $stage/otdrive: run --prepare first" >&2; exit 1; }

    step "adapter" 30 "$stage/otdrive" info
    OTDRIVE_COOP=on step "coop kernel tests vs CPU reference" 120 \
        "$stage/otdrive-tests" ops::matmul ops::conv2d ops::conv_transpose ops::attention gpu::coop
    step "kernel GFLOPS" 120 "$stage/kernels" --iters 5
    OTDRIVE_COOP=off step "otdrive-bench plain" 90 "$stage/otdrive-bench" --frames 20 --json
    step "otdrive-bench auto (coop)" 90 "$stage/otdrive-bench" --frames 20 --json
    if python3 -c 'import torch' 2>/dev/null; then
        step "torch reference" 180 python3 tools/reference/bench_torch.py --iters 20
    else
        rows+=("torch reference                    -      skipped: torch is not importable")
    fi

    echo "==================== device check ===================="
    grep -E '^(adapter|driver):|^ +coop |^path:' "$log" || true
    printf '%s\n' "${rows[@]}"
    echo "-- kernel tests"
    grep -E '^test result|FAILED|panicked' "$log" || true
    echo "-- GEMM and attention (ms, GFLOPS)"
    grep -E '^(matmul|conv2d|conv_transpose|attention)|^best GEMM' "$log" || true
    echo "-- otdrive-bench (real size, 1280x720 with depth)"
    grep -E '"(median_fps|median_frame_ms|gemm_path|coop_dispatches_per_frame|dispatches_per_frame)"' "$log" || true
    echo "-- torch"
    grep -E '^torch ' "$log" || true
    echo "full log: $log"
}

case "${1:-}" in
--dry-run) plan ;;
--prepare) prepare ;;
"") check ;;
*) echo "usage: $0 [--prepare | --dry-run]" >&2; exit 2 ;;
esac
