//! The GPU context (wgpu, headless, compute only). `--backend auto` uses an adapter when one
//! exists and says which (on a machine without a GPU, Mesa's lavapipe gives a software Vulkan
//! adapter); `cpu` never opens one; `gpu` requires one. Stages reach it through
//! `StageCtx::gpu()` and fall back to their CPU path when it is `None`.
//!
//! Stages on the device side work on the store's device mirrors ([`crate::residency`]);
//! this module gives them compiled kernels (cached per label), bind groups, batched
//! dispatches and batched read-backs. Validation errors become [`GpuError`]s, not panics.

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
    /// `--backend gpu` in a build without the `gpu` feature.
    #[error("--backend gpu: this icemelt was built without its gpu feature (a plain `cargo build --release` has it); use --backend cpu or auto")]
    NotBuilt,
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
#[cfg(feature = "gpu")]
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

#[cfg(feature = "gpu")]
impl Gpu {
    /// Adapter name and backend, for reports.
    pub fn adapter_name(&self) -> &str {
        &self.adapter
    }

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
        // The adapter's own limits (kernels bind more than WebGPU's default 8 storage buffers).
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("icemelt"),
            required_limits: adapter.limits(),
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

    /// The compute pipeline of `wgsl`'s entry point `entry`, compiled once per `label`.
    pub fn pipeline(
        &self,
        label: &str,
        wgsl: &str,
        entry: &str,
    ) -> Result<wgpu::ComputePipeline, GpuError> {
        let key = format!("{label}::{entry}");
        let mut cache = self.pipelines.lock().expect("kernel cache");
        if let Some(p) = cache.get(&key) {
            return Ok(p.clone());
        }
        let d = &self.device;
        let scope = d.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(wgsl.into()),
        });
        let p = d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&key),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Kernel {
                kernel: key,
                reason: e.to_string(),
            });
        }
        cache.insert(key, p.clone());
        Ok(p)
    }

    /// A bind group for group 0 of `pipeline` from (binding number, resource) pairs: exactly
    /// the bindings its entry point uses (an implicit layout holds no others).
    pub fn bind(
        &self,
        label: &str,
        pipeline: &wgpu::ComputePipeline,
        resources: &[(u32, wgpu::BindingResource<'_>)],
    ) -> Result<wgpu::BindGroup, GpuError> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let entries: Vec<wgpu::BindGroupEntry<'_>> = resources
            .iter()
            .map(|(i, r)| wgpu::BindGroupEntry {
                binding: *i,
                resource: r.clone(),
            })
            .collect();
        let group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        match pollster::block_on(scope.pop()) {
            Some(e) => Err(GpuError::Kernel {
                kernel: label.to_string(),
                reason: e.to_string(),
            }),
            None => Ok(group),
        }
    }

    /// Records the dispatches in one compute pass, in order, and submits them.
    pub fn dispatch(
        &self,
        label: &str,
        passes: &[(&wgpu::ComputePipeline, &wgpu::BindGroup, u32)],
    ) -> Result<(), GpuError> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(label),
                timestamp_writes: None,
            });
            for (pipeline, group, workgroups) in passes {
                if *workgroups == 0 {
                    continue;
                }
                pass.set_pipeline(pipeline);
                pass.set_bind_group(0, Some(*group), &[]);
                pass.dispatch_workgroups(*workgroups, 1, 1);
            }
        }
        self.queue.submit([enc.finish()]);
        match pollster::block_on(scope.pop()) {
            Some(e) => Err(GpuError::Kernel {
                kernel: label.to_string(),
                reason: e.to_string(),
            }),
            None => Ok(()),
        }
    }

    /// A storage buffer of `bytes` (at least 16), usable as a copy source and destination.
    pub fn storage(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).div_ceil(4) * 4,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    /// A buffer holding `data` (padded to 16 bytes) with `usage` (and copy source and
    /// destination).
    pub fn buffer_with(&self, label: &str, data: &[u8], usage: wgpu::BufferUsages) -> wgpu::Buffer {
        use wgpu::util::DeviceExt;
        let mut padded = data.to_vec();
        padded.resize(data.len().div_ceil(16).max(1) * 16, 0);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &padded,
                usage: usage | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            })
    }

    /// Copies the first `bytes` of each buffer back to the host, all in one submission.
    pub fn read_back(&self, buffers: &[(&wgpu::Buffer, u64)]) -> Result<Vec<Vec<u8>>, GpuError> {
        let fail = |reason: String| GpuError::Kernel {
            kernel: "read-back".into(),
            reason,
        };
        let sizes: Vec<u64> = buffers.iter().map(|(_, b)| b.div_ceil(4) * 4).collect();
        let total: u64 = sizes.iter().sum();
        if total == 0 {
            return Ok(buffers.iter().map(|_| vec![]).collect());
        }
        let d = &self.device;
        let staging = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read-back"),
            size: total,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("read-back"),
        });
        let mut at = 0;
        for ((b, _), &size) in buffers.iter().zip(&sizes) {
            if size > 0 {
                enc.copy_buffer_to_buffer(b, 0, &staging, at, size);
            }
            at += size;
        }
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
        let mut out = Vec::with_capacity(buffers.len());
        let mut at = 0usize;
        for ((_, bytes), &size) in buffers.iter().zip(&sizes) {
            out.push(view[at..at + *bytes as usize].to_vec());
            at += size as usize;
        }
        drop(view);
        staging.unmap();
        Ok(out)
    }
}

/// Built without the `gpu` feature: no device exists, `auto` and `cpu` run on the CPU and
/// `gpu` is refused.
#[cfg(not(feature = "gpu"))]
#[derive(Debug)]
pub enum Gpu {}

#[cfg(not(feature = "gpu"))]
impl Gpu {
    /// `None` for `auto` and `cpu`; `gpu` is an error saying how to build with the GPU.
    pub fn open(backend: Backend) -> Result<Option<Gpu>, GpuError> {
        match backend {
            Backend::Gpu => Err(GpuError::NotBuilt),
            Backend::Auto | Backend::Cpu => Ok(None),
        }
    }

    /// Never called: there is no device.
    pub fn adapter_name(&self) -> &str {
        match *self {}
    }
}

/// Workgroups of `size` invocations covering `n` items.
pub fn groups(n: usize, size: u32) -> u32 {
    (n as u32).div_ceil(size)
}
