#!/usr/bin/env bash
# Fuzzes every reader of user files (fuzz/entries.rs) with cargo fuzz (libFuzzer, AddressSanitizer)
# for a fixed time each, prints the executions and crashes per target, and stores the minimized
# corpus in tests/fixtures/fuzz/<target>/, which tests/fuzz_corpus.rs replays in `cargo test`.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET (default 120)] [TARGET ...]
#
# Targets: weights features pth pairs results image. Needs cargo-fuzz (`cargo install
# cargo-fuzz`); on the stable toolchain RUSTC_BOOTSTRAP=1 lets it pass its nightly flags. The
# .pth seeds need torch (pip install torch); without it the pth target starts from the committed
# corpus only. A crash leaves its input in fuzz/artifacts/<target>/ and stops the script.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-120}
shift || true
targets=${*:-weights features pth pairs results image}
seeds=target/fuzz-seeds
rm -rf "$seeds"
cargo run -q --release --example fuzz_seeds -- "$seeds" >/dev/null
if python3 -c 'import torch' 2>/dev/null; then
  mkdir -p "$seeds/pth"
  python3 - "$seeds/pth" <<'PY'
import collections, sys, torch
d = sys.argv[1]
sd = collections.OrderedDict([('a.w', torch.arange(6.).view(2, 3)),
                              ('b', torch.tensor([1.5, -2.0], dtype=torch.float16))])
for new, tag in [(True, 'zip'), (False, 'legacy')]:
    torch.save(sd, f'{d}/{tag}.pth', _use_new_zipfile_serialization=new)
    torch.save({'extractor': sd}, f'{d}/{tag}-key.pth', _use_new_zipfile_serialization=new)
PY
fi
# Only cargo fuzz gets RUSTC_BOOTSTRAP: cargo fingerprints it, so the normal build keeps its cache.
fuzz() { RUSTC_BOOTSTRAP=1 cargo fuzz "$@"; }
fuzz build -O
printf '%-10s %12s %10s %8s\n' target executions exec/s crashes
for t in $targets; do
  work=target/fuzz-corpus/$t
  rm -rf "$work" && mkdir -p "$work"
  cp "$seeds/$t"/* "$work"/ 2>/dev/null || true
  cp tests/fixtures/fuzz/"$t"/* "$work"/ 2>/dev/null || true
  log=target/fuzz-$t.log
  status=0
  fuzz run -O "$t" "$work" -- -max_total_time="$secs" -timeout=10 -rss_limit_mb=4096 \
    -max_len=65536 -print_final_stats=1 >"$log" 2>&1 || status=$?
  runs=$(grep -ao 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo 0)
  printf '%-10s %12s %10s %8s\n' "$t" "$runs" "$((runs / secs))" "$([ $status = 0 ] && echo 0 || echo 1)"
  if [ $status != 0 ]; then
    grep -aE -A1 'panicked|ERROR|SUMMARY|Test unit written' "$log" | head -20
    exit 1
  fi
  # The smallest set of inputs with the same coverage, kept small enough to commit.
  min=target/fuzz-min/$t
  rm -rf "$min" && mkdir -p "$min"
  fuzz cmin -O "$t" "$work" -- -max_len=65536 >/dev/null 2>&1 || true
  # The seeds and the smallest of the rest, up to 60 files and 192 KB per target, are committed
  # (with the crash inputs below): enough to pin the readers' behaviour, and a light repository.
  cp "$seeds/$t"/* "$min"/ 2>/dev/null || true
  python3 - "$work" "$min" <<'PY'
import os, shutil, sys
src, dst = sys.argv[1:3]
files = sorted((os.path.getsize(os.path.join(src, f)), f) for f in os.listdir(src))
total = sum(os.path.getsize(os.path.join(dst, f)) for f in os.listdir(dst))
for n, (size, f) in enumerate(files):
    if n >= 60 or total + size > 192 * 1024:
        break
    shutil.copy(os.path.join(src, f), dst)
    total += size
PY
  # Inputs that once crashed a reader stay, whatever their coverage.
  find tests/fixtures/fuzz/"$t" -name 'crash-*' -exec cp {} "$min"/ \; 2>/dev/null || true
  rm -rf tests/fixtures/fuzz/"$t" && mkdir -p tests/fixtures/fuzz/"$t"
  cp "$min"/* tests/fixtures/fuzz/"$t"/
done
du -sh tests/fixtures/fuzz
