//! The C ABI (`include/otdrive.h`, generated from this file by cbindgen): the Rust
//! [`Engine`] behind opaque handles, status codes, and a per-thread error message.
//!
//! - Every function returns an [`OtdriveStatus`]; on anything but `OTDRIVE_STATUS_OK`,
//!   `otdrive_last_error()` gives the message for the calling thread. No panic crosses
//!   the boundary (it becomes `OTDRIVE_STATUS_PANIC`).
//! - A handle is a number, never a pointer the library dereferences: a destroyed or
//!   made-up handle is `OTDRIVE_STATUS_INVALID_ARGUMENT`, not a crash. Engines are locked per
//!   call, so a handle may be used from any thread, one call at a time per engine
//!   (calls on one engine from several threads are serialised).
//! - Engines created with the same adapter name share one GPU device, and those of the
//!   same weight file on it one copy of the weights.
//! - Buffers are the caller's: frames are read during the call, outputs are written
//!   into buffers whose lengths the caller states and the library checks.

#![warn(missing_docs)]

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex, OnceLock, Weak};

use crate::camera::{self, Color, Depth, DepthUnit, Normals, PixelFormat};
use crate::engine::{Engine, Output, Ticket};
use crate::error::Error;
use crate::gpu::GpuContext;
use crate::model::frame::{Frame, NormalSource};
use crate::model::gpu::GpuWeights;
use crate::model::weights::Weights;
use crate::ops::d2nt::{Intrinsics, Version};
use crate::tensor::HostTensor;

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

/// One engine behind a handle, with the result of its last finished frame and the
/// colour of each frame in flight (for the overlay).
struct State {
    engine: Engine,
    /// The device copy of the weights, shared with engines of the same file.
    _weights: Arc<GpuWeights>,
    options: OtdriveOptions,
    result: Option<(Output, HostTensor)>,
    in_flight: HashMap<u64, HostTensor>,
}

// `options.adapter` is only read during `otdrive_engine_create`.
unsafe impl Send for State {}

type Handles = Mutex<(u64, HashMap<u64, Arc<Mutex<State>>>)>;

fn handles() -> &'static Handles {
    static H: OnceLock<Handles> = OnceLock::new();
    H.get_or_init(|| Mutex::new((0, HashMap::new())))
}

/// The device copies of weight files, shared by the engines of one file on one device:
/// keyed by the device, the file's canonical path, length and modification time.
fn shared_weights(ctx: &Arc<GpuContext>, path: &std::path::Path) -> Arc<GpuWeights> {
    type Key = (
        usize,
        std::path::PathBuf,
        u64,
        Option<std::time::SystemTime>,
    );
    static W: OnceLock<Mutex<HashMap<Key, Weak<GpuWeights>>>> = OnceLock::new();
    let meta = std::fs::metadata(path).ok();
    let key = (
        Arc::as_ptr(ctx) as usize,
        std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()),
        meta.as_ref().map_or(0, |m| m.len()),
        meta.and_then(|m| m.modified().ok()),
    );
    let mut map = W.get_or_init(Default::default).lock().unwrap();
    map.retain(|_, w| w.strong_count() > 0);
    if let Some(w) = map.get(&key).and_then(Weak::upgrade) {
        return w;
    }
    let w = GpuWeights::new();
    map.insert(key, Arc::downgrade(&w));
    w
}

/// The devices engines share, by adapter name filter.
fn context(filter: Option<String>) -> crate::Result<Arc<GpuContext>> {
    static CTX: OnceLock<Mutex<HashMap<Option<String>, Weak<GpuContext>>>> = OnceLock::new();
    let mut map = CTX.get_or_init(Default::default).lock().unwrap();
    if let Some(ctx) = map.get(&filter).and_then(Weak::upgrade) {
        return Ok(ctx);
    }
    let ctx = Arc::new(GpuContext::with_adapter(filter.as_deref())?);
    map.insert(filter, Arc::downgrade(&ctx));
    Ok(ctx)
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).expect("no NUL left");
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

fn invalid(message: impl Into<String>) -> Error {
    Error::Input(message.into())
}

fn status_of(e: &Error) -> OtdriveStatus {
    match e {
        Error::Input(_) | Error::Shape { .. } => OtdriveStatus::InvalidArgument,
        Error::Io(_) => OtdriveStatus::Io,
        Error::Config(_) | Error::Plan(_) => OtdriveStatus::Config,
        Error::NoAdapter(_) | Error::MissingFeature { .. } | Error::Gpu(_) => OtdriveStatus::Gpu,
        Error::Shader { .. } => OtdriveStatus::Gpu,
        Error::DeviceLost { .. } => OtdriveStatus::DeviceLost,
        Error::FrameTooLarge { .. } => OtdriveStatus::FrameTooLarge,
    }
}

/// Runs `f`, turning its error or panic into a status and the thread's message.
fn guard(what: &str, f: impl FnOnce() -> crate::Result<()>) -> OtdriveStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => {
            set_last_error("");
            OtdriveStatus::Ok
        }
        Ok(Err(e)) => {
            set_last_error(&format!("{what}: {e}"));
            status_of(&e)
        }
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown");
            set_last_error(&format!(
                "{what}: internal error (a bug, please report): {why}"
            ));
            OtdriveStatus::Panic
        }
    }
}

fn handle_id(engine: *const OtdriveEngine) -> u64 {
    engine as usize as u64
}

/// The live engine behind `engine`.
fn state(engine: *const OtdriveEngine) -> crate::Result<Arc<Mutex<State>>> {
    let id = handle_id(engine);
    if id == 0 {
        return Err(invalid("the engine handle is NULL"));
    }
    let map = handles().lock().unwrap();
    map.1.get(&id).cloned().ok_or_else(|| {
        invalid(format!(
            "engine handle {id} is not live (destroyed, or never created)"
        ))
    })
}

fn lock(s: &Mutex<State>) -> std::sync::MutexGuard<'_, State> {
    // A panic inside a call was caught at the boundary; the state is still whole.
    s.lock().unwrap_or_else(|p| p.into_inner())
}

fn non_null<T>(p: *const T, what: &str) -> crate::Result<()> {
    match p.is_null() {
        true => Err(invalid(format!("{what} is NULL"))),
        false => Ok(()),
    }
}

/// The slice of a strided buffer that `rows` rows of `row` elements `stride` apart span.
///
/// # Safety
/// `p` must point to at least that many readable elements.
unsafe fn span<'a, T>(
    p: *const T,
    rows: usize,
    row: usize,
    stride: usize,
    what: &str,
) -> crate::Result<&'a [T]> {
    non_null(p, what)?;
    if stride < row {
        return Err(invalid(format!(
            "{what}: stride {stride} is shorter than a row of {row}"
        )));
    }
    let len = (rows - 1) * stride + row;
    Ok(std::slice::from_raw_parts(p, len))
}

/// The enum fields arrive as plain integers (a C caller may pass any); each is decoded
/// here, and a value out of range is an error naming the field.
fn decode<T: Copy>(what: &str, v: u32, values: &[T]) -> crate::Result<T> {
    values.get(v as usize).copied().ok_or_else(|| {
        invalid(format!(
            "{what} is {v}; it takes 0..{} (see otdrive.h)",
            values.len() - 1
        ))
    })
}

fn normals_of(o: &OtdriveOptions) -> crate::Result<OtdriveNormals> {
    let all = [OtdriveNormals::Depth, OtdriveNormals::NormalMap];
    decode("options.normals", o.normals, &all)
}

fn version_of(o: &OtdriveOptions) -> crate::Result<Version> {
    decode(
        "options.d2nt",
        o.d2nt,
        &[Version::Basic, Version::V2, Version::V3],
    )
}

fn intrinsics(o: &OtdriveOptions) -> Intrinsics {
    Intrinsics {
        fx: o.fx,
        fy: o.fy,
        u0: o.cx,
        v0: o.cy,
    }
}

/// A frame of `o`'s size and source, zero everywhere: what the engine is built for.
fn template(o: &OtdriveOptions) -> crate::Result<Frame> {
    let (h, w) = (o.height as usize, o.width as usize);
    if h == 0 || w == 0 {
        return Err(invalid(format!("options: a frame of {w}x{h}")));
    }
    let normal = match normals_of(o)? {
        OtdriveNormals::Depth => {
            let k = intrinsics(o);
            camera::check_intrinsics(&k)?;
            NormalSource::Depth {
                depth: HostTensor::new(&[h, w], vec![0.0; h * w]),
                intrinsics: k,
                version: version_of(o)?,
            }
        }
        OtdriveNormals::NormalMap => {
            NormalSource::Png(HostTensor::new(&[h, w, 3], vec![0.0; h * w * 3]))
        }
    };
    Ok(Frame {
        rgb: HostTensor::new(&[h, w, 3], vec![0.0; h * w * 3]),
        normal,
    })
}

/// The engine's frame from the caller's buffers.
///
/// # Safety
/// The pointers in `f` must span the rows their strides and the engine's size imply.
unsafe fn frame(o: &OtdriveOptions, f: *const OtdriveFrame) -> crate::Result<Frame> {
    non_null(f, "frame")?;
    let f = &*f;
    if (f.width, f.height) != (o.width, o.height) {
        return Err(invalid(format!(
            "a frame of {}x{} for an engine built for {}x{}",
            f.width, f.height, o.width, o.height
        )));
    }
    let (h, w) = (o.height as usize, o.width as usize);
    let color = Color {
        data: span(f.color, h, 3 * w, f.color_stride, "frame.color")?,
        width: w,
        height: h,
        stride: f.color_stride,
        format: decode(
            "frame.color_format",
            f.color_format,
            &[PixelFormat::Rgb8, PixelFormat::Bgr8],
        )?,
    };
    let normals = match normals_of(o)? {
        OtdriveNormals::Depth => {
            let stride = f.depth_stride;
            let formats = [
                OtdriveDepthFormat::U16Orfd,
                OtdriveDepthFormat::U16Millimetres,
                OtdriveDepthFormat::F32Metres,
            ];
            let depth = match decode("frame.depth_format", f.depth_format, &formats)? {
                OtdriveDepthFormat::F32Metres => Depth::F32 {
                    data: span(f.depth as *const f32, h, w, stride, "frame.depth")?,
                    stride,
                },
                u16 => Depth::U16 {
                    data: span(f.depth as *const u16, h, w, stride, "frame.depth")?,
                    stride,
                    unit: match u16 {
                        OtdriveDepthFormat::U16Millimetres => DepthUnit::Millimetres,
                        _ => DepthUnit::Orfd,
                    },
                },
            };
            Normals::Depth {
                depth,
                intrinsics: intrinsics(o),
                version: version_of(o)?,
            }
        }
        OtdriveNormals::NormalMap => Normals::Map {
            data: span(f.normals, h, 3 * w, f.normals_stride, "frame.normals")?,
            stride: f.normals_stride,
        },
    };
    camera::frame(&color, &normals)
}

/// The library's version, `"MAJOR.MINOR.PATCH"`, static.
#[no_mangle]
pub extern "C" fn otdrive_version() -> *const c_char {
    static V: OnceLock<CString> = OnceLock::new();
    V.get_or_init(|| CString::new(env!("CARGO_PKG_VERSION")).expect("no NUL"))
        .as_ptr()
}

/// The message of the calling thread's last failed call ("" after a successful one);
/// valid until the thread's next call into the library.
#[no_mangle]
pub extern "C" fn otdrive_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Loads the weight file at `weights_path` and builds an engine for `options`'s
/// frames into `*engine`.
///
/// # Safety
/// `weights_path` must be a NUL-terminated string and `options` and `engine` valid
/// pointers (NULL is an error).
#[no_mangle]
pub unsafe extern "C" fn otdrive_engine_create(
    weights_path: *const c_char,
    options: *const OtdriveOptions,
    engine: *mut *mut OtdriveEngine,
) -> OtdriveStatus {
    guard("otdrive_engine_create", || {
        non_null(weights_path, "weights_path")?;
        non_null(options, "options")?;
        non_null(engine, "engine")?;
        *engine = std::ptr::null_mut();
        let o = *options;
        let path = CStr::from_ptr(weights_path)
            .to_str()
            .map_err(|_| invalid("weights_path is not UTF-8"))?;
        let adapter = match o.adapter.is_null() {
            true => None,
            false => Some(
                CStr::from_ptr(o.adapter)
                    .to_str()
                    .map_err(|_| invalid("options.adapter is not UTF-8"))?
                    .to_string(),
            ),
        };
        let template = template(&o)?;
        let path = std::path::Path::new(path);
        let weights = Weights::load(path)?;
        let ctx = context(adapter)?;
        let shared = shared_weights(&ctx, path);
        let built = Engine::with_weights(&ctx, &weights, &shared, &template)?;
        let state = State {
            engine: built,
            _weights: shared,
            options: OtdriveOptions {
                adapter: std::ptr::null(),
                ..o
            },
            result: None,
            in_flight: HashMap::new(),
        };
        let mut map = handles().lock().unwrap();
        map.0 += 1;
        let id = map.0;
        map.1.insert(id, Arc::new(Mutex::new(state)));
        *engine = id as usize as *mut OtdriveEngine;
        Ok(())
    })
}

/// Destroys `engine`, dropping any frames in flight. NULL is a no-op; a handle destroyed
/// already is `OTDRIVE_STATUS_INVALID_ARGUMENT`.
#[no_mangle]
pub extern "C" fn otdrive_engine_destroy(engine: *mut OtdriveEngine) -> OtdriveStatus {
    guard("otdrive_engine_destroy", || {
        if engine.is_null() {
            return Ok(());
        }
        let removed = handles().lock().unwrap().1.remove(&handle_id(engine));
        removed.map(drop).ok_or_else(|| {
            invalid(format!(
                "engine handle {} is not live (destroyed, or never created)",
                handle_id(engine)
            ))
        })
    })
}

/// Runs one frame and keeps its result for the `otdrive_result_*` calls.
///
/// # Safety
/// `frame`'s buffers must span the rows that its strides and the engine's size imply.
#[no_mangle]
pub unsafe extern "C" fn otdrive_engine_segment(
    engine: *mut OtdriveEngine,
    frame: *const OtdriveFrame,
) -> OtdriveStatus {
    guard("otdrive_engine_segment", || {
        let s = state(engine)?;
        let mut s = lock(&s);
        let f = self::frame(&s.options, frame)?;
        let out = s.engine.run(&f)?;
        s.result = Some((out, f.rgb));
        Ok(())
    })
}

/// Uploads and submits one frame without waiting, writing its ticket to `*ticket`; up
/// to two frames may be in flight.
///
/// # Safety
/// As [`otdrive_engine_segment`]; `ticket` must be a valid pointer.
#[no_mangle]
pub unsafe extern "C" fn otdrive_engine_submit(
    engine: *mut OtdriveEngine,
    frame: *const OtdriveFrame,
    ticket: *mut u64,
) -> OtdriveStatus {
    guard("otdrive_engine_submit", || {
        non_null(ticket, "ticket")?;
        let s = state(engine)?;
        let mut s = lock(&s);
        let f = self::frame(&s.options, frame)?;
        let t = s.engine.submit(&f)?;
        *ticket = t.id();
        s.in_flight.insert(t.id(), f.rgb);
        Ok(())
    })
}

/// Waits for the frame of `ticket` (not for frames submitted after it) and makes its
/// result the one the `otdrive_result_*` calls read. A ticket waited for already is
/// `OTDRIVE_STATUS_INVALID_ARGUMENT`.
#[no_mangle]
pub extern "C" fn otdrive_engine_wait(engine: *mut OtdriveEngine, ticket: u64) -> OtdriveStatus {
    guard("otdrive_engine_wait", || {
        let s = state(engine)?;
        let mut s = lock(&s);
        let out = s.engine.wait(Ticket::from_id(ticket));
        // Whether it finished or failed, the frame is no longer in flight.
        let rgb = s.in_flight.remove(&ticket);
        let out = out?;
        s.result = Some((out, rgb.expect("kept at submit")));
        Ok(())
    })
}

/// Runs `f` on the engine's current result.
fn with_result(
    what: &str,
    engine: *const OtdriveEngine,
    f: impl FnOnce(&Output, &HostTensor) -> crate::Result<()>,
) -> OtdriveStatus {
    guard(what, || {
        let s = state(engine)?;
        let s = lock(&s);
        let (out, rgb) = s
            .result
            .as_ref()
            .ok_or_else(|| invalid("no frame has finished on this engine yet"))?;
        f(out, rgb)
    })
}

/// # Safety
/// `out` must point to `len` writable elements (NULL is an error).
unsafe fn out_slice<'a, T>(out: *mut T, len: usize, what: &str) -> crate::Result<&'a mut [T]> {
    non_null(out, what)?;
    Ok(std::slice::from_raw_parts_mut(out, len))
}

/// The traversable probability of the current result, row-major, into `out`
/// (`len` = width x height floats).
///
/// # Safety
/// `out` must point to `len` writable floats.
#[no_mangle]
pub unsafe extern "C" fn otdrive_result_probability(
    engine: *const OtdriveEngine,
    out: *mut f32,
    len: usize,
) -> OtdriveStatus {
    with_result("otdrive_result_probability", engine, |o, _| {
        o.probability_into(out_slice(out, len, "out")?)
    })
}

/// The traversable decision of the current result as mono8 (255 traversable, else 0),
/// row-major, into `out` (`len` = width x height bytes).
///
/// # Safety
/// `out` must point to `len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn otdrive_result_mask(
    engine: *const OtdriveEngine,
    out: *mut u8,
    len: usize,
) -> OtdriveStatus {
    with_result("otdrive_result_mask", engine, |o, _| {
        o.mask_into(out_slice(out, len, "out")?)
    })
}

/// The current result's frame as packed RGB8 with the traversable area tinted green,
/// into `out` (`len` = width x height x 3 bytes).
///
/// # Safety
/// `out` must point to `len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn otdrive_result_overlay(
    engine: *const OtdriveEngine,
    out: *mut u8,
    len: usize,
) -> OtdriveStatus {
    with_result("otdrive_result_overlay", engine, |o, rgb| {
        o.overlay_into(rgb, out_slice(out, len, "out")?)
    })
}

/// The current result's scene marginals, each into a buffer of exactly its count
/// (`OtdriveInfo`'s `weather_count`, `light_count`, `road_count`).
///
/// # Safety
/// Each pointer must point to its count of writable floats.
#[no_mangle]
pub unsafe extern "C" fn otdrive_result_scene(
    engine: *const OtdriveEngine,
    weather: *mut f32,
    weather_len: usize,
    light: *mut f32,
    light_len: usize,
    road: *mut f32,
    road_len: usize,
) -> OtdriveStatus {
    with_result("otdrive_result_scene", engine, |o, _| {
        for (name, src, dst, len) in [
            ("weather", &o.weather, weather, weather_len),
            ("light", &o.light, light, light_len),
            ("road", &o.road, road, road_len),
        ] {
            if len != src.len() {
                return Err(invalid(format!(
                    "{name}: a buffer of {len} for {} marginals",
                    src.len()
                )));
            }
            out_slice(dst, len, name)?.copy_from_slice(src);
        }
        Ok(())
    })
}

/// The engine's frame size, output counts, adapter and path, into `*info`.
///
/// # Safety
/// `info` must be a valid pointer.
#[no_mangle]
pub unsafe extern "C" fn otdrive_engine_info(
    engine: *const OtdriveEngine,
    info: *mut OtdriveInfo,
) -> OtdriveStatus {
    guard("otdrive_engine_info", || {
        non_null(info, "info")?;
        let s = state(engine)?;
        let s = lock(&s);
        let ctx = s.engine.context();
        let sc = &s.engine.config.scene;
        let mut adapter = [0 as c_char; 128];
        for (d, b) in adapter.iter_mut().zip(ctx.info.name.bytes().take(127)) {
            *d = b as c_char;
        }
        *info = OtdriveInfo {
            width: s.options.width,
            height: s.options.height,
            weather_count: sc.weather.len() as u32,
            light_count: sc.light.len() as u32,
            road_count: sc.road.len() as u32,
            cooperative: ctx.coop.is_some(),
            adapter,
        };
        Ok(())
    })
}
