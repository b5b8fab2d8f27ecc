//! The GPU context: adapter choice, device with the features otdrive uses, and buffer accounting.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use super::coop::{self, CoopMode, CoopShape, COOP_ENV};
use super::pipeline::{DiskCache, PipelineCache, PIPELINE_CACHE_ENV};
use crate::error::{Error, Result};

/// Environment variable that picks an adapter by a substring of its name.
pub const ADAPTER_ENV: &str = "OTDRIVE_ADAPTER";

/// A wgpu device chosen for otdrive, with the optional features it could turn on.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    /// The limits requested from the adapter: its real ones, not wgpu's defaults.
    pub limits: wgpu::Limits,
    /// Features enabled on the device.
    pub features: wgpu::Features,
    /// The adapter's cooperative-matrix configurations (empty where it offers none).
    pub coop_configs: Vec<wgpu::CooperativeMatrixProperties>,
    /// The tile the GEMMs run on cooperative matrices with; `None`: the plain kernels.
    pub coop: Option<CoopShape>,
    /// Why `coop` is what it is, for `otdrive info`.
    pub coop_reason: String,
    /// Compiled pipelines, shared by every plan on this context.
    pub pipelines: PipelineCache,
    buffers_created: AtomicUsize,
    bytes_created: AtomicU64,
    largest_buffer: AtomicU64,
    /// Why the device was lost, once it is (set by wgpu's device-lost callback).
    lost: Arc<Mutex<Option<String>>>,
}

/// (major, minor) after "Mesa " in a driver-info string.
fn mesa_version(driver_info: &str) -> Option<(u32, u32)> {
    let rest = &driver_info[driver_info.find("Mesa ")? + 5..];
    let mut parts = rest.split(|c: char| !c.is_ascii_digit());
    let major = parts.next()?.parse().ok()?;
    let minor = parts.next()?.parse().ok()?;
    Some((major, minor))
}

/// Ranks adapter types: discrete first, CPU last.
fn performance_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 1,
        wgpu::DeviceType::Other => 0,
    }
}

impl GpuContext {
    /// Picks the adapter and creates the device.
    ///
    /// `WGPU_BACKEND` restricts the backends (wgpu's own variable). `OTDRIVE_ADAPTER`, when
    /// set, picks the first adapter whose name contains it (case-insensitive); otherwise the
    /// highest-performance adapter wins.
    pub fn new() -> Result<Self> {
        let filter = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty());
        pollster::block_on(Self::create(filter.as_deref()))
    }

    /// [`GpuContext::new`] with the adapter picked by `filter` (a substring of its name,
    /// case-insensitive) instead of `OTDRIVE_ADAPTER`; `None`: the best adapter.
    pub fn with_adapter(filter: Option<&str>) -> Result<Self> {
        pollster::block_on(Self::create(filter.filter(|s| !s.is_empty())))
    }

    async fn create(filter: Option<&str>) -> Result<Self> {
        let desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        let backends = desc.backends;
        let instance = wgpu::Instance::new(desc);
        let adapters = instance.enumerate_adapters(backends).await;
        let names: Vec<String> = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?})", i.name, i.backend)
            })
            .collect();
        let adapter = match filter {
            Some(f) => {
                let needle = f.to_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&needle))
                    .ok_or_else(|| {
                        Error::NoAdapter(format!(
                            "{ADAPTER_ENV}={f:?} matches none of the adapters: [{}]",
                            names.join(", ")
                        ))
                    })?
            }
            None => adapters
                .into_iter()
                .max_by_key(|a| performance_rank(a.get_info().device_type))
                .ok_or_else(|| {
                    Error::NoAdapter(
                        "no adapter found (is a Vulkan, Metal or DX12 driver installed? \
                         on Debian: apt-get install mesa-vulkan-drivers libvulkan1)"
                            .into(),
                    )
                })?,
        };
        let info = adapter.get_info();
        let offered = adapter.features();
        if !offered.contains(wgpu::Features::SHADER_F16) {
            return Err(Error::MissingFeature {
                adapter: info.name,
                feature: "SHADER_F16",
                why: "weights and activations are stored as f16",
            });
        }
        let cache_dir = std::env::var_os(PIPELINE_CACHE_ENV).filter(|d| !d.is_empty());
        let mut optional = wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY;
        if cache_dir.is_some() {
            optional |= wgpu::Features::PIPELINE_CACHE;
        }
        let mut features = wgpu::Features::SHADER_F16 | (offered & optional);
        let mode = CoopMode::from_env()?;
        let coop_feature = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
        let coop_configs = if offered.contains(coop_feature) {
            adapter.cooperative_matrix_properties()
        } else {
            Vec::new()
        };
        let chosen = coop::choose(
            &coop_configs,
            features.contains(wgpu::Features::SUBGROUP),
            (info.subgroup_min_size, info.subgroup_max_size),
        );
        let (coop, coop_reason) = match (mode, chosen) {
            (CoopMode::Off, _) => (None, format!("plain kernels ({COOP_ENV}=off)")),
            (_, Ok(shape)) => (
                Some(shape),
                format!(
                    "cooperative GEMM, {0}x{0} f16->f32 tiles, subgroup {1}",
                    shape.size, shape.subgroup
                ),
            ),
            (CoopMode::Auto, Err(why)) => (None, format!("plain kernels: {why}")),
            (CoopMode::On, Err(why)) => {
                return Err(Error::Gpu(format!(
                    "{COOP_ENV}=on, but adapter `{}` has no usable cooperative matrices: {why}",
                    info.name
                )))
            }
        };
        // Requested whenever offered, unless switched off: it also turns on the Vulkan
        // memory model, which is why every workgroup hand-off has an explicit barrier.
        let experimental = if mode != CoopMode::Off && offered.contains(coop_feature) {
            features |= coop_feature;
            // SAFETY: the feature is experimental in wgpu 30; the kernels that use it are
            // tested against the CPU reference on an adapter that has it (Mesa 26's
            // lavapipe) and are only selected where `coop::choose` accepted the adapter.
            unsafe { wgpu::ExperimentalFeatures::enabled() }
        } else {
            wgpu::ExperimentalFeatures::disabled()
        };
        let limits = adapter.limits();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("otdrive"),
                required_features: features,
                required_limits: limits.clone(),
                experimental_features: experimental,
                ..Default::default()
            })
            .await
            .map_err(|e| Error::Gpu(format!("request_device on `{}`: {e}", info.name)))?;
        let lost = Arc::new(Mutex::new(None));
        let sink = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            // A poisoned lock only means another thread panicked while holding it.
            let mut l = sink.lock().unwrap_or_else(|p| p.into_inner());
            *l = Some(format!("{reason:?}: {message}"));
        });
        let disk =
            cache_dir.and_then(|d| DiskCache::open(&device, &info, std::path::Path::new(&d)));
        Ok(GpuContext {
            device,
            queue,
            info,
            limits,
            features,
            coop_configs,
            coop,
            coop_reason,
            pipelines: PipelineCache::new(disk),
            buffers_created: AtomicUsize::new(0),
            bytes_created: AtomicU64::new(0),
            largest_buffer: AtomicU64::new(0),
            lost,
        })
    }

    /// Why the device was lost, if it was: nothing on this context works after that; build
    /// a new context (and engines on it).
    pub fn lost(&self) -> Option<String> {
        self.lost.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn lost_error(&self) -> Option<Error> {
        self.lost().map(|why| Error::DeviceLost {
            adapter: self.info.name.clone(),
            why,
        })
    }

    /// Whether the device can record GPU timestamps.
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// The Mesa release of the driver (major, minor), from its driver info ("Mesa 22.3.6
    /// (LLVM 15.0.6)"); `None` for other drivers. Kernel choices keyed on a measured driver
    /// behaviour read it, and say which.
    pub fn mesa_version(&self) -> Option<(u32, u32)> {
        mesa_version(&self.info.driver_info)
    }

    /// Whether kernels that read f16 in bulk should read it two to a u32 word and decode
    /// it (`ops::reads::Reads::F16Words`): on CPU adapters. lavapipe loads a storage buffer
    /// one component per invocation at a time, so the loads halve and the decode costs
    /// less: the deformable attention ran 1.9 times as fast on Mesa 22.3 and 1.2 times
    /// on Mesa 26 (`cargo bench --bench kernels deform`). GPUs convert f16 as they
    /// load, and keep f16 reads.
    pub fn packs_f16_loads(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether a kernel may trade workgroups for a dispatch saved: on CPU adapters, whose
    /// few cores take the workgroups one after another however many there are, and
    /// where each dispatch saved is host time saved (some 1.8 µs to encode on Mesa
    /// 22.3's lavapipe). A GPU runs its workgroups side by side, so a kernel with a
    /// quarter of them (`ops::matmul::OutNorm`'s tiles kernel) could take up to four
    /// times as long there; that is unmeasured, so GPUs keep the dispatch.
    pub fn runs_workgroups_serially(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether subgroup builtins may be used in shaders.
    pub fn has_subgroups(&self) -> bool {
        self.features.contains(wgpu::Features::SUBGROUP)
    }

    /// Creates a buffer and counts it; every otdrive buffer goes through here.
    pub fn create_buffer(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
        // Storage bindings must be a multiple of 4 bytes; round up so f16 tensors of odd
        // length can still be bound whole.
        let size = size.max(4).div_ceil(4) * 4;
        self.buffers_created.fetch_add(1, Ordering::Relaxed);
        self.bytes_created.fetch_add(size, Ordering::Relaxed);
        self.largest_buffer.fetch_max(size, Ordering::Relaxed);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        })
    }

    /// How many buffers this context has created so far.
    pub fn buffers_created(&self) -> usize {
        self.buffers_created.load(Ordering::Relaxed)
    }

    /// Total bytes of the buffers this context has created so far.
    pub fn bytes_created(&self) -> u64 {
        self.bytes_created.load(Ordering::Relaxed)
    }

    /// Size in bytes of the largest buffer this context has created so far.
    pub fn largest_buffer(&self) -> u64 {
        self.largest_buffer.load(Ordering::Relaxed)
    }

    /// Runs `f` inside a validation error scope and turns any wgpu error into [`Error::Gpu`].
    /// A lost device is [`Error::DeviceLost`], before or after `f`.
    pub fn checked<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        if let Some(e) = self.lost_error() {
            return Err(e);
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let error = pollster::block_on(scope.pop());
        if let Some(e) = self.lost_error() {
            return Err(e);
        }
        match error {
            None => Ok(value),
            Some(e) => Err(Error::Gpu(format!("{what}: {e}"))),
        }
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        let r = self.device.poll(wgpu::PollType::wait_indefinitely());
        if let Some(e) = self.lost_error() {
            return Err(e);
        }
        r.map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }

    /// Blocks until the submission `index` (and all before it) is done, leaving later
    /// ones running.
    pub fn wait_for(&self, index: wgpu::SubmissionIndex) -> Result<()> {
        let r = self.device.poll(wgpu::PollType::Wait {
            submission_index: Some(index),
            timeout: None,
        });
        match r {
            Ok(_) => self.lost_error().map_or(Ok(()), Err),
            // A submission that failed (on a destroyed device, say) has no index to wait
            // for: wait for everything, which reports a lost device as such.
            Err(e) => {
                self.wait()?;
                Err(Error::Gpu(format!("waiting for the device: {e}")))
            }
        }
    }

    /// The largest buffer a dispatch can bind whole here: the smaller of the adapter's
    /// storage-binding and buffer limits.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// A human-readable report of the adapter, driver, backend, features and key limits.
    pub fn describe(&self) -> String {
        let i = &self.info;
        let l = &self.limits;
        let yes_no = |b: bool| if b { "yes" } else { "no" };
        let mut s = String::new();
        s += &format!("adapter:   {} ({:?})\n", i.name, i.device_type);
        s += &format!("driver:    {} {}\n", i.driver, i.driver_info);
        s += &format!("backend:   {:?}\n", i.backend);
        s += "features:  SHADER_F16 yes\n";
        s += &format!(
            "           SUBGROUP {} (sizes {}..{})\n",
            yes_no(self.has_subgroups()),
            i.subgroup_min_size,
            i.subgroup_max_size
        );
        s += &format!(
            "           TIMESTAMP_QUERY {}\n",
            yes_no(self.has_timestamps())
        );
        for p in &self.coop_configs {
            s += &format!("           {}\n", coop::describe(p));
        }
        s += &format!("path:      {}\n", self.coop_reason);
        let cache = match self.pipelines.disk() {
            Some(d) => d.path.display().to_string(),
            None if std::env::var_os(PIPELINE_CACHE_ENV).is_some() => {
                "off (the backend has no PIPELINE_CACHE)".into()
            }
            None => format!("off ({PIPELINE_CACHE_ENV} unset)"),
        };
        s += &format!("pipeline cache: {cache}\n");
        s += "limits:\n";
        let limits = [
            (
                "max_storage_buffer_binding_size",
                l.max_storage_buffer_binding_size,
            ),
            ("max_buffer_size", l.max_buffer_size),
            (
                "max_storage_buffers_per_shader_stage",
                l.max_storage_buffers_per_shader_stage as u64,
            ),
            (
                "max_compute_workgroup_storage_size",
                l.max_compute_workgroup_storage_size as u64,
            ),
            (
                "max_compute_invocations_per_workgroup",
                l.max_compute_invocations_per_workgroup as u64,
            ),
            (
                "max_compute_workgroups_per_dimension",
                l.max_compute_workgroups_per_dimension as u64,
            ),
        ];
        for (name, value) in limits {
            s += &format!("  {name:<38} {value}\n");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::mesa_version;

    #[test]
    fn mesa_version_reads_the_release_from_driver_info() {
        assert_eq!(mesa_version("Mesa 22.3.6 (LLVM 15.0.6)"), Some((22, 3)));
        assert_eq!(mesa_version("Mesa 26.1.0-devel"), Some((26, 1)));
        assert_eq!(mesa_version("560.35.03"), None);
        assert_eq!(mesa_version("Mesa "), None);
    }
}
