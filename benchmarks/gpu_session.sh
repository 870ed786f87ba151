#!/usr/bin/env bash
# One GPU call's worth of the Warp measurements, most wanted first, each under the time that is left.
#
#   bash benchmarks/gpu_session.sh [SECONDS]   (default 560; run from the repository root on the GPU host,
#                                               after staging as docs/warp.md says; writes under $OUT)
#
# Order (session 9's open points first): the QP table at 1024/256/32/1 worlds with the session-9 changes'
# same-run baselines at 1024 and 256 (bench_warp.py variants qpiters64, qplaunchall at 256), the per-kernel profile
# at 256 worlds, the Warp QP's GPU tests, the profile at 1024, the DDIM timing with the QP projector, clean
# --backend warp on a folder, then Warp's kernel cache (to carry into the next session's first call as .devwc).
# The device returns at most 8 files: the logs come back as logs.tar.xz. A step that does not fit in the time left is skipped;
# each step's log is $OUT/<name>.log and its table $OUT/<name>.md.
set -u
budget=${1:-560}
start=$(date +%s)
out=${OUT:-/tmp/gpu_out}
mkdir -p "$out"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
repo=$PWD

left() { echo $(( budget - ($(date +%s) - start) )); }

step() {  # step NAME NEEDS_SECONDS COMMAND...
  local name=$1 need=$2
  shift 2
  local t
  t=$(left)
  if [ "$t" -lt "$need" ]; then
    echo "gpu_session: skip $name ($t s left, needs ~$need)"
    return
  fi
  local s0
  s0=$(date +%s)
  timeout $(( t - 20 )) "$@" > "$out/$name.log" 2>&1
  echo "gpu_session: $name rc $? in $(( $(date +%s) - s0 )) s"
}

step bench_warp 200 python3 benchmarks/bench_warp.py --rows qp:walk --batches 256,1024,32,1 --duration 10 \
  --no-cpu-baseline --variants qpiters64,qplaunchall --variant-batches 256 --out "$out/bench_warp.md"
step profile256 40 python3 benchmarks/profile_warp.py --worlds 256 --out "$out/profile256.md"
step gpu_tests 60 bash -c "cd /tmp && PHYSPROJ_WARP_TEST_DEVICE=cuda:0 python3 -m pytest -q -p no:cacheprovider \
  $repo/tests/test_warp_qp.py -k 'skipping_idle or solves_the_qp or limit_rounds'"
step profile 40 python3 benchmarks/profile_warp.py --worlds 1024 --out "$out/profile.md"
step diffusion 120 python3 benchmarks/bench_diffusion_gpu.py --device cuda:0 --methods qp --out "$out/diffusion.md"
step clean_warp 120 python3 benchmarks/bench_clean_warp.py --clips 256 --duration 10 --single 4 --workers 14 --out "$out/clean_warp.md"
# the device returns at most 8 files: the logs go back as one archive
(cd "$out" && tar cf - *.log | xz -3 > logs.tar.xz && rm -f *.log)
if [ "$(left)" -gt 25 ]; then
  (cd /root/.cache && tar cf - warp | xz -T16 -3 | split -b 15M - "$out/wc.") && echo "gpu_session: kernel cache saved"
fi
echo "gpu_session: done in $(( $(date +%s) - start )) s"
