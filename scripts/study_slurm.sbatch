#!/usr/bin/env bash
# An `icemelt study` as a Slurm job array: one array task per shard, then one merge job.
#
#   N=8; jid=$(sbatch --parsable --array=0-$((N-1)) --export=ALL,STUDY=configs/studies/stefan.ron,N=$N,OUT=out/stefan scripts/study_slurm.sbatch)
#   sbatch --dependency=afterok:$jid --export=ALL,STUDY=configs/studies/stefan.ron,N=$N,OUT=out/stefan,MERGE=1 scripts/study_slurm.sbatch
#
# Each task runs the points whose index is SLURM_ARRAY_TASK_ID modulo N on the cores Slurm
# gave it; the merge job (MERGE=1) joins OUT/shard_*/study.json into OUT. ICEMELT names the
# binary (default: `icemelt` on PATH).
#SBATCH --job-name=icemelt-study
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=icemelt-study-%A_%a.log
set -euo pipefail
bin=${ICEMELT:-icemelt}
: "${STUDY:?set STUDY}" "${N:?set N}" "${OUT:?set OUT}"
if [ -n "${MERGE:-}" ]; then
    shards=()
    for i in $(seq 0 $((N - 1))); do shards+=("$OUT/shard_$i/study.json"); done
    exec "$bin" study --merge "${shards[@]}" --out "$OUT"
fi
i=${SLURM_ARRAY_TASK_ID:?run as an array job: sbatch --array=0-$((N - 1))}
exec "$bin" study "$STUDY" --shard "$i/$N" --threads "${SLURM_CPUS_PER_TASK:-1}" -q --out "$OUT/shard_$i"
