//! Host-side tensors: the CPU reference's f32 arrays and the element types shared with the GPU.

use half::f16;

/// Element type of a GPU tensor. Host tensors are always f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F16,
    F32,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F16 => 2,
            DType::F32 => 4,
        }
    }

    /// The WGSL scalar type name.
    pub fn wgsl(self) -> &'static str {
        match self {
            DType::F16 => "f16",
            DType::F32 => "f32",
        }
    }

    /// Encodes f32 values as little-endian bytes of this type (f16 rounds to nearest).
    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            DType::F16 => values
                .iter()
                .flat_map(|&v| f16::from_f32(v).to_le_bytes())
                .collect(),
            DType::F32 => bytemuck::cast_slice(values).to_vec(),
        }
    }

    /// Decodes little-endian bytes of this type into f32 values.
    pub fn decode(self, bytes: &[u8]) -> Vec<f32> {
        match self {
            DType::F16 => bytes
                .chunks_exact(2)
                .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            DType::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        }
    }

    /// Rounds f32 values to what this type stores (identity for f32).
    pub fn round(self, values: &[f32]) -> Vec<f32> {
        match self {
            DType::F16 => values.iter().map(|&v| f16::from_f32(v).to_f32()).collect(),
            DType::F32 => values.to_vec(),
        }
    }
}

/// A dense, row-major f32 tensor on the host: what the CPU reference computes with.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    /// Wraps `data`; panics if its length is not the product of `shape` (a caller bug).
    pub fn new(shape: &[usize], data: Vec<f32>) -> Self {
        assert_eq!(
            numel(shape),
            data.len(),
            "HostTensor::new: shape {shape:?} does not hold {} values",
            data.len()
        );
        HostTensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// A tensor of zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        HostTensor::new(shape, vec![0.0; numel(shape)])
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }
}

/// Product of the dimensions (1 for a scalar).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}
