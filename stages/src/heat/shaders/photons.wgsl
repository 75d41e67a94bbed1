// PanelRadiation / PointRadiation on the device (stages/src/heat/radiation.rs, photons.rs): each
// invocation emits photons from the source, traces them by a voxel DDA through the lattice and
// counts a hit on the first occupied voxel. Every photon of a step carries the same energy, so
// per-particle integer counts (atomic adds: exact, independent of the order) give the heat;
// `deposit` then adds count x E_p x absorptivity to each ice particle. Random numbers: a PCG
// hash per photon from the step's seed (the CPU path uses other streams, so the photons
// differ from the CPU's but not in distribution).
struct Params {
    lorigin: vec3<f32>, lspacing: f32, // ice lattice
    ldims: vec3<u32>, n: u32,          // lattice cells per axis, photons
    center: vec3<f32>, kind: u32,      // panel centre or point position; 0 panel, 1 point
    normal: vec3<f32>, seed_lo: u32,   // panel normal (unit)
    size: vec2<f32>, seed_hi: u32, particles: u32, // panel size, m
    energy: f32, pad0: u32, pad1: u32, pad2: u32,  // J absorbed per counted photon
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> lattice: array<u32>;
@group(0) @binding(2) var<storage, read_write> hits: array<atomic<u32>>;  // per particle
@group(0) @binding(3) var<storage, read_write> totals: array<atomic<u32>>; // ice hits, misses
@group(0) @binding(4) var<storage, read> mass: array<f32>;
@group(0) @binding(5) var<storage, read> object: array<u32>;
@group(0) @binding(6) var<storage, read> phase: array<u32>;
@group(0) @binding(7) var<storage, read_write> temp: array<f32>;
@group(0) @binding(8) var<storage, read_write> temp_lo: array<f32>;
@group(0) @binding(9) var<storage, read_write> latent: array<f32>;
@group(0) @binding(10) var<storage, read> materials: array<vec4<f32>>;

fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

fn uniform01(s: ptr<function, u32>) -> f32 {
    *s = pcg(*s);
    return f32(*s >> 8u) / 16777216.0;
}

// glam's Vec3::any_orthonormal_pair.
fn basis(n: vec3<f32>) -> array<vec3<f32>, 2> {
    let sign = select(-1.0, 1.0, n.z >= 0.0);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    return array<vec3<f32>, 2>(
        vec3<f32>(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        vec3<f32>(b, sign + n.y * n.y * a, -n.y),
    );
}

// The first occupied voxel along o + t d, t > 0 (photons.rs::first_hit), or NONE.
fn first_hit(o: vec3<f32>, d: vec3<f32>) -> u32 {
    let lo = P.lorigin;
    let hi = P.lorigin + vec3<f32>(P.ldims) * P.lspacing;
    let inv = 1.0 / d;
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let tn = min(t0, t1);
    let tf = max(t0, t1);
    let tmin = max(max(max(tn.x, tn.y), tn.z), 0.0);
    let tmax = min(min(tf.x, tf.y), tf.z);
    if (!(tmin < tmax) && tmin != tmax) {
        return NONE;
    }
    let start = o + d * (tmin + 1e-6 * P.lspacing);
    let dims = vec3<i32>(P.ldims);
    var c = clamp(vec3<i32>(floor((start - P.lorigin) / P.lspacing)), vec3<i32>(0), dims - vec3<i32>(1));
    let step = vec3<i32>(sign(d));
    var t_max = vec3<f32>(0.0);
    for (var k = 0; k < 3; k++) {
        let b = P.lorigin[k] + f32(c[k] + select(0, 1, d[k] > 0.0)) * P.lspacing;
        t_max[k] = select(1e30, (b - start[k]) / d[k], d[k] != 0.0);
    }
    let t_delta = abs(vec3<f32>(P.lspacing) * inv);
    loop {
        let p = occupant(c, P.ldims);
        if (p != NONE) {
            return p;
        }
        var k = 2;
        if (t_max.x < t_max.y && t_max.x < t_max.z) {
            k = 0;
        } else if (t_max.y < t_max.z) {
            k = 1;
        }
        c[k] += step[k];
        if (c[k] < 0 || c[k] >= dims[k]) {
            return NONE;
        }
        t_max[k] += t_delta[k];
    }
    return NONE;
}

@compute @workgroup_size(64)
fn trace(@builtin(global_invocation_id) id: vec3<u32>,
         @builtin(num_workgroups) groups: vec3<u32>) {
    let stride = groups.x * 64u;
    for (var i = id.x; i < P.n; i += stride) {
        var s = pcg(P.seed_lo ^ pcg(i ^ P.seed_hi));
        var o = P.center;
        var d: vec3<f32>;
        if (P.kind == 0u) {
            let tb = basis(P.normal);
            let u = uniform01(&s);
            let v = uniform01(&s);
            o = P.center + tb[0] * ((u - 0.5) * P.size.x) + tb[1] * ((v - 0.5) * P.size.y);
            // Cosine-weighted (Lambertian) around the normal.
            let u1 = uniform01(&s);
            let u2 = uniform01(&s);
            let r = sqrt(u1);
            let phi = 6.2831853 * u2;
            d = normalize(tb[0] * (r * cos(phi)) + tb[1] * (r * sin(phi)) + P.normal * sqrt(max(1.0 - u1, 0.0)));
        } else {
            let u1 = uniform01(&s);
            let u2 = uniform01(&s);
            let z = 1.0 - 2.0 * u1;
            let r = sqrt(max(1.0 - z * z, 0.0));
            let phi = 6.2831853 * u2;
            d = vec3<f32>(r * cos(phi), r * sin(phi), z);
        }
        let p = first_hit(o, d);
        if (p == NONE) {
            atomicAdd(&totals[1], 1u);
        } else {
            atomicAdd(&hits[p], 1u);
        }
    }
}

@compute @workgroup_size(64)
fn deposit_hits(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= P.particles) {
        return;
    }
    let count = atomicLoad(&hits[i]);
    if (count == 0u || phase[i] != 0u) {
        return;
    }
    atomicAdd(&totals[0], count);
    let mat = materials[object[i]];
    let q = f32(count) * P.energy;
    let r = deposit(q, mass[i] * mat.x, mat.y, vec2<f32>(temp[i], temp_lo[i]), latent[i]);
    temp[i] = r.x;
    temp_lo[i] = r.y;
    latent[i] = r.z;
}
