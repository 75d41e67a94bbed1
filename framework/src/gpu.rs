//! The GPU context (wgpu, headless, compute only). `--backend auto` uses an adapter when one
//! exists and says which (on a machine without a GPU, Mesa's lavapipe gives a software Vulkan
//! adapter); `cpu` never opens one; `gpu` requires one. Stages reach it through
//! `StageCtx::gpu()` and fall back to their CPU path when it is `None`.
//!
//! [`Gpu::map_f32`] runs a one-pass WGSL kernel over f32 columns: inputs uploaded, one output
//! read back. Columns are copied per call for now (no residency yet).

use std::fmt;
use std::str::FromStr;

use thiserror::Error;

/// Which compute backend a run uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// A GPU adapter if there is one, else the CPU.
    #[default]
    Auto,
    /// The CPU only.
    Cpu,
    /// A GPU adapter, or an error.
    Gpu,
}

impl FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Backend::Auto),
            "cpu" => Ok(Backend::Cpu),
            "gpu" => Ok(Backend::Gpu),
            _ => Err(format!("unknown backend '{s}' (accepted: auto, cpu, gpu)")),
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Backend::Auto => "auto",
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
        })
    }
}

/// GPU failures.
#[derive(Debug, Error)]
pub enum GpuError {
    /// `--backend gpu` and no adapter.
    #[error("--backend gpu: no GPU adapter found ({0}); on a machine without a GPU install Mesa's software Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1) or use --backend cpu")]
    NoAdapter(String),
    /// The device could not be opened.
    #[error("GPU adapter '{adapter}': cannot open a device: {reason}")]
    Device {
        /// The adapter.
        adapter: String,
        /// Why.
        reason: String,
    },
    /// A kernel failed.
    #[error("GPU kernel '{kernel}': {reason}")]
    Kernel {
        /// The kernel's label.
        kernel: String,
        /// Why.
        reason: String,
    },
}

/// An open device.
pub struct Gpu {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter name and backend, for reports ("llvmpipe (Vulkan)", ...).
    pub adapter: String,
    /// Compiled kernels by label.
    pipelines: std::sync::Mutex<std::collections::HashMap<String, wgpu::ComputePipeline>>,
}

impl Gpu {
    /// Opens a device for `backend`: `None` for `cpu`, and for `auto` without an adapter.
    pub fn open(backend: Backend) -> Result<Option<Gpu>, GpuError> {
        if backend == Backend::Cpu {
            return Ok(None);
        }
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let adapter = match pollster::block_on(
            instance.request_adapter(&wgpu::RequestAdapterOptions::default()),
        ) {
            Ok(a) => a,
            Err(e) if backend == Backend::Auto => {
                let _ = e;
                return Ok(None);
            }
            Err(e) => return Err(GpuError::NoAdapter(e.to_string())),
        };
        let info = adapter.get_info();
        let name = format!("{} ({:?})", info.name, info.backend);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("icemelt"),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device {
            adapter: name.clone(),
            reason: e.to_string(),
        })?;
        Ok(Some(Gpu {
            device,
            queue,
            adapter: name,
            pipelines: Default::default(),
        }))
    }

    /// Runs `wgsl`'s compute entry point `main` (workgroup size 64; compiled once per `label`)
    /// once per element: binding 0
    /// is a uniform block (`params`, padded to 16 bytes), bindings 1.. the `inputs` (read-only
    /// storage arrays of f32, each `n` long), the last binding the output (read-write, `n`
    /// long). Returns the output.
    pub fn map_f32(
        &self,
        label: &str,
        wgsl: &str,
        params: &[u8],
        inputs: &[&[f32]],
        n: usize,
    ) -> Result<Vec<f32>, GpuError> {
        use wgpu::util::DeviceExt;
        if n == 0 {
            return Ok(vec![]);
        }
        let fail = |reason: String| GpuError::Kernel {
            kernel: label.to_string(),
            reason,
        };
        let d = &self.device;
        // Validation errors (a bad shader, a bad binding) become errors, not panics.
        let scope = d.push_error_scope(wgpu::ErrorFilter::Validation);
        let pipeline = {
            let mut cache = self.pipelines.lock().expect("kernel cache");
            cache
                .entry(label.to_string())
                .or_insert_with(|| {
                    let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(label),
                        source: wgpu::ShaderSource::Wgsl(wgsl.into()),
                    });
                    d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(label),
                        layout: None,
                        module: &module,
                        entry_point: Some("main"),
                        compilation_options: Default::default(),
                        cache: None,
                    })
                })
                .clone()
        };
        let mut padded = params.to_vec();
        padded.resize(params.len().div_ceil(16).max(1) * 16, 0);
        let uniform = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: &padded,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let ins: Vec<wgpu::Buffer> = inputs
            .iter()
            .map(|col| {
                d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("input"),
                    contents: bytemuck::cast_slice(&col[..n]),
                    usage: wgpu::BufferUsages::STORAGE,
                })
            })
            .collect();
        let bytes = (n * 4) as u64;
        let out = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("output"),
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("staging"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }];
        for (i, b) in ins.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        entries.push(wgpu::BindGroupEntry {
            binding: ins.len() as u32 + 1,
            resource: out.as_entire_binding(),
        });
        let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(fail(e.to_string()));
        }
        let mut enc =
            d.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(label),
                timestamp_writes: None,
            });
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &group, &[]);
            pass.dispatch_workgroups((n as u32).div_ceil(64), 1, 1);
        }
        enc.copy_buffer_to_buffer(&out, 0, &staging, 0, bytes);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        d.poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| fail(e.to_string()))?;
        rx.recv()
            .map_err(|e| fail(e.to_string()))?
            .map_err(|e| fail(e.to_string()))?;
        let view = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| fail(e.to_string()))?;
        let result = bytemuck::cast_slice::<u8, f32>(&view).to_vec();
        drop(view);
        staging.unmap();
        Ok(result)
    }
}
