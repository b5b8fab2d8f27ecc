//! The C ABI's types and constants, as `include/otdrive.h` declares them.

#![warn(missing_docs)]

use std::ffi::c_char;

/// The library's version, as `otdrive_version()` gives it.
pub const OTDRIVE_VERSION_MAJOR: u32 = 0;
/// The library's minor version.
pub const OTDRIVE_VERSION_MINOR: u32 = 1;
/// The library's patch version.
pub const OTDRIVE_VERSION_PATCH: u32 = 0;

/// What a call did.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OtdriveStatus {
    /// The call succeeded; `otdrive_last_error()` gives "".
    Ok = 0,
    /// A null pointer, a wrong buffer length, a frame of another size than the
    /// engine's, a stale ticket or handle, an option out of range.
    InvalidArgument = 1,
    /// A file could not be read or decoded.
    Io = 2,
    /// A weight file or config the engine cannot use.
    Config = 3,
    /// The GPU or its driver failed (no adapter, a missing feature, a validation error).
    Gpu = 4,
    /// The device was lost: destroy the engines and create new ones.
    DeviceLost = 5,
    /// The frame is larger than the adapter's buffers take.
    FrameTooLarge = 6,
    /// A bug in the library: it was caught at the boundary.
    Panic = 7,
}

/// Byte order of the colour image.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OtdrivePixelFormat {
    /// 3 bytes per pixel: red, green, blue.
    Rgb8 = 0,
    /// 3 bytes per pixel: blue, green, red (OpenCV's and many camera drivers' order).
    Bgr8 = 1,
}

/// Encoding of a depth map; 0 (or, for f32, NaN and values <= 0) is no measurement.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OtdriveDepthFormat {
    /// uint16_t, 1/256 m (ORFD's PNGs).
    U16Orfd = 0,
    /// uint16_t, millimetres.
    U16Millimetres = 1,
    /// float, metres.
    F32Metres = 2,
}

/// Where an engine's frames take their surface normals from.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OtdriveNormals {
    /// A depth map and the camera's intrinsics, through D2NT.
    Depth = 0,
    /// A 16-bit normal map (x, y, z interleaved, 0..65535).
    NormalMap = 1,
}

/// D2NT's variant for depth frames.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OtdriveD2nt {
    /// Central differences.
    Basic = 0,
    /// The discontinuity-aware gradient filter.
    V2 = 1,
    /// V2 plus the MRF refinement.
    V3 = 2,
}

/// What an engine is built for. Every frame it takes has this size and normal source.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct OtdriveOptions {
    /// Frame width, pixels (> 0).
    pub width: u32,
    /// Frame height, pixels (> 0).
    pub height: u32,
    /// An `OtdriveNormals`.
    pub normals: u32,
    /// Intrinsics in pixels (depth frames only): focal lengths and principal point.
    pub fx: f32,
    /// Vertical focal length, pixels (finite, > 0).
    pub fy: f32,
    /// Principal point's x (column), pixels.
    pub cx: f32,
    /// Principal point's y (row), pixels.
    pub cy: f32,
    /// An `OtdriveD2nt`.
    pub d2nt: u32,
    /// A substring of the adapter's name (case-insensitive), or NULL for the best one.
    pub adapter: *const c_char,
}

/// One frame, its buffers the caller's and read during the call. Strides: bytes for
/// `color`, elements for `depth` and `normals`. `depth` is read when the engine takes
/// depth, `normals` when it takes a normal map; the other may be NULL.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct OtdriveFrame {
    /// The frame's size: the engine's, or the call fails.
    pub width: u32,
    /// Rows: the engine's height, or the call fails.
    pub height: u32,
    /// Interleaved 8-bit colour in `color_format`'s byte order: `height` rows of
    /// 3 x `width` bytes, `color_stride` bytes apart. Must not be NULL.
    pub color: *const u8,
    /// Bytes from one colour row to the next, at least 3 x `width`.
    pub color_stride: usize,
    /// An `OtdrivePixelFormat`.
    pub color_format: u32,
    /// The depth map, `uint16_t` or `float` as `depth_format` says: `height` rows of
    /// `width` values, `depth_stride` elements apart.
    pub depth: *const std::ffi::c_void,
    /// Elements (not bytes) from one depth row to the next, at least `width`.
    pub depth_stride: usize,
    /// An `OtdriveDepthFormat`.
    pub depth_format: u32,
    /// The normal map, `uint16_t` x, y, z interleaved (0..65535): `height` rows of
    /// 3 x `width` values, `normals_stride` elements apart.
    pub normals: *const u16,
    /// Elements (not bytes) from one normal-map row to the next, at least 3 x `width`.
    pub normals_stride: usize,
}

/// What an engine runs on and produces.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct OtdriveInfo {
    /// Frame width the engine takes, pixels.
    pub width: u32,
    /// Frame height the engine takes, pixels.
    pub height: u32,
    /// Lengths of the scene marginals `otdrive_result_scene` writes.
    pub weather_count: u32,
    /// Light conditions in the weights' config (the `light` buffer's length).
    pub light_count: u32,
    /// Road types in the weights' config (the `road` buffer's length).
    pub road_count: u32,
    /// Whether the GEMMs run on cooperative matrices (tensor cores).
    pub cooperative: bool,
    /// The adapter's name, NUL-terminated (cut to fit).
    pub adapter: [c_char; 128],
}

/// An engine, as the C side holds it: an opaque handle (a number the library looks up,
/// never dereferenced).
pub struct OtdriveEngine {
    _private: (),
}
