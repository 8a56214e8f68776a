//! One wgpu instance, adapter, device and queue, built once and shared (by the kernels, and
//! by burn's wgpu backend in the encoder issue: [`GpuContext::setup_parts`]).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;

use super::precision::{GpuPrecision, GramPrecision, Precision, Real};
use crate::error::{Error, Result};

/// Environment variable naming the adapter to use, as `--adapter` does.
pub const ADAPTER_ENV: &str = "BKDE_ADAPTER";

/// Longest a single submission may run before the run fails with a time-out (a hung or
/// lost device must give an error, not a hang). Kernels chunk their work far below this.
const SUBMISSION_TIMEOUT: Duration = Duration::from_secs(300);

/// How to pick and open the adapter.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter's name (`--adapter`, or [`ADAPTER_ENV`]).
    pub adapter: Option<String>,
    /// The precision of every kernel (`--gpu-precision`; `auto`: f64 where the adapter has
    /// it, else df64). `df64` on an adapter with f64 tests and benchmarks the path that GL,
    /// WebGPU and Metal adapters take.
    pub precision: GpuPrecision,
    /// Request the device with at most this many bytes per storage binding and buffer
    /// (to exercise chunking as on an adapter with small limits).
    pub max_buffer_bytes: Option<u64>,
    /// Skip software adapters (lavapipe, WARP, SwiftShader) unless one is named: what
    /// `--device auto` wants, since the CPU path beats a software rasteriser's compute.
    pub hardware_only: bool,
}

/// What the run summary and `metrics.json` say about the adapter.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    /// A software rasteriser (lavapipe, llvmpipe, SwiftShader, WARP): it runs on the CPU,
    /// slower than bkde's own CPU path.
    pub software: bool,
    pub driver: String,
    pub shader_f64: bool,
    /// The precision every kernel runs in (the request resolved on this adapter).
    pub precision: Precision,
    /// Whether the Gram reduction uses native f64 (else emulated double-f32).
    pub gram_f64: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_compute_invocations_per_workgroup: u32,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}, {}; kernels in {}, Gram sums in {}; max binding {} MiB, max workgroups/dim {})",
            self.name,
            self.backend,
            self.device_type,
            self.precision.real().wgsl(),
            if self.gram_f64 { "f64" } else { "double-f32" },
            self.max_storage_buffer_binding_size >> 20,
            self.max_compute_workgroups_per_dimension
        )
    }
}

/// The device, its queue, and the errors it reported since the last check.
pub struct GpuContext {
    instance: wgpu::Instance,
    adapter: wgpu::Adapter,
    device: wgpu::Device,
    queue: wgpu::Queue,
    summary: AdapterSummary,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.summary)
            .finish()
    }
}

/// Whether an adapter is a software rasteriser. GL drivers do not always report their type,
/// so llvmpipe on GL may say `Other`: the name tells.
pub fn is_software(info: &wgpu::AdapterInfo) -> bool {
    let name = info.name.to_lowercase();
    info.device_type == wgpu::DeviceType::Cpu
        || [
            "llvmpipe",
            "lavapipe",
            "softpipe",
            "swiftshader",
            "microsoft basic render",
        ]
        .iter()
        .any(|s| name.contains(s))
}

/// Sort key: hardware before software, then discrete, integrated, virtual, other; within
/// each, Vulkan / Metal / DX12 before GL (so lavapipe is preferred to llvmpipe on GL).
fn rank(info: &wgpu::AdapterInfo) -> (bool, u8, u8) {
    let device = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    // Prefer the native compute APIs over GL.
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    (is_software(info), device, backend)
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

impl GpuContext {
    /// Names of every adapter wgpu can see, best first.
    pub fn list_adapters() -> Vec<String> {
        let instance = new_instance();
        let mut infos: Vec<_> =
            pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
                .iter()
                .map(|a| a.get_info())
                .collect();
        infos.sort_by_key(rank);
        infos.iter().map(describe).collect()
    }

    /// Opens the best adapter (hardware before software, Vulkan/Metal/DX12 before GL), or
    /// the one whose name contains `opts.adapter` (else [`ADAPTER_ENV`]).
    pub fn new(opts: &GpuOptions) -> Result<Self> {
        let instance = new_instance();
        let wanted = opts
            .adapter
            .clone()
            .or_else(|| std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty()));
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        adapters.sort_by_key(|a| rank(&a.get_info()));
        let seen: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let adapter = match &wanted {
            Some(name) => {
                let needle = name.to_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&needle))
                    .ok_or_else(|| Error::NoAdapter {
                        wanted: Some(name.clone()),
                        available: seen.clone(),
                    })?
            }
            None => adapters
                .into_iter()
                .find(|a| !opts.hardware_only || !is_software(&a.get_info()))
                .ok_or_else(|| Error::NoAdapter {
                    wanted: None,
                    available: seen.clone(),
                })?,
        };
        let mut limits = adapter.limits();
        if let Some(cap) = opts.max_buffer_bytes {
            limits.max_storage_buffer_binding_size =
                limits.max_storage_buffer_binding_size.min(cap);
            limits.max_buffer_size = limits.max_buffer_size.min(cap);
        }
        // All the adapter's features, as cubecl requests them, so burn's wgpu backend can
        // share this device with its f16/f64 kernels.
        let features = adapter
            .features()
            .difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("bkde"),
            required_features: features,
            required_limits: limits,
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
            // SAFETY: as cubecl does for burn; bkde's own shaders use no experimental feature.
            experimental_features: unsafe { wgpu::ExperimentalFeatures::enabled() },
        }))
        .map_err(|e| {
            Error::Gpu(format!(
                "requesting a device on {}: {e}",
                describe(&adapter.get_info())
            ))
        })?;
        Self::from_parts(instance, adapter, device, queue, opts.precision)
    }

    /// Wraps an existing device (any adapter, any limits), its kernels in the precision
    /// `precision` resolves to there (an error for f64 on an adapter without it).
    pub fn from_parts(
        instance: wgpu::Instance,
        adapter: wgpu::Adapter,
        device: wgpu::Device,
        queue: wgpu::Queue,
        precision: GpuPrecision,
    ) -> Result<Self> {
        let info = adapter.get_info();
        let limits = device.limits();
        let shader_f64 = device.features().contains(wgpu::Features::SHADER_F64);
        let precision = Precision::resolve(precision, shader_f64, &describe(&info))?;
        let summary = AdapterSummary {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            software: is_software(&info),
            driver: format!("{} {}", info.driver, info.driver_info)
                .trim()
                .to_string(),
            shader_f64,
            precision,
            gram_f64: precision.gram(shader_f64) == GramPrecision::F64,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
        };
        let errors = Arc::new(Mutex::new(Vec::new()));
        let lost = Arc::new(Mutex::new(None));
        {
            let errors = errors.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                let text = match &e {
                    wgpu::Error::OutOfMemory { .. } => "out of GPU memory".to_string(),
                    wgpu::Error::Validation { description, .. }
                    | wgpu::Error::Internal { description, .. } => description.trim().to_string(),
                };
                if let Ok(mut v) = errors.lock() {
                    v.push(text);
                }
            }));
            let lost = lost.clone();
            device.set_device_lost_callback(move |reason, message| {
                if let Ok(mut l) = lost.lock() {
                    *l = Some(if message.is_empty() {
                        format!("{reason:?}")
                    } else {
                        format!("{reason:?}: {message}")
                    });
                }
            });
        }
        Ok(Self {
            instance,
            adapter,
            device,
            queue,
            summary,
            errors,
            lost,
        })
    }

    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }
    pub fn summary(&self) -> &AdapterSummary {
        &self.summary
    }
    pub fn limits(&self) -> wgpu::Limits {
        self.device.limits()
    }
    /// The precision every kernel on this context runs in.
    pub fn precision(&self) -> Precision {
        self.summary.precision
    }
    /// The kernels' scalar type.
    pub fn real(&self) -> Real {
        self.summary.precision.real()
    }

    /// Clones of the handles burn's `WgpuSetup` takes, to share this device.
    pub fn setup_parts(
        &self,
    ) -> (
        wgpu::Instance,
        wgpu::Adapter,
        wgpu::Device,
        wgpu::Queue,
        wgpu::Backend,
    ) {
        (
            self.instance.clone(),
            self.adapter.clone(),
            self.device.clone(),
            self.queue.clone(),
            self.adapter.get_info().backend,
        )
    }

    /// Fails with the first error the device reported since the last check, or if it is lost.
    pub fn check(&self) -> Result<()> {
        // Lets wgpu run pending callbacks (device lost) without blocking.
        let _ = self.device.poll(wgpu::PollType::Poll);
        if let Some(reason) = self.lost.lock().ok().and_then(|l| l.clone()) {
            return Err(Error::Gpu(format!("device lost ({reason})")));
        }
        let mut errors = self.errors.lock().map_err(|_| {
            Error::Internal("the GPU error log's lock is poisoned (a thread panicked)".into())
        })?;
        if errors.is_empty() {
            return Ok(());
        }
        let first = errors.remove(0);
        let more = errors.len();
        errors.clear();
        Err(Error::Gpu(if more == 0 {
            first
        } else {
            format!("{first} (and {more} more errors)")
        }))
    }

    /// Bytes one storage binding (and one buffer) may hold.
    pub fn max_binding_bytes(&self) -> u64 {
        let l = self.device.limits();
        l.max_storage_buffer_binding_size.min(l.max_buffer_size)
    }

    /// Fails with [`Error::OverLimit`] unless a binding of `bytes` fits.
    pub fn check_binding(&self, what: impl FnOnce() -> String, bytes: u64) -> Result<()> {
        let l = self.device.limits();
        for (name, limit) in [
            (
                "max_storage_buffer_binding_size",
                l.max_storage_buffer_binding_size,
            ),
            ("max_buffer_size", l.max_buffer_size),
        ] {
            if bytes > limit {
                return Err(Error::OverLimit {
                    what: format!("{} ({bytes} bytes)", what()),
                    size: bytes,
                    limit_name: name,
                    limit,
                });
            }
        }
        Ok(())
    }

    pub fn storage_buffer(&self, label: &str, bytes: u64, copy_src: bool) -> wgpu::Buffer {
        let mut usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        if copy_src {
            usage |= wgpu::BufferUsages::COPY_SRC;
        }
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            // wgpu rejects zero-sized bindings; 16 bytes keeps every binding valid.
            size: bytes.max(16).next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT),
            usage,
            mapped_at_creation: false,
        })
    }

    /// A read-only storage buffer holding `values` in `real` (at least one value's room).
    pub fn real_buffer(&self, label: &str, real: Real, values: &[f64]) -> Result<wgpu::Buffer> {
        let bytes = real.encode(values);
        self.check_binding(|| label.to_string(), bytes.len() as u64)?;
        let buf = self.storage_buffer(label, bytes.len() as u64, false);
        self.queue.write_buffer(&buf, 0, &bytes);
        Ok(buf)
    }

    /// A read-only storage buffer holding `words` (tables of integers).
    pub fn u32_buffer(&self, label: &str, words: &[u32]) -> Result<wgpu::Buffer> {
        let bytes: &[u8] = bytemuck::cast_slice(words);
        self.check_binding(|| label.to_string(), bytes.len() as u64)?;
        let buf = self.storage_buffer(label, bytes.len() as u64, false);
        self.queue.write_buffer(&buf, 0, bytes);
        Ok(buf)
    }

    /// Copies `count` values in `real` from the start of `src` to the host as f64 (after the
    /// commands in `encoder`, which run in the same submission).
    pub fn read_back_real(
        &self,
        encoder: wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        real: Real,
        count: usize,
    ) -> Result<Vec<f64>> {
        let bytes = self.read_back::<u8>(encoder, src, 0, count * real.bytes() as usize)?;
        Ok(real.decode(&bytes))
    }

    /// A uniform buffer holding `value`. Fails first if the device is lost or reported an
    /// error (kernels call this before any other work, so a lost device stops them here).
    pub fn uniform_buffer<T: bytemuck::Pod>(&self, label: &str, value: &T) -> Result<wgpu::Buffer> {
        self.check()?;
        let bytes = bytemuck::bytes_of(value);
        // Not `create_buffer_init`: its mapping panics on a lost device.
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (bytes.len() as u64).next_multiple_of(16),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.queue.write_buffer(&buf, 0, bytes);
        Ok(buf)
    }

    /// Submits, waits (with a time-out) and checks for device errors.
    pub fn submit(&self, encoder: wgpu::CommandEncoder) -> Result<()> {
        let index = self.queue.submit(Some(encoder.finish()));
        self.wait(Some(index))
    }

    fn wait(&self, index: Option<wgpu::SubmissionIndex>) -> Result<()> {
        let polled = self.device.poll(wgpu::PollType::Wait {
            submission_index: index,
            timeout: Some(SUBMISSION_TIMEOUT),
        });
        self.check()?;
        polled
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }

    /// Copies `count` values of `T` from `src` at byte `offset` to the host (after the
    /// commands in `encoder`, which run in the same submission).
    pub fn read_back<T: bytemuck::Pod>(
        &self,
        mut encoder: wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        offset: u64,
        count: usize,
    ) -> Result<Vec<T>> {
        let bytes = (count * std::mem::size_of::<T>()) as u64;
        if bytes == 0 {
            self.submit(encoder)?;
            return Ok(Vec::new());
        }
        let padded = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bkde read-back"),
            size: padded,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        encoder.copy_buffer_to_buffer(src, offset, &staging, 0, padded);
        self.submit(encoder)?;
        let slice = staging.slice(..);
        let mapped: Arc<Mutex<Option<std::result::Result<(), wgpu::BufferAsyncError>>>> =
            Arc::new(Mutex::new(None));
        {
            let mapped = mapped.clone();
            slice.map_async(wgpu::MapMode::Read, move |r| {
                if let Ok(mut m) = mapped.lock() {
                    *m = Some(r);
                }
            });
        }
        // Another thread's poll may be the one that runs our callback, a moment after our
        // own wait returns: wait until it has run (or the time-out).
        let waited = std::time::Instant::now();
        loop {
            self.wait(None)?;
            match mapped.lock().ok().and_then(|mut m| m.take()) {
                Some(Ok(())) => break,
                Some(Err(e)) => {
                    return Err(Error::Gpu(format!("mapping the read-back buffer: {e}")))
                }
                None if waited.elapsed() > SUBMISSION_TIMEOUT => {
                    return Err(Error::Internal(
                        "the read-back buffer was never mapped".into(),
                    ))
                }
                None => std::thread::yield_now(),
            }
        }
        let out = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Gpu(format!("reading the mapped buffer: {e}")))?;
            bytemuck::cast_slice::<u8, T>(&view[..bytes as usize]).to_vec()
        };
        staging.unmap();
        Ok(out)
    }

    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Workgroup grid for `groups` 1-D workgroups: x up to the per-dimension limit, the rest
    /// in y (kernels index with `flat_index`).
    pub fn grid(&self, groups: u64) -> Result<(u32, u32)> {
        let max = self.device.limits().max_compute_workgroups_per_dimension as u64;
        if groups <= max {
            return Ok((groups.max(1) as u32, 1));
        }
        let y = groups.div_ceil(max);
        if y > max {
            return Err(Error::OverLimit {
                what: format!("a dispatch of {groups} workgroups"),
                size: groups,
                limit_name: "max_compute_workgroups_per_dimension (squared)",
                limit: max * max,
            });
        }
        Ok((groups.div_ceil(y) as u32, y as u32))
    }
}

fn new_instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    wgpu::Instance::new(desc)
}
