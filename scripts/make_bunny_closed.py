#!/usr/bin/env python3
"""Rebuild the benchmark meshes bunny.obj and bunny_closed.obj from the Stanford bunny.

What it does
------------
1. (PLY input only) Reads the ASCII PLY ``bun_zipper.ply``: vertex lines whose first
   three tokens are x y z (kept as the source's decimal text, unchanged) and face
   lines ``3 a b c``. Vertices that no triangle uses (1,113 of the 35,947 records) are
   dropped and the remaining vertices renumbered in their original order. The
   triangles keep their original order and winding. Writes ``OUTDIR/bunny.obj`` with
   only ``v x y z`` and ``f a b c`` lines (1-based indices).
2. Finds the boundary edges (directed edges whose reverse is used by no triangle),
   chains them into boundary loops (5 holes in the base: 22, 42, 80, 39 and 40 edges)
   and triangulates each loop, without new vertices, by dynamic programming over the
   loop polygon minimising the sum of squared triangle areas. The new triangles use
   each boundary edge in the opposite direction to the existing triangle, so the
   closed mesh keeps a consistent counter-clockwise-from-outside winding (positive
   signed volume). They are appended after the original faces and the result is
   written to ``OUTDIR/bunny_closed.obj`` (69,664 triangles, 34,834 vertices).
3. Prints the counts (vertices, triangles, boundary edges before and after) and
   verifies closure: 0 boundary edges, every undirected edge used by exactly two
   triangles, in opposite directions. Exits with status 1 if the check fails.

Determinism (needed for byte-identical output): the boundary edges are listed in the
order of the directed-edge array [a->b of every face, then b->c of every face, then
c->a of every face], face order within each third. Loops are taken in the order of
their first edge in that list (here the 22-, 42-, 80-, 39- and 40-edge holes), each
starting at the tail of that edge and following the boundary edges' direction. The DP
takes the first minimising split (a strictly smaller cost wins, splits tried in
increasing order) and emits triangles in pre-order (the triangle of a sub-polygon,
then its left part, then its right part), each written as (v_j, v_k, v_i) so that it
uses the boundary edges reversed.

Source
------
Stanford 3D Scanning Repository (Stanford University Computer Graphics Laboratory),
http://graphics.stanford.edu/data/3Dscanrep/ , archive ``bunny.tar.gz``, member
``bunny/reconstruction/bun_zipper.ply`` (zipper reconstruction, Turk and Levoy 1994),
3,033,195 bytes, SHA-256
b1acc63bece78444aa2e15bdcc72371a201279b98c6f5d4b74c993d02f0566fe
(the copy used: GitHub malleshamdasari/draco_encode_cpp, path bun_zipper.ply,
commit bc24de4f8192545664e723d7c9325b2578a68862, git blob
928b5410726f89e3624e144908f2dde5e835aa72; the file is gone from that repository's
later commits, so extract it with
``git -C draco_encode_cpp cat-file blob 928b5410726f89e3624e144908f2dde5e835aa72 > bun_zipper.ply``).
Credit: "Stanford Bunny: Stanford University Computer Graphics Laboratory,
The Stanford 3D Scanning Repository."

Usage
-----
    python3 scripts/make_bunny_closed.py bun_zipper.ply OUTDIR   # writes bunny.obj, bunny_closed.obj
    python3 scripts/make_bunny_closed.py bunny.obj OUTDIR        # writes bunny_closed.obj

The input kind is chosen by the file's content (a PLY starts with ``ply``).
Standard library only.

Expected SHA-256 of the outputs
-------------------------------
    f63596f8f0cebef855f2871675ea4e5cae2c65d2af4ef1bfea54b51fb7f4f152  bunny.obj
    ec0e90247b1bb31724d067229d118513baa7fff8b653ebe19e7f60eb0c5ba035  bunny_closed.obj
"""

import hashlib
import os
import sys
from collections import Counter

EXPECTED_SHA256 = {
    "bunny.obj": "f63596f8f0cebef855f2871675ea4e5cae2c65d2af4ef1bfea54b51fb7f4f152",
    "bunny_closed.obj": "ec0e90247b1bb31724d067229d118513baa7fff8b653ebe19e7f60eb0c5ba035",
}


def read_ply(path):
    """Return (vertex texts [(x, y, z) strings], faces [(a, b, c)] 0-based) of an ASCII PLY."""
    with open(path, "r", encoding="ascii") as fh:
        lines = fh.read().splitlines()
    if not lines or lines[0].strip() != "ply":
        raise SystemExit("%s: not a PLY file" % path)
    nverts = nfaces = None
    body = None
    for i, line in enumerate(lines):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format" and tok[1] != "ascii":
            raise SystemExit("%s: only ASCII PLY is supported" % path)
        if tok[0] == "element" and tok[1] == "vertex":
            nverts = int(tok[2])
        elif tok[0] == "element" and tok[1] == "face":
            nfaces = int(tok[2])
        elif tok[0] == "end_header":
            body = i + 1
            break
    if body is None or nverts is None or nfaces is None:
        raise SystemExit("%s: incomplete PLY header" % path)
    verts = [tuple(lines[body + i].split()[:3]) for i in range(nverts)]
    faces = []
    for i in range(nfaces):
        tok = lines[body + nverts + i].split()
        if tok[0] != "3":
            raise SystemExit("%s: face %d is not a triangle" % (path, i))
        faces.append((int(tok[1]), int(tok[2]), int(tok[3])))
    return verts, faces


def compact(verts, faces):
    """Drop vertices no face uses; renumber in original order."""
    used = [False] * len(verts)
    for f in faces:
        for v in f:
            used[v] = True
    remap = [-1] * len(verts)
    out = []
    for i, v in enumerate(verts):
        if used[i]:
            remap[i] = len(out)
            out.append(v)
    return out, [(remap[a], remap[b], remap[c]) for a, b, c in faces], len(verts) - len(out)


def read_obj(path):
    """Return (vertex texts, faces 0-based) of a v/f-only OBJ."""
    verts, faces = [], []
    with open(path, "r", encoding="ascii") as fh:
        for line in fh:
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                verts.append(tuple(tok[1:4]))
            elif tok[0] == "f":
                faces.append(tuple(int(t.split("/")[0]) - 1 for t in tok[1:4]))
    return verts, faces


def obj_text(verts, faces):
    parts = ["v %s %s %s\n" % v for v in verts]
    parts += ["f %d %d %d\n" % (a + 1, b + 1, c + 1) for a, b, c in faces]
    return "".join(parts)


def directed_edges(faces):
    cnt = Counter()
    for a, b, c in faces:
        cnt[(a, b)] += 1
        cnt[(b, c)] += 1
        cnt[(c, a)] += 1
    return cnt


def boundary_edges(faces):
    """Directed edges whose reverse no face uses.

    Listed in the order of the edge array [all a->b, then all b->c, then all c->a]
    (face order within each third), the order that fixes each loop's start.
    """
    cnt = directed_edges(faces)
    out = []
    for r in range(3):
        for f in faces:
            e = (f[r], f[(r + 1) % 3])
            if (e[1], e[0]) not in cnt:
                out.append(e)
    return out


def boundary_loops(faces):
    """Chain boundary edges into loops, each starting at the tail of its first edge in face order."""
    bd = boundary_edges(faces)
    nxt = {}
    for a, b in bd:
        if a in nxt:
            raise SystemExit("boundary vertex %d has two outgoing boundary edges" % (a + 1))
        nxt[a] = b
    seen = set()
    loops = []
    for a, _ in bd:
        if a in seen:
            continue
        loop = [a]
        seen.add(a)
        x = nxt[a]
        while x != a:
            if x in seen:
                raise SystemExit("boundary is not a set of simple loops")
            loop.append(x)
            seen.add(x)
            x = nxt[x]
        loops.append(loop)
    return loops, len(bd)


def area2(p, q, r):
    """Squared area of triangle pqr."""
    ux, uy, uz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
    vx, vy, vz = r[0] - p[0], r[1] - p[1], r[2] - p[2]
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    return 0.25 * (cx * cx + cy * cy + cz * cz)


def fill_loop(loop, pts):
    """Triangulate a boundary loop minimising the sum of squared areas.

    loop[i] -> loop[i+1] are boundary edges of the existing mesh, so the new triangles
    are written as (v_j, v_k, v_i) for i < k < j, using those edges reversed.
    """
    n = len(loop)
    P = [pts[v] for v in loop]
    INF = float("inf")
    cost = [[0.0] * n for _ in range(n)]
    split = [[-1] * n for _ in range(n)]
    for length in range(2, n):
        for i in range(0, n - length):
            j = i + length
            best, bk = INF, -1
            pi, pj = P[i], P[j]
            ci = cost[i]
            for k in range(i + 1, j):
                c = ci[k] + cost[k][j] + area2(pi, P[k], pj)
                if c < best:
                    best, bk = c, k
            cost[i][j] = best
            split[i][j] = bk
    tris = []
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = split[i][j]
        tris.append((loop[j], loop[k], loop[i]))
        stack.append((k, j))  # right part after the left part (stack: push it first)
        stack.append((i, k))
    return tris


def check_closed(faces):
    cnt = directed_edges(faces)
    bad_dup = sum(1 for e, c in cnt.items() if c != 1)
    boundary = sum(1 for (a, b) in cnt if (b, a) not in cnt)
    return boundary, bad_dup


def signed_volume(verts_f, faces):
    vol = 0.0
    for a, b, c in faces:
        p, q, r = verts_f[a], verts_f[b], verts_f[c]
        vol += (p[0] * (q[1] * r[2] - q[2] * r[1])
                - p[1] * (q[0] * r[2] - q[2] * r[0])
                + p[2] * (q[0] * r[1] - q[1] * r[0]))
    return vol / 6.0


def write(path, text):
    data = text.encode("ascii")
    with open(path, "wb") as fh:
        fh.write(data)
    name = os.path.basename(path)
    digest = hashlib.sha256(data).hexdigest()
    exp = EXPECTED_SHA256.get(name)
    status = "" if exp is None else (" (matches expected)" if digest == exp else " (DIFFERS from expected %s)" % exp)
    print("wrote %s: %d bytes, sha256 %s%s" % (path, len(data), digest, status))
    return digest == exp


def main(argv):
    if len(argv) != 3:
        print(__doc__.split("Usage")[1].split("Expected")[0].strip("-\n"), file=sys.stderr)
        return 2
    src, outdir = argv[1], argv[2]
    os.makedirs(outdir, exist_ok=True)
    with open(src, "rb") as fh:
        is_ply = fh.read(3) == b"ply"
    ok = True
    if is_ply:
        verts, faces = read_ply(src)
        print("%s: %d vertex records, %d triangles" % (src, len(verts), len(faces)))
        verts, faces, dropped = compact(verts, faces)
        print("dropped %d unused vertices -> %d vertices" % (dropped, len(verts)))
        ok &= write(os.path.join(outdir, "bunny.obj"), obj_text(verts, faces))
    else:
        verts, faces = read_obj(src)
    pts = [tuple(float(t) for t in v) for v in verts]
    loops, nbd = boundary_loops(faces)
    print("open mesh: %d vertices, %d triangles, %d boundary edges in %d loops (%s edges)"
          % (len(verts), len(faces), nbd, len(loops), ", ".join(str(len(l)) for l in loops)))
    new = []
    for loop in loops:
        new.extend(fill_loop(loop, pts))
    closed = faces + new
    boundary, bad = check_closed(closed)
    vol = signed_volume(pts, closed)
    print("closed mesh: %d vertices, %d triangles (+%d), %d boundary edges, "
          "%d directed edges used more than once, signed volume %.4g"
          % (len(verts), len(closed), len(new), boundary, bad, vol))
    if boundary or bad or vol <= 0:
        print("ERROR: result is not closed with consistent orientation", file=sys.stderr)
        return 1
    print("closure verified: every edge used by exactly 2 triangles in opposite directions")
    ok &= write(os.path.join(outdir, "bunny_closed.obj"), obj_text(verts, closed))
    return 0 if ok else 3


if __name__ == "__main__":
    sys.exit(main(sys.argv))
