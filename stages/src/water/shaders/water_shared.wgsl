// What SphFluid's two device paths share, appended to sph.wgsl and dfsph.wgsl: the collision
// guard (water/sph/walls.rs `Walls::collide`) and the write of a water particle back to the store.
// Their Params name the same fields (nw, radius, restitution, lo, hi, nplanes, ldims,
// lorigin, lspacing, dt_total), they bind the store's columns and the compact arrays at the
// same numbers (1-9), the planes at 18 and the ice lattice at 19.
@group(0) @binding(18) var<storage, read> planes: array<vec4<f32>>; // (height, facing, has rect, -), rect
@group(0) @binding(19) var<storage, read> lattice: array<u32>;

fn ice_at(c: vec3<i32>) -> bool {
    if (any(c < vec3<i32>(0)) || any(vec3<u32>(c) >= P.ldims)) {
        return false;
    }
    return lattice_word(vec3<u32>(c), P.ldims) != 0xffffffffu;
}

const FACES = array<vec3<i32>, 6>(
    vec3<i32>(1, 0, 0), vec3<i32>(-1, 0, 0), vec3<i32>(0, 1, 0),
    vec3<i32>(0, -1, 0), vec3<i32>(0, 0, 1), vec3<i32>(0, 0, -1),
);

struct Moved {
    x: vec3<f32>,
    v: vec3<f32>,
}

// A particle moving from x0 to x1 with velocity v, after the floors, tables and ceilings,
// the ice voxels (a particle that ends inside one leaves through its nearest open face) and
// the domain walls.
fn collide(x0: vec3<f32>, x1: vec3<f32>, v: vec3<f32>) -> Moved {
    let e = P.restitution;
    var xi = x1;
    var vi = v;
    for (var p = 0u; p < P.nplanes; p++) {
        let pl = planes[2u * p];
        let rect = planes[2u * p + 1u];
        if (pl.z > 0.5 && (xi.x < rect.x || xi.x > rect.z || xi.z < rect.y || xi.z > rect.w)) {
            continue;
        }
        let hgt = pl.x;
        if (pl.y > 0.0) {
            if (x0.y >= hgt - P.radius && xi.y < hgt + P.radius) {
                xi.y = hgt + P.radius;
                vi.y = -e * min(vi.y, 0.0);
            }
        } else {
            if (x0.y <= hgt + P.radius && xi.y > hgt - P.radius) {
                xi.y = hgt - P.radius;
                vi.y = -e * max(vi.y, 0.0);
            }
        }
    }
    let c = vec3<i32>(floor((xi - P.lorigin) / P.lspacing));
    if (ice_at(c)) {
        let centre = P.lorigin + (vec3<f32>(c) + vec3<f32>(0.5)) * P.lspacing;
        let local = (xi - centre) / P.lspacing;
        var best = -1;
        var best_depth = 0.0;
        for (var f = 0; f < 6; f++) {
            if (ice_at(c + FACES[f])) {
                continue;
            }
            let depth = 0.5 - dot(local, vec3<f32>(FACES[f]));
            if (best < 0 || depth < best_depth) {
                best = f;
                best_depth = depth;
            }
        }
        if (best >= 0) {
            let n = vec3<f32>(FACES[best]);
            xi += n * (best_depth * P.lspacing + 1e-4 * P.lspacing);
            let vn = dot(vi, n);
            if (vn < 0.0) {
                vi -= (1.0 + e) * vn * n;
            }
        }
    }
    for (var a = 0; a < 3; a++) {
        if (xi[a] < P.lo[a] + P.radius) {
            xi[a] = P.lo[a] + P.radius;
            vi[a] = -e * min(vi[a], 0.0);
        } else if (xi[a] > P.hi[a] - P.radius) {
            xi[a] = P.hi[a] - P.radius;
            vi[a] = -e * max(vi[a], 0.0);
        }
    }
    return Moved(xi, vi);
}

// Water particle k's position, velocity and density back into the store's columns, its age
// advanced by the step.
fn write_back(k: u32) {
    let i = water[k];
    let x = xw[k];
    let v = vw[k];
    pos[3u * i] = x.x;
    pos[3u * i + 1u] = x.y;
    pos[3u * i + 2u] = x.z;
    vel[3u * i] = v.x;
    vel[3u * i + 1u] = v.y;
    vel[3u * i + 2u] = v.z;
    density[i] = rho[k];
    age[i] = age[i] + P.dt_total;
}
