// A uniform grid over points by counting sort (stages/src/water/neighbours.rs), prepended to the
// kernels that query neighbours: count, exclusive scan, scatter, then each cell's list sorted
// by point index, so that every neighbour loop visits points in the CPU's order (the
// scatter's own order depends on timing). Cells of edge G.cell from G.lo, points outside
// clamped to the border cells.
struct GridParams {
    lo: vec3<f32>, cell: f32,
    dims: vec3<u32>, n: u32,  // cells per axis, points
    ncell: u32, pad0: u32, pad1: u32, pad2: u32,
}

@group(0) @binding(30) var<uniform> G: GridParams;
@group(0) @binding(31) var<storage, read> gpoints: array<vec4<f32>>;
@group(0) @binding(32) var<storage, read_write> gkeys: array<u32>;
@group(0) @binding(33) var<storage, read_write> gcounts: array<atomic<u32>>;
@group(0) @binding(34) var<storage, read_write> gstart: array<u32>;   // ncell + 1
@group(0) @binding(35) var<storage, read_write> gsorted: array<u32>;  // point indices by cell

fn gcoords(p: vec3<f32>) -> vec3<i32> {
    let c = vec3<i32>(floor((p - G.lo) / G.cell));
    return clamp(c, vec3<i32>(0), vec3<i32>(G.dims) - vec3<i32>(1));
}

fn gkey(c: vec3<i32>) -> u32 {
    let u = vec3<u32>(c);
    return u.x + G.dims.x * (u.y + G.dims.y * u.z);
}

fn gvalid(c: vec3<i32>) -> bool {
    return all(c >= vec3<i32>(0)) && all(c < vec3<i32>(G.dims));
}

@compute @workgroup_size(64)
fn grid_clear(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x <= G.ncell) {
        atomicStore(&gcounts[id.x], 0u);
    }
}

@compute @workgroup_size(64)
fn grid_count(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= G.n) {
        return;
    }
    let c = gkey(gcoords(gpoints[k].xyz));
    gkeys[k] = c;
    atomicAdd(&gcounts[c], 1u);
}

var<workgroup> chunk_sums: array<u32, 256>;

// One workgroup: each invocation scans a contiguous chunk, the chunk totals are scanned, then
// offset. The counts become the scatter cursors.
@compute @workgroup_size(256)
fn grid_scan(@builtin(local_invocation_index) li: u32) {
    let n = G.ncell;
    let per = (n + 255u) / 256u;
    let a = min(li * per, n);
    let b = min(a + per, n);
    var s = 0u;
    for (var c = a; c < b; c++) {
        s += atomicLoad(&gcounts[c]);
    }
    chunk_sums[li] = s;
    workgroupBarrier();
    if (li == 0u) {
        var run = 0u;
        for (var j = 0u; j < 256u; j++) {
            let t = chunk_sums[j];
            chunk_sums[j] = run;
            run += t;
        }
        gstart[n] = run;
    }
    workgroupBarrier();
    var run = chunk_sums[li];
    for (var c = a; c < b; c++) {
        let t = atomicLoad(&gcounts[c]);
        gstart[c] = run;
        atomicStore(&gcounts[c], run);
        run += t;
    }
}

@compute @workgroup_size(64)
fn grid_scatter(@builtin(global_invocation_id) id: vec3<u32>) {
    let k = id.x;
    if (k >= G.n) {
        return;
    }
    gsorted[atomicAdd(&gcounts[gkeys[k]], 1u)] = k;
}

@compute @workgroup_size(64)
fn grid_sort(@builtin(global_invocation_id) id: vec3<u32>) {
    let c = id.x;
    if (c >= G.ncell) {
        return;
    }
    let a = gstart[c];
    let b = gstart[c + 1u];
    for (var i = a + 1u; i < b; i++) {
        let v = gsorted[i];
        var j = i;
        while (j > a && gsorted[j - 1u] > v) {
            gsorted[j] = gsorted[j - 1u];
            j--;
        }
        gsorted[j] = v;
    }
}
