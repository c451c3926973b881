//! Adapter, device, queue and the little device plumbing every kernel needs.

use wgpu::util::DeviceExt;

use crate::error::{Error, Result};

/// One dispatch of [`GpuContext::dispatch`].
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    pub pipeline: &'a wgpu::ComputePipeline,
    pub bindings: &'a [(u32, &'a wgpu::Buffer)],
    pub groups: [u32; 3],
}

/// Packs 8-bit pixels four to a u32 (little-endian), the tail padded with zeros: the layout
/// every image shader reads.
pub fn pack_pixels(data: &[u8]) -> Vec<u32> {
    data.chunks(4)
        .map(|c| {
            c.iter()
                .enumerate()
                .fold(0u32, |w, (i, &b)| w | (b as u32) << (8 * i))
        })
        .collect()
}

/// The GPU every kernel runs on.
#[derive(Debug)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// Submissions made through this context (every kernel submits through it).
    submitted: std::sync::atomic::AtomicU64,
}

impl GpuContext {
    /// The default adapter (high performance), or an error naming why there is none.
    pub fn new() -> Result<Self> {
        pollster::block_on(Self::new_async(None))
    }

    /// The default adapter with its storage binding and buffer sizes held to at most
    /// `max_bytes` (the device behaves as a smaller GPU would: every kernel's size checks
    /// read [`GpuContext::limits`]). For tests of what a kernel does past the limit on
    /// any adapter, and for running as a smaller target would.
    pub fn with_binding_limit(max_bytes: u32) -> Result<Self> {
        pollster::block_on(Self::new_async(Some(max_bytes)))
    }

    async fn new_async(binding_cap: Option<u32>) -> Result<Self> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        // No validation layers: they are a debugging aid, absent on most machines.
        desc.flags = wgpu::InstanceFlags::VALIDATION_INDIRECT_CALL;
        let instance = wgpu::Instance::new(desc);
        let adapter = instance
            .request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                ..Default::default()
            })
            .await
            .map_err(|e| Error::Gpu(format!("no GPU adapter found ({e}); install a Vulkan driver (mesa-vulkan-drivers) or use --backend cpu")))?;
        let adapter_info = adapter.get_info();
        let mut limits = adapter.limits();
        if let Some(cap) = binding_cap {
            limits.max_storage_buffer_binding_size =
                limits.max_storage_buffer_binding_size.min(cap as u64);
            limits.max_buffer_size = limits.max_buffer_size.min(cap as u64);
        }
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("sonocal"),
                required_features: wgpu::Features::empty(),
                required_limits: limits.clone(),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| {
                Error::Gpu(format!(
                    "{}: cannot open the device: {e}",
                    adapter_info.name
                ))
            })?;
        Ok(GpuContext {
            device,
            queue,
            adapter_info,
            limits,
            submitted: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// How many submissions went to the queue through this context so far (what the
    /// README's "one submission per …" claims are tested against).
    pub fn submissions(&self) -> u64 {
        self.submitted.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Submits recorded work, counted.
    pub fn submit(&self, enc: wgpu::CommandEncoder) {
        self.submitted
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.queue.submit([enc.finish()]);
    }

    /// "name (backend, device type)".
    pub fn describe(&self) -> String {
        let i = &self.adapter_info;
        format!("{} ({:?}, {:?})", i.name, i.backend, i.device_type)
    }

    /// Compiles a WGSL module, turning a validation error into an error that names the
    /// shader (wgpu reports the line and column in its message).
    pub fn shader(&self, name: &str, source: &str) -> Result<wgpu::ShaderModule> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("shaders/{name}: {e}")));
        }
        Ok(module)
    }

    /// A compute pipeline with the layout derived from the entry point.
    pub fn pipeline(
        &self,
        module: &wgpu::ShaderModule,
        name: &str,
        entry: &str,
    ) -> Result<wgpu::ComputePipeline> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let p = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("shaders/{name} entry {entry}: {e}")));
        }
        Ok(p)
    }

    /// A buffer holding `bytes` (`usage`: `UNIFORM` or `STORAGE`).
    pub fn upload(&self, label: &str, bytes: &[u8], usage: wgpu::BufferUsages) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
    }

    /// A zero-filled storage buffer of `size` bytes that can be read back (`copy_src`) or not.
    pub fn scratch(&self, label: &str, size: u64, copy_src: bool) -> wgpu::Buffer {
        let mut usage = wgpu::BufferUsages::STORAGE;
        if copy_src {
            usage |= wgpu::BufferUsages::COPY_SRC;
        }
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        })
    }

    /// Records the steps — each a pipeline, its `(binding, buffer)` pairs in group 0, and
    /// its workgroup counts — in one compute pass, in order, on `enc`.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder, label: &str, steps: &[Step<'_>]) {
        let binds: Vec<wgpu::BindGroup> = steps
            .iter()
            .map(|st| {
                let entries: Vec<wgpu::BindGroupEntry> = st
                    .bindings
                    .iter()
                    .map(|&(binding, buf)| wgpu::BindGroupEntry {
                        binding,
                        resource: buf.as_entire_binding(),
                    })
                    .collect();
                self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(label),
                    layout: &st.pipeline.get_bind_group_layout(0),
                    entries: &entries,
                })
            })
            .collect();
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(label),
            timestamp_writes: None,
        });
        for (st, bind) in steps.iter().zip(&binds) {
            pass.set_pipeline(st.pipeline);
            pass.set_bind_group(0, bind, &[]);
            pass.dispatch_workgroups(st.groups[0], st.groups[1], st.groups[2]);
        }
    }

    /// A command encoder.
    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// [`GpuContext::encode`]s the steps and submits them.
    pub fn dispatch(&self, label: &str, steps: &[Step<'_>]) {
        let mut enc = self.encoder(label);
        self.encode(&mut enc, label, steps);
        self.submit(enc);
    }

    /// [`GpuContext::read_back`] of `count` values of `T`.
    pub fn read<T: bytemuck::Pod>(
        &self,
        label: &str,
        src: &wgpu::Buffer,
        count: usize,
    ) -> Result<Vec<T>> {
        let raw = self.read_back(src, (count * std::mem::size_of::<T>()) as u64)?;
        Ok(bytemuck::try_cast_slice::<u8, T>(&raw)
            .map_err(|e| Error::Gpu(format!("{label}: {e}")))?
            .to_vec())
    }

    /// A buffer the host can map to read what a submission copied into it.
    pub fn staging(&self, size: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Copies `size` bytes of `src` back to the host (one submission, one wait).
    pub fn read_back(&self, src: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let staging = self.staging(size);
        self.submit_and_read(self.encoder("readback"), src, &staging, size)
    }

    /// Appends a copy of `size` bytes of `src` into `staging` to `enc`, submits it,
    /// waits, and returns the bytes: the whole recorded work in one submission.
    pub fn submit_and_read(
        &self,
        mut enc: wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        staging: &wgpu::Buffer,
        size: u64,
    ) -> Result<Vec<u8>> {
        enc.copy_buffer_to_buffer(src, 0, staging, 0, size);
        self.submit_and_map(enc, staging, size)
    }

    /// Submits `enc` (which has copied its results into `staging`) and returns the first
    /// `size` bytes of `staging` once the work is done.
    pub fn submit_and_map(
        &self,
        enc: wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
        size: u64,
    ) -> Result<Vec<u8>> {
        self.submit(enc);
        self.map_read(staging, size)
    }

    /// Waits for the submitted work and returns the first `size` bytes of `staging`.
    pub fn map_read(&self, staging: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let slice = staging.slice(..size);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::Gpu(format!("reading results back: {e}"))),
            Err(_) => {
                return Err(Error::Gpu(
                    "reading results back: the map callback never ran".into(),
                ))
            }
        }
        let bytes = slice
            .get_mapped_range()
            .map_err(|e| Error::Gpu(format!("reading results back: {e}")))?
            .to_vec();
        staging.unmap();
        Ok(bytes)
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }
}
