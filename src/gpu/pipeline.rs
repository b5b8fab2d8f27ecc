//! Compute pipelines, cached by (shader variant, binding signature).

use std::collections::HashMap;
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
}

/// A compiled pipeline and the bind group layout its dispatches use.
pub struct Pipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

/// A pipeline's identity: the shader variant and how each binding slot is used.
type PipelineKey = (ShaderSource, Vec<BindKind>);

/// Pipelines shared by every plan on one context.
#[derive(Default)]
pub struct PipelineCache {
    map: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
}

impl PipelineCache {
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
        let pipeline = Arc::new(ctx.checked(&format!("compiling `{}`", src.name), || {
            build(ctx, src, kinds)
        })?);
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

fn build(ctx: &GpuContext, src: &ShaderSource, kinds: &[BindKind]) -> Pipeline {
    let entries: Vec<wgpu::BindGroupLayoutEntry> = kinds
        .iter()
        .enumerate()
        .map(|(i, k)| wgpu::BindGroupLayoutEntry {
            binding: i as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: match k {
                BindKind::Uniform => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                BindKind::Read | BindKind::Write => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *k == BindKind::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
            },
            count: None,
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
    let text = src.render();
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
        cache: None,
    });
    Pipeline { pipeline, layout }
}
