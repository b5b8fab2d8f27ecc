//! otdrive: OT-Drive traversable-area segmentation on any GPU through wgpu and
//! hand-written WGSL kernels, in FP16.
//!
//! - [`gpu`]: device, tensors, memory arena, pipelines, plans.
//! - [`ops`]: one file per kernel, each with its CPU reference and tests.
//! - [`model`]: the network, written once, and its two executors.
//! - [`Engine`]: build once for a frame size, then one call per camera frame.

pub mod camera;
pub mod capi;
pub mod cli;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod eval;
pub mod fuzzing;
pub mod gpu;
pub mod io;
pub mod model;
pub mod ops;
pub mod rng;
pub mod runner;
pub mod tensor;
pub mod testing;

pub use config::Config;
pub use engine::{Engine, Output};
pub use error::{Error, Result};
pub use gpu::GpuContext;
pub use tensor::{DType, HostTensor};
