//! The network, written once against [`backend::Backend`] and run by the CPU reference
//! ([`cpu`]) and the GPU plan ([`gpu`]).

pub mod backbone;
pub mod backend;
pub mod cpu;
pub mod gpu;
pub mod weights;
