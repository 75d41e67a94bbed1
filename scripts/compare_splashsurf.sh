#!/usr/bin/env bash
# Times `icemelt surface` (the ParticleSurface stage's reconstruction) against splashsurf on
# the same particles with the same parameters, alternating the two, and prints both medians
# and the meshes' sizes (docs/surfaces.md).
#
#   scripts/compare_splashsurf.sh PARTICLES.vtp [ROUNDS] [water|ice]
#
# Needs `icemelt` (target/release, or ICEMELT=path) and `splashsurf` (`cargo install
# splashsurf`) on PATH. Each round runs `icemelt surface --repeat 5` (its median counts) and
# one splashsurf reconstruction (its "surface reconstruction" timer less reading the
# particles and writing the mesh). Writes only into a fresh temporary directory, which it
# removes.
set -euo pipefail
file=${1:?usage: compare_splashsurf.sh PARTICLES.vtp [ROUNDS] [water|ice]}
rounds=${2:-5}
phase=${3:-water}
icemelt=${ICEMELT:-target/release/icemelt}
command -v splashsurf >/dev/null || { echo "splashsurf not found (cargo install splashsurf)" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

"$icemelt" surface "$file" --phase "$phase" --repeat 1 --xyz "$work/particles.xyz" --out "$work/ours.obj" >"$work/first.txt"
radius=$(sed -n 's/.*radius \([0-9.e-]*\) m.*/\1/p' "$work/first.txt")
cat "$work/first.txt"
ours=() theirs=()
for ((i = 1; i <= rounds; i++)); do
    ms=$("$icemelt" surface "$file" --phase "$phase" --repeat 5 | sed -n 's/.*median \([0-9.]*\) ms.*/\1/p')
    ours+=("$ms")
    log=$(splashsurf reconstruct "$work/particles.xyz" -r "$radius" -l 2.0 -c 0.5 -t 0.6 \
        -o "$work/theirs_$i.obj" 2>&1)
    # Its "surface reconstruction" timer less reading the particles and writing the mesh.
    t() { sed -n "s/.*\] *$1: [0-9.]*%, \([0-9.]*\)ms avg.*/\1/p" <<<"$log" | head -1; }
    ms=$(awk -v a="$(t 'surface reconstruction')" -v b="$(t 'loading particle positions')" \
        -v c="$(t 'write surface mesh to file')" 'BEGIN {printf "%.2f", a - b - c}')
    theirs+=("$ms")
    echo "round $i: icemelt ${ours[-1]} ms, splashsurf $ms ms"
done
median() { printf '%s\n' "$@" | sort -g | awk '{v[NR] = $1} END {print v[int((NR + 1) / 2)]}'; }
echo "splashsurf mesh: $(sed -n 's/.*Global mesh has \([0-9]*\) vertices and \([0-9]*\) triangles.*/\1 vertices, \2 triangles/p' <<<"$log")"
echo "median over $rounds rounds: icemelt $(median "${ours[@]}") ms, splashsurf $(median "${theirs[@]}") ms"
