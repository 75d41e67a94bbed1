#!/usr/bin/env bash
# Spread an `icemelt study` over N shards with GNU parallel, then merge them into one result.
#
#   scripts/study_parallel.sh STUDY.ron N OUT_DIR [-- extra parallel options]
#
# Runs `icemelt study STUDY --shard i/N` for i = 0..N-1, as many at once as parallel allows
# (default: one per core; `-j 4`, or `-S host1,host2 --workdir .` for other machines that see
# the same files), each shard writing OUT_DIR/shard_i/, then
# `icemelt study --merge OUT_DIR/shard_*/study.json --out OUT_DIR` (the table, JSON and plot of
# the whole study). A shard that fails stops the rest and the script exits non-zero.
# ICEMELT names the binary (default: `icemelt` on PATH).
set -euo pipefail
if [ $# -lt 3 ]; then
    echo "usage: $0 STUDY.ron N OUT_DIR [-- parallel options]" >&2
    exit 2
fi
study=$1 n=$2 out=$3
shift 3
[ "${1:-}" = "--" ] && shift
bin=${ICEMELT:-icemelt}
mkdir -p "$out"
seq 0 $((n - 1)) | parallel --halt now,fail=1 "$@" \
    "$bin" study "$study" --shard {}/"$n" --threads 1 -q --out "$out"/shard_{}
shards=()
for i in $(seq 0 $((n - 1))); do shards+=("$out/shard_$i/study.json"); done
"$bin" study --merge "${shards[@]}" --out "$out"
