//! Compute pipelines, cached by (shader variant, binding signature) in memory and, where
//! the backend has `Features::PIPELINE_CACHE` and `OTDRIVE_PIPELINE_CACHE` names a
//! folder, the driver's compiled code on disk between runs (written when a plan is built).

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use super::context::GpuContext;
use super::shader::ShaderSource;
use crate::error::Result;

/// How a dispatch uses one binding slot; slot i is `@binding(i)` of group 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BindKind {
    /// `var<storage, read>`
    Read,
    /// `var<storage, read_write>`
    Write,
    /// `var<uniform>`
    Uniform,
    /// A `var<storage, read>` slot the variant never reads: left out of the layout and
    /// the bind group, its declaration made module-private ([`super::shader::unbind`]),
    /// so each dispatch binds and tracks one buffer fewer.
    Unused,
}

/// A compiled pipeline and the bind group layout its dispatches use.
pub struct Pipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

/// A pipeline's identity: the shader variant and how each binding slot is used.
type PipelineKey = (ShaderSource, Vec<BindKind>);

/// Environment variable naming the folder of the on-disk pipeline cache (off if unset).
pub const PIPELINE_CACHE_ENV: &str = "OTDRIVE_PIPELINE_CACHE";

/// The driver's pipeline cache and the file it is kept in between runs.
pub struct DiskCache {
    cache: wgpu::PipelineCache,
    pub path: std::path::PathBuf,
    /// Pipelines compiled since the file was read or last written.
    fresh: AtomicUsize,
}

impl DiskCache {
    /// Opens the cache file of adapter `info` in `dir` (a missing or stale file starts
    /// an empty cache); `None` where the device lacks `PIPELINE_CACHE` or the backend
    /// has no cache key.
    pub fn open(
        device: &wgpu::Device,
        info: &wgpu::AdapterInfo,
        dir: &std::path::Path,
    ) -> Option<Self> {
        if !device.features().contains(wgpu::Features::PIPELINE_CACHE) {
            return None;
        }
        let key = wgpu::util::pipeline_cache_key(info)?;
        let path = dir.join(format!("{key}.bin"));
        let data = std::fs::read(&path).ok();
        // SAFETY: `data` is what `get_data` wrote for an adapter of the same cache key;
        // with `fallback`, data the driver does not accept gives an empty cache.
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("otdrive"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        Some(DiskCache {
            cache,
            path,
            fresh: AtomicUsize::new(0),
        })
    }
}

/// Pipelines shared by every plan on one context.
#[derive(Default)]
pub struct PipelineCache {
    map: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
    disk: Option<DiskCache>,
}

impl PipelineCache {
    pub fn new(disk: Option<DiskCache>) -> Self {
        PipelineCache {
            map: Mutex::default(),
            disk,
        }
    }

    /// The on-disk cache, where there is one.
    pub fn disk(&self) -> Option<&DiskCache> {
        self.disk.as_ref()
    }

    /// Writes the driver's cache to its file if pipelines were compiled since it was
    /// read (atomically: a temporary file renamed into place); `Ok(false)` if there was
    /// nothing to write.
    pub fn save(&self) -> Result<bool> {
        let Some(d) = &self.disk else {
            return Ok(false);
        };
        if d.fresh.swap(0, Ordering::Relaxed) == 0 {
            return Ok(false);
        }
        let Some(data) = d.cache.get_data() else {
            return Ok(false);
        };
        if let Some(dir) = d.path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| crate::Error::Io(format!("pipeline cache: {}: {e}", dir.display())))?;
        }
        crate::io::write_atomic(&d.path, &data)?;
        Ok(true)
    }

    /// Returns the pipeline for `src` with bindings `kinds`, compiling it on first use.
    pub fn get(
        &self,
        ctx: &GpuContext,
        src: &ShaderSource,
        kinds: &[BindKind],
    ) -> Result<Arc<Pipeline>> {
        let key = (src.clone(), kinds.to_vec());
        // The lock only guards the map; a poisoned lock means a panic elsewhere already.
        if let Some(p) = self.map.lock().expect("pipeline cache lock").get(&key) {
            return Ok(p.clone());
        }
        src.validate()?;
        let unused: Vec<usize> = (0..kinds.len())
            .filter(|&i| kinds[i] == BindKind::Unused)
            .collect();
        let text = super::shader::unbind(&src.render(), &unused).map_err(|message| {
            crate::Error::Shader {
                name: src.name.into(),
                message,
            }
        })?;
        let disk = self.disk.as_ref();
        let pipeline = Arc::new(ctx.checked(&format!("compiling `{}`", src.name), || {
            build(ctx, src, text, kinds, disk.map(|d| &d.cache))
        })?);
        if let Some(d) = disk {
            d.fresh.fetch_add(1, Ordering::Relaxed);
        }
        self.map
            .lock()
            .expect("pipeline cache lock")
            .insert(key, pipeline.clone());
        Ok(pipeline)
    }

    /// Number of distinct pipelines compiled so far.
    pub fn len(&self) -> usize {
        self.map.lock().expect("pipeline cache lock").len()
    }

    /// Whether no pipeline has been compiled yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Compiles `text` (`src` rendered, unused slots unbound) with `kinds`' layout.
fn build(
    ctx: &GpuContext,
    src: &ShaderSource,
    text: String,
    kinds: &[BindKind],
    cache: Option<&wgpu::PipelineCache>,
) -> Pipeline {
    let entries: Vec<wgpu::BindGroupLayoutEntry> = kinds
        .iter()
        .enumerate()
        .filter_map(|(i, k)| {
            let ty = match k {
                BindKind::Uniform => wgpu::BufferBindingType::Uniform,
                BindKind::Read => wgpu::BufferBindingType::Storage { read_only: true },
                BindKind::Write => wgpu::BufferBindingType::Storage { read_only: false },
                BindKind::Unused => return None,
            };
            Some(wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
        })
        .collect();
    let device = &ctx.device;
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(src.name),
        entries: &entries,
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(src.name),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(src.name),
        source: wgpu::ShaderSource::Wgsl(text.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(src.name),
        layout: Some(&pipeline_layout),
        module: &module,
        entry_point: Some(src.entry),
        compilation_options: Default::default(),
        cache,
    });
    Pipeline { pipeline, layout }
}
