//! The network, written once against [`backend::Backend`] and run by the CPU reference
//! ([`cpu`]) and the GPU plan ([`gpu`]).

pub mod backbone;
pub mod backend;
#[cfg(test)]
mod conformance_tests;
pub mod context_decoder;
pub mod cpu;
pub mod dump;
pub mod encoder;
#[cfg(test)]
pub(crate) mod flops_tests;
pub mod frame;
#[cfg(test)]
pub(crate) mod golden_tests;
pub mod gpu;
mod gpu_model;
mod gpu_weights;
pub mod layers;
pub mod mask_decoder;
pub mod network;
pub mod ot_fusion;
pub mod pixel_decoder;
pub mod position;
pub mod precision;
pub mod pyramid;
pub mod scene_anchor;
pub mod weights;
