//! Tables the device paths of the stages upload next to the store's mirrors.

use icemelt_framework::bytemuck;
use icemelt_framework::scene::Scene;
use icemelt_framework::wgpu::BindingResource;

/// One `vec4<f32>` per scene object: specific heat (J/(kg K)), melting point (K),
/// conductivity (W/(m K)), 0. Kernels index it with the `object` column.
pub fn material_table(scene: &Scene) -> Vec<u8> {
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

/// Numbers resources 0, 1, 2, ... for [`icemelt_framework::gpu::Gpu::bind`].
pub fn numbered(resources: Vec<BindingResource<'_>>) -> Vec<(u32, BindingResource<'_>)> {
    resources
        .into_iter()
        .enumerate()
        .map(|(i, r)| (i as u32, r))
        .collect()
}
