//! The library's one error type. Messages name the thing and the numbers.

/// Every fallible call in otdrive returns this.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No adapter matched the request (`OTDRIVE_ADAPTER`, `WGPU_BACKEND`).
    #[error("gpu: {0}")]
    NoAdapter(String),
    /// The adapter lacks a feature the engine cannot run without.
    #[error("gpu: adapter `{adapter}` lacks {feature}, which otdrive requires ({why})")]
    MissingFeature {
        adapter: String,
        feature: &'static str,
        why: &'static str,
    },
    /// The device could not be created, or a command failed validation.
    #[error("gpu: {0}")]
    Gpu(String),
    /// The device was lost (a driver reset, a removed GPU, or `destroy`): build a new
    /// `GpuContext` and new engines on it.
    #[error("gpu: the device of adapter `{adapter}` was lost ({why}); build a new GpuContext")]
    DeviceLost { adapter: String, why: String },
    /// A shader failed to parse or validate.
    #[error("shader `{name}`: {message}")]
    Shader { name: String, message: String },
    /// An op was given tensors whose shapes or dtypes it cannot take.
    #[error("{op}: {detail}")]
    Shape { op: &'static str, detail: String },
    /// A model config is inconsistent or cannot be read.
    #[error("{0}")]
    Config(String),
    /// A plan was used in a way its construction does not allow.
    #[error("plan: {0}")]
    Plan(String),
    /// A frame needs buffers larger than the adapter binds.
    #[error(
        "frame {width}x{height}: {need} bytes for its largest buffer, but adapter `{adapter}` binds at most {limit}; it takes frames of up to {max_pixels} pixels (about {max_width}x{max_height} at this aspect ratio)"
    )]
    FrameTooLarge {
        width: usize,
        height: usize,
        need: u64,
        limit: u64,
        adapter: String,
        max_pixels: u64,
        max_width: usize,
        max_height: usize,
    },
    /// A buffer, size or option the caller passed is not what it must be (a camera
    /// buffer shorter than its rows, a frame of another size than the engine's, a null
    /// pointer through the C ABI); the message names it.
    #[error("input: {0}")]
    Input(String),
    /// A file could not be read, decoded or written; the message names it.
    #[error("{0}")]
    Io(String),
}

/// Short for `std::result::Result<T, otdrive::Error>`.
pub type Result<T> = std::result::Result<T, Error>;

/// Builds an [`Error::Shape`] for `op` from a formatted detail.
pub(crate) fn shape_err(op: &'static str, detail: impl Into<String>) -> Error {
    Error::Shape {
        op,
        detail: detail.into(),
    }
}
