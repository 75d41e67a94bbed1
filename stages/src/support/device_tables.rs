//! Tables the device paths of the stages upload next to the store's mirrors.

use icemelt_framework::bytemuck;
use icemelt_framework::wgpu::BindingResource;
use icemelt_framework::world::World;

/// One `vec4<f32>` per scene object: specific heat (J/(kg K)), melting point (K),
/// conductivity (W/(m K)), 0. Kernels index it with the `object` column.
pub fn material_table(scene: &World) -> Vec<u8> {
    let rows: Vec<[f32; 4]> = scene
        .objects
        .iter()
        .map(|o| {
            let m = &o.material;
            [m.specific_heat, m.melting_point, m.conductivity, 0.0]
        })
        .collect();
    let rows = if rows.is_empty() {
        vec![[0.0; 4]]
    } else {
        rows
    };
    bytemuck::cast_slice(&rows).to_vec()
}

/// Two `vec4<f32>` per scene plane, then one of zeros (never empty): `(height, facing (1 up,
/// -1 down), has a rectangle (1 or 0), 0)` and the rectangle `(x min, z min, x max, z max)`
/// (m). The collision kernels read it with the plane count.
pub fn plane_table(scene: &World) -> Vec<[f32; 4]> {
    use icemelt_framework::scene::Facing;
    let mut planes: Vec<[f32; 4]> = vec![];
    for p in &scene.planes {
        let up = if p.facing == Facing::Up { 1.0 } else { -1.0 };
        let (rect, r) = match p.rect {
            Some((a, b)) => (1.0, [a.x, a.y, b.x, b.y]),
            None => (0.0, [0.0; 4]),
        };
        planes.push([p.height, up, rect, 0.0]);
        planes.push(r);
    }
    planes.push([0.0; 4]);
    planes
}

/// Numbers resources 0, 1, 2, ... for [`icemelt_framework::gpu::Gpu::bind`].
pub fn numbered(resources: Vec<BindingResource<'_>>) -> Vec<(u32, BindingResource<'_>)> {
    resources
        .into_iter()
        .enumerate()
        .map(|(i, r)| (i as u32, r))
        .collect()
}

/// The kernels of `shaders/grid.wgsl` and the bindings each uses (30: grid parameters, 31:
/// the points as `vec4<f32>`, 32-35: keys, counts, cell starts, sorted indices), in the order
/// they run.
pub const GRID_KERNELS: [(&str, &[u32]); 5] = [
    ("grid_clear", &[30, 33]),
    ("grid_count", &[30, 31, 32, 33]),
    ("grid_scan", &[30, 33, 34]),
    ("grid_scatter", &[30, 32, 33, 35]),
    ("grid_sort", &[30, 34, 35]),
];

/// The buffers of a device neighbour grid (`shaders/grid.wgsl`) over `n` points.
pub struct DeviceGrid {
    /// Grid parameters (binding 30).
    pub params: icemelt_framework::wgpu::Buffer,
    /// Cell key per point, counts/cursors, cell starts, sorted point indices (32-35).
    pub buffers: [icemelt_framework::wgpu::Buffer; 4],
    /// Cells.
    pub ncell: u32,
    /// Points.
    pub n: usize,
}

impl DeviceGrid {
    /// Cells of edge `cell` (m) over `lo..hi`, as [`crate::water::neighbours::Grid`] lays them out.
    pub fn new(
        ctx: &icemelt_framework::StageCtx<'_>,
        gpu: &icemelt_framework::gpu::Gpu,
        lo: icemelt_framework::glam::Vec3,
        hi: icemelt_framework::glam::Vec3,
        cell: f32,
        n: usize,
    ) -> Result<Self, icemelt_framework::StageError> {
        let dims = ((hi - lo) / cell)
            .ceil()
            .as_uvec3()
            .max(icemelt_framework::glam::UVec3::ONE);
        let ncell = dims.x * dims.y * dims.z;
        let mut p: Vec<u8> = vec![];
        for v in [lo.x, lo.y, lo.z, cell] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [dims.x, dims.y, dims.z, n as u32, ncell, 0, 0, 0] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        let params = ctx.upload(
            "grid params",
            &p,
            icemelt_framework::wgpu::BufferUsages::UNIFORM,
        )?;
        let cells = (ncell as u64 + 1) * 4;
        let buffers = [
            gpu.storage("grid keys", n as u64 * 4),
            gpu.storage("grid counts", cells),
            gpu.storage("grid starts", cells),
            gpu.storage("grid sorted", n as u64 * 4),
        ];
        Ok(DeviceGrid {
            params,
            buffers,
            ncell,
            n,
        })
    }

    /// Bindings 30 and 32-35 (the caller adds 31, its points).
    pub fn bindings(&self) -> Vec<(u32, BindingResource<'_>)> {
        let mut v = vec![(30, self.params.as_entire_binding())];
        for (i, b) in self.buffers.iter().enumerate() {
            v.push((32 + i as u32, b.as_entire_binding()));
        }
        v
    }

    /// Workgroups of each of [`GRID_KERNELS`].
    pub fn workgroups(&self) -> [u32; 5] {
        use icemelt_framework::gpu::groups;
        let (n, c) = (self.n, self.ncell as usize);
        [
            groups(c + 1, 64),
            groups(n, 64),
            1,
            groups(n, 64),
            groups(c, 64),
        ]
    }
}

/// The zero that `shaders/common.wgsl` reads at binding 63 so that the compiler cannot fold
/// the error terms of its compensated sums (a 16-byte uniform; bind it to every kernel that
/// deposits heat).
pub fn opaque_zero(
    ctx: &icemelt_framework::StageCtx<'_>,
) -> Result<icemelt_framework::wgpu::Buffer, icemelt_framework::StageError> {
    ctx.upload(
        "opaque zero",
        &[0u8; 16],
        icemelt_framework::wgpu::BufferUsages::UNIFORM,
    )
}

/// Compiles kernel `entry` of `wgsl` (cached under `label`) and binds, from `all`, exactly
/// the bindings `used` lists (an implicit layout holds no others).
pub fn kernel(
    gpu: &icemelt_framework::gpu::Gpu,
    label: &str,
    wgsl: &str,
    entry: &str,
    used: &[u32],
    all: &[(u32, BindingResource<'_>)],
) -> Result<
    (
        icemelt_framework::wgpu::ComputePipeline,
        icemelt_framework::wgpu::BindGroup,
    ),
    icemelt_framework::StageError,
> {
    let pipeline = gpu.pipeline(label, wgsl, entry)?;
    let entries: Vec<_> = all
        .iter()
        .filter(|(b, _)| used.contains(b))
        .cloned()
        .collect();
    let group = gpu.bind(entry, &pipeline, &entries)?;
    Ok((pipeline, group))
}
