// AirHeat on the device (stages/src/heat/air_heat.rs): the heat each exposed ice particle takes
// from the air over one step, integrated exactly (newton_heat, in f32), deposited into its
// temperature pair and latent heat (heat/latent.rs), and summed per workgroup in a fixed tree order
// so that the host books the same total on every run.
struct Params {
    ta: f32,          // air temperature, K
    dt: f32,          // thermal step, s
    hf: f32,          // h_air x voxel face area, W/K per face
    n: u32,           // particles
    dims: vec3<u32>,  // lattice cells per axis
    normal_area: u32, // 1: faces scaled by the staircase factor (AreaModel::Normal)
    h_half: f32,      // h dx / 2, W/(m K) (0: the air acts at the particle's centre)
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> air_faces: array<u32>;
@group(0) @binding(2) var<storage, read> mass: array<f32>;
@group(0) @binding(3) var<storage, read> object: array<u32>;
@group(0) @binding(4) var<storage, read> phase: array<u32>;
@group(0) @binding(5) var<storage, read_write> temp: array<f32>;
@group(0) @binding(6) var<storage, read_write> temp_lo: array<f32>;
@group(0) @binding(7) var<storage, read_write> latent: array<f32>;
@group(0) @binding(8) var<storage, read> materials: array<vec4<f32>>; // c, T_m, k, -
@group(0) @binding(9) var<storage, read> cells: array<u32>;
@group(0) @binding(10) var<storage, read> lattice: array<u32>;
@group(0) @binding(11) var<storage, read_write> partial: array<f32>;  // J per workgroup

var<workgroup> sums: array<f32, 64>;

// 1 - exp(-x), accurate for small x.
fn one_minus_exp(x: f32) -> f32 {
    if (x < 1e-3) {
        return x * (1.0 - x * (0.5 - x / 6.0));
    }
    return 1.0 - exp(-x);
}

// Heat from air over dt with conductance g (W/K) below the melting point and ga at it (air_heat.rs,
// newton_heat_surface), heat capacity c (J/K), temperature t.
fn newton_heat(g: f32, ga: f32, c: f32, t: f32, ta: f32, tm: f32, dt: f32) -> f32 {
    if (g <= 0.0 || ga <= 0.0 || dt <= 0.0) {
        return 0.0;
    }
    if (t >= tm && ta >= tm) {
        return ga * (ta - tm) * dt;
    }
    let tau = c / g;
    if (ta > tm && t < tm) {
        let ts = tau * log((ta - t) / (ta - tm));
        if (dt <= ts) {
            return c * (ta - t) * one_minus_exp(dt / tau);
        }
        return c * (tm - t) + ga * (ta - tm) * (dt - ts);
    }
    var goal = ta;
    if (t > tm) {
        goal = max(tm, ta);
    }
    return c * (goal - t) * one_minus_exp(dt / tau);
}

// True over staircase area at cell c (exposure.rs::staircase_factor: the 5x5x5 block,
// weights exp(-|d|^2 / 1.44)).
fn staircase(c: vec3<i32>) -> f32 {
    var g = vec3<f32>(0.0);
    for (var dz = -2; dz <= 2; dz++) {
        for (var dy = -2; dy <= 2; dy++) {
            for (var dx = -2; dx <= 2; dx++) {
                let d = vec3<i32>(dx, dy, dz);
                if (any(d != vec3<i32>(0)) && occupant(c + d, P.dims) != NONE) {
                    let v = vec3<f32>(d);
                    // exposure.rs's WEIGHTS (2^-16 fixed point), rounded alike.
                    g += v * round(exp(-dot(v, v) / 1.44) * 65536.0);
                }
            }
        }
    }
    let len = length(g);
    if (len < 65.536) {
        return 1.0;
    }
    let nn = abs(g / len);
    return 1.0 / (nn.x + nn.y + nn.z);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(workgroup_id) wg: vec3<u32>) {
    let i = id.x;
    var q = 0.0;
    if (i < P.n && phase[i] == 0u && air_faces[i] > 0u) {
        let mat = materials[object[i]];
        var factor = 1.0;
        if (P.normal_area == 1u && cells[i] != NONE) {
            factor = staircase(cell_coords(cells[i], P.dims));
        }
        let ga = P.hf * f32(air_faces[i]) * factor;
        var g = 0.0;
        if (mat.z > 0.0) {
            g = ga / (1.0 + P.h_half * factor / mat.z); // air_heat.rs, half_cell of h x factor
        }
        let c = mass[i] * mat.x;
        let t = vec2<f32>(temp[i], temp_lo[i]);
        q = newton_heat(g, ga, c, t.x + t.y, P.ta, mat.y, P.dt);
        let r = deposit(q, c, mat.y, t, latent[i]);
        temp[i] = r.x;
        temp_lo[i] = r.y;
        latent[i] = r.z;
    }
    sums[li] = q;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s = s >> 1u) {
        if (li < s) {
            sums[li] = sums[li] + sums[li + s];
        }
        workgroupBarrier();
    }
    if (li == 0u) {
        partial[wg.x] = sums[0];
    }
}
